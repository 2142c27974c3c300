"""Scene flow inside a ROS-node-style callback, replayed from a bag (no ROS needed).

A ROS node would register ``FlowNode.on_cloud`` as the subscriber callback of a
``sensor_msgs/PointCloud2`` topic; here a bag is replayed through it in recording order:

    python examples/ros_callback.py drive.bag [--topic /points] [--model M.onnx]

Each callback decodes the message (``flowkit.data.bag.decode_pointcloud2``), estimates the ego motion
against the previous sweep and publishes (here: prints) the previous sweep's flow. Needs
``flowkit[ros]``.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

import flowkit
from flowkit.data.bag import decode_pointcloud2


class FlowNode:
    """Keeps the last sweep; each new one gives the flow of the last (t) to it (t+1)."""

    def __init__(self, estimator: flowkit.Estimator, publish):
        self.estimator, self.publish = estimator, publish
        self.last = None  # (stamp_s, points)

    def on_cloud(self, msg) -> None:
        points = decode_pointcloud2(msg)
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        if not len(points):  # an empty sweep (start-up, dropout): keep the last one
            return
        if self.last is not None:
            pred = self.estimator.predict_details(self.last[1], points, ego_motion="estimate")
            self.publish(self.last[0], pred)
        self.last = (stamp, points)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bag")
    ap.add_argument("--topic", default=None)
    ap.add_argument("--model", default=None, help="flowkit ONNX model (default: the shipped one)")
    args = ap.parse_args(argv)
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    published = []

    def publish(stamp, pred):
        moving = np.linalg.norm(pred.object_flow, axis=1) > 0.1
        published.append(pred.timings_ms["total"])
        print(f"t={stamp:.3f}: {len(pred.flow)} points, {int(moving.sum())} moving, "
              f"ego {np.round(pred.ego_motion[:3, 3], 2).tolist()} m, {pred.timings_ms['total']:.0f} ms")

    node = FlowNode(flowkit.Estimator(args.model), publish)
    t0 = time.perf_counter()
    with AnyReader([flowkit.data.bag.bag_root(args.bag)], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.msgtype == flowkit.data.bag.POINTCLOUD2
                 and (args.topic is None or c.topic == args.topic)]
        if not conns:
            print(f"{args.bag}: no PointCloud2 topic{' ' + args.topic if args.topic else ''}", file=sys.stderr)
            return 2
        for conn, _, raw in reader.messages(connections=conns[:1]):
            node.on_cloud(reader.deserialize(raw, conn.msgtype))
    print(f"{len(published)} flows published in {time.perf_counter() - t0:.1f} s"
          + (f", median {np.median(published):.0f} ms per callback" if published else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
