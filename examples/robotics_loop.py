"""A robot's perception loop: lidar sweeps at 10 Hz, scene flow in a worker thread.

The sensor does not wait for the estimator. Sweeps arrive on a fixed clock; the
worker always takes the NEWEST sweep and pairs it with the last one it
processed. A sweep that is still waiting when a newer one arrives is dropped
and counted: on a slow CPU the loop stays current instead of falling further
behind. (When sweeps are dropped, a pair spans more than one sensor period;
the flow is then the motion over that longer interval, and the ego motion
passed to the estimator covers the same interval.)

The "sensor" replays a synthetic street from :mod:`flowkit.sim` with its
poses, in real time. Replace ``Sensor`` with your driver: anything that
yields ``(timestamp, points, pose)`` at the sensor's rate.

    python examples/robotics_loop.py                      # 30 sweeps at 10 Hz
    python examples/robotics_loop.py --frames 6 --rate 5  # short run
    python examples/robotics_loop.py --model my.onnx --threads 2
    python examples/robotics_loop.py --stream             # reuse each sweep's encoding (FlowStream)

With ``--stream`` the worker uses :class:`flowkit.runtime.stream.FlowStream`, which
encodes each sweep once and reuses it for the next pair. A stream needs its
sweeps in one coordinate frame, so they are moved into an anchor frame (the
pose of the sweep that started the stream); the anchor moves on (and the
stream restarts) when the robot is more than ``REANCHOR_M`` from it, so the
grid stays centred near the sensor. It needs ``X.encoder.onnx`` /
``X.decoder.onnx`` next to the model (``flowkit export-stream X.onnx``).
"""
from __future__ import annotations

import argparse
import queue
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

import flowkit
from flowkit.runtime.geometry import invert_rigid
from flowkit.runtime.paths import default_model

REANCHOR_M = 15.0


class Sensor:
    """Replays a rendered sim drive at ``rate_hz``, like a lidar driver's callback loop."""

    def __init__(self, frames: int, rate_hz: float = 10.0, seed: int = 2_000_001):
        from flowkit.sim import make_sequence

        self.period = 1.0 / rate_hz
        self.sweeps = make_sequence(seed, frames=frames)  # rendered up front: the replay itself is cheap

    def __iter__(self):
        start = time.perf_counter()
        for k, sweep in enumerate(self.sweeps):
            # Sleep until this sweep's slot on the sensor clock (no drift accumulates).
            delay = start + k * self.period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            yield time.perf_counter(), sweep.points, sweep.pose


class LatestSlot:
    """A one-sweep mailbox: putting a new sweep replaces (drops) an unread one."""

    def __init__(self):
        self._q = queue.Queue(maxsize=1)
        self.dropped = 0
        self._lock = threading.Lock()

    def put(self, item) -> None:
        with self._lock:
            try:
                self._q.get_nowait()
                self.dropped += 1
            except queue.Empty:
                pass
            self._q.put_nowait(item)

    def get(self, timeout: float):
        return self._q.get(timeout=timeout)


def worker(estimator, slot: LatestSlot, stop: threading.Event, stats: dict) -> None:
    prev = None
    while not (stop.is_set() and slot._q.empty()):
        try:
            arrived, points, pose = slot.get(timeout=0.05)
        except queue.Empty:
            continue
        if prev is not None:
            _, prev_points, prev_pose = prev
            ego_motion = invert_rigid(pose) @ prev_pose  # this sweep <- previous processed sweep
            t0 = time.perf_counter()
            flow = estimator.predict(prev_points, points, ego_motion=ego_motion)
            done = time.perf_counter()
            stats["compute_ms"].append(1e3 * (done - t0))
            stats["age_ms"].append(1e3 * (done - arrived))  # sensor time of the newest sweep -> result ready
            speed = np.linalg.norm(flow - (prev_points[:, :3] @ ego_motion[:3, :3].T + ego_motion[:3, 3]
                                          - prev_points[:, :3]), axis=1)
            stats["moving"].append(int(np.sum(speed > 0.05)))
        stats["processed"] += 1
        prev = (arrived, points, pose)


class StreamPredictor:
    """Pairs of consecutive processed sweeps through FlowStream, in a moving anchor frame."""

    def __init__(self, model, threads):
        from flowkit.runtime.stream import FlowStream

        self.stream = FlowStream(model, num_threads=threads)
        self.anchor = None  # world <- anchor

    def __call__(self, points, pose):
        """Flow of the previous sweep (anchor-frame axes; static points ~0) or None."""
        from flowkit.runtime.geometry import transform

        if self.anchor is None or np.linalg.norm(pose[:3, 3] - self.anchor[:3, 3]) > REANCHOR_M:
            self.stream.reset()
            self.anchor = pose
        local = transform(invert_rigid(self.anchor) @ pose, points[:, :3].astype(np.float64)).astype(np.float32)
        return self.stream.push(local)


def stream_worker(predict, slot: LatestSlot, stop: threading.Event, stats: dict) -> None:
    while not (stop.is_set() and slot._q.empty()):
        try:
            arrived, points, pose = slot.get(timeout=0.05)
        except queue.Empty:
            continue
        t0 = time.perf_counter()
        flow = predict(points, pose)
        done = time.perf_counter()
        if flow is not None:
            stats["compute_ms"].append(1e3 * (done - t0))
            stats["age_ms"].append(1e3 * (done - arrived))
            stats["moving"].append(int(np.sum(np.linalg.norm(flow, axis=1) > 0.05)))
        stats["processed"] += 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=30, help="sweeps the sensor delivers (default: %(default)s)")
    p.add_argument("--rate", type=float, default=10.0, help="sensor rate in Hz (default: %(default)s)")
    p.add_argument("--model", default=str(default_model()), help="flowkit ONNX model (default: the shipped one)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default: %(default)s)")
    p.add_argument("--stream", action="store_true", help="use flowkit.runtime.stream.FlowStream (see the module docstring)")
    args = p.parse_args(argv)
    if args.frames < 2 or args.rate <= 0:
        p.error("--frames must be >= 2 and --rate > 0")
    if not Path(args.model).exists():
        print(f"model not found: {args.model} (pass --model PATH)", file=sys.stderr)
        return 1

    if args.stream:
        target, first = stream_worker, StreamPredictor(args.model, args.threads)
    else:
        target, first = worker, flowkit.Estimator(args.model, num_threads=args.threads)
    print(f"rendering {args.frames} sweeps of a synthetic street ...", flush=True)
    sensor = Sensor(args.frames, args.rate)
    slot, stop = LatestSlot(), threading.Event()
    stats = {"processed": 0, "compute_ms": [], "age_ms": [], "moving": []}
    thread = threading.Thread(target=target, args=(first, slot, stop, stats), daemon=True)
    thread.start()
    produced = 0
    for item in sensor:
        slot.put(item)
        produced += 1
    stop.set()
    thread.join()

    print(f"mode: {'FlowStream (each sweep encoded once)' if args.stream else 'Estimator.predict per pair'}")
    print(f"sensor: {produced} sweeps at {args.rate:g} Hz; processed {stats['processed']}, "
          f"dropped as late {slot.dropped}")
    if stats["compute_ms"]:
        print(f"predict: median {statistics.median(stats['compute_ms']):.0f} ms per pair; result age "
              f"(sweep arrival -> flow ready) median {statistics.median(stats['age_ms']):.0f} ms, "
              f"max {max(stats['age_ms']):.0f} ms; budget per sweep {1e3 / args.rate:.0f} ms")
        print(f"moving points per pair (> 0.05 m): median {int(statistics.median(stats['moving']))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
