"""ROS bags without ROS: bags written by rosbags itself (ROS1 .bag, ROS2 sqlite3 and mcap), with odd
point layouts, read back by flowkit.data.io.read_bag and streamed by ``flowkit predict --bag``."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from flowkit.data.io import read_bag  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TS = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
T = TS.types
F32, F64, U16, U8 = 7, 8, 4, 2


def cloud_msg(points: np.ndarray, *, stamp: float, layout: str = "xyzi", big_endian: bool = False,
              row_pad: int = 0, types=None):
    """A PointCloud2 of ``points`` (N, 4): ``layout`` "xyzi" (float32 x y z intensity, 16 bytes),
    "padded" (intensity first as uint16, then 6 padding bytes, then float64 z, y, x, 40 bytes)."""
    types = types or T
    PF, PC = types["sensor_msgs/msg/PointField"], types["sensor_msgs/msg/PointCloud2"]
    Header, Time = types["std_msgs/msg/Header"], types["builtin_interfaces/msg/Time"]
    o = ">" if big_endian else "<"
    if layout == "xyzi":
        spec = [("x", 0, F32, "f4"), ("y", 4, F32, "f4"), ("z", 8, F32, "f4"), ("intensity", 12, F32, "f4")]
        step = 16
    else:
        spec = [("intensity", 0, U16, "u2"), ("z", 8, F64, "f8"), ("y", 16, F64, "f8"), ("x", 24, F64, "f8"),
                ("ring", 32, U8, "u1")]
        step = 40
    rec = np.zeros(len(points), np.dtype({"names": [s[0] for s in spec], "formats": [o + s[3] for s in spec],
                                          "offsets": [s[1] for s in spec], "itemsize": step}))
    for name, col in (("x", 0), ("y", 1), ("z", 2), ("intensity", 3)):
        rec[name] = points[:, col]
    width = len(points)
    row = rec.tobytes() + bytes(row_pad)
    sec = int(stamp)
    time = Time(sec=sec, nanosec=int(round((stamp - sec) * 1e9)))
    ros1 = "seq" in Header.__dataclass_fields__  # ROS1's header has a sequence number
    header = Header(seq=0, stamp=time, frame_id="lidar") if ros1 else Header(stamp=time, frame_id="lidar")
    fields = [PF(name=s[0], offset=s[1], datatype=s[2], count=1) for s in spec]
    return PC(header=header, height=1, width=width, fields=fields, is_bigendian=big_endian, point_step=step,
              row_step=width * step + row_pad, data=np.frombuffer(row, np.uint8), is_dense=True)


def write_bag(path: Path, kind: str, frames, topic: str = "/points", extra_topic: str | None = None, **layout):
    """A bag of ``frames`` [(timestamp_s, (N, 4) points)] in ``kind``: "ros1", "sqlite3" or "mcap"."""
    msgtype = "sensor_msgs/msg/PointCloud2"
    if kind == "ros1":
        from rosbags.rosbag1 import Writer

        with Writer(path) as w:
            conns = [w.add_connection(t, msgtype, typestore=ROS1) for t in [topic] + ([extra_topic] if extra_topic else [])]
            for stamp, pts in frames:
                for c in conns:
                    w.write(c, int(stamp * 1e9), ROS1.serialize_ros1(cloud_msg(pts, stamp=stamp, types=ROS1.types,
                                                                                **layout), msgtype))
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        with Writer(path, version=9, storage_plugin=plugin) as w:
            conns = [w.add_connection(t, msgtype, typestore=TS) for t in [topic] + ([extra_topic] if extra_topic else [])]
            for stamp, pts in frames:
                for c in conns:
                    w.write(c, int(stamp * 1e9), TS.serialize_cdr(cloud_msg(pts, stamp=stamp, **layout), msgtype))
    return path


def _frames(n=3, points=200, seed=0):
    rng = np.random.default_rng(seed)
    return [(100.0 + 0.1 * k, np.column_stack([rng.uniform(-20, 20, (points, 2)), rng.uniform(-1.5, 2, points),
                                                rng.integers(0, 255, points)]).astype(np.float32))
            for k in range(n)]


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
@pytest.mark.parametrize("layout", [dict(layout="xyzi"), dict(layout="padded", big_endian=True, row_pad=7)])
def test_read_bag_gives_the_points_written(tmp_path, kind, layout):
    frames = _frames()
    path = write_bag(tmp_path / ("b.bag" if kind == "ros1" else "b"), kind, frames, **layout)
    got = list(read_bag(path))
    assert [t for t, _ in got] == pytest.approx([t for t, _ in frames], abs=1e-6)
    for (_, want), (_, pts) in zip(frames, got):
        assert pts.dtype == np.float32 and pts.shape == (len(want), 4)
        np.testing.assert_array_equal(pts, want)


def test_a_lone_storage_file_and_topic_choice(tmp_path):
    path = write_bag(tmp_path / "b", "mcap", _frames(2), extra_topic="/other")
    with pytest.raises(ValueError, match="2 sensor_msgs/msg/PointCloud2 topics .*pass topic="):
        list(read_bag(path))
    storage = next(path.glob("*.mcap"))
    assert len(list(read_bag(storage, topic="/other"))) == 2  # the .mcap file itself, through its folder
    with pytest.raises(ValueError, match="no sensor_msgs/msg/PointCloud2 topic '/nope'"):
        list(read_bag(path, topic="/nope"))
    with pytest.raises(FileNotFoundError):
        list(read_bag(tmp_path / "missing.bag"))
    (tmp_path / "junk.bag").write_bytes(b"not a bag")
    with pytest.raises(ValueError, match="junk.bag: not a readable ROS bag"):
        list(read_bag(tmp_path / "junk.bag"))


def test_a_bag_without_tf_has_no_poses_and_names_its_frame(tmp_path):
    from flowkit.data.bag import cloud_frame_id, tf_poses

    path = write_bag(tmp_path / "b.bag", "ros1", _frames(2))
    assert tf_poses(path, cloud_frame_id(path)) is None and cloud_frame_id(path) == "lidar"
    with pytest.raises(ValueError, match="no sensor_msgs/msg/PointCloud2 message on /nope"):
        cloud_frame_id(path, "/nope")


def test_predict_streams_every_pair_of_a_bag(tmp_path):
    from flowkit.cli import main

    frames = _frames(4, points=400)
    path = write_bag(tmp_path / "drive", "sqlite3", frames)
    out = tmp_path / "flows"
    assert main(["predict", "--bag", str(path), "-o", str(out), "--model", str(ROOT / "models" / "zeroflow.onnx"),
                 "--ego-motion", "none"]) == 0
    index = json.loads((out / "index.json").read_text())
    assert [e["file"] for e in index["pairs"]] == [f"{k:06d}.npy" for k in range(3)]
    for k, entry in enumerate(index["pairs"]):
        flow = np.load(out / entry["file"])
        assert flow.shape == (400, 3) and flow.dtype == np.float32
        assert entry["timestamp_t"] == pytest.approx(frames[k][0])
    assert main(["predict", "--bag", str(path), "pc_t.npy", "-o", str(out)]) == 2  # a bag or two clouds, not both
    # By default, without /tf in the bag, the ego motion is estimated.
    assert main(["predict", "--bag", str(path), "-o", str(tmp_path / "est"), "--model", str(ROOT / "models" / "zeroflow.onnx")]) == 0
    estimated = json.loads((tmp_path / "est" / "index.json").read_text())["pairs"]
    assert len(estimated) == 3 and all(e["ego_source"] == "estimated" and e["ego_motion"] for e in estimated)
    assert main(["predict", "--bag", str(path), "-o", str(tmp_path / "tf"), "--ego-motion", "tf"]) == 2  # no /tf here


def test_the_node_style_example_publishes_a_flow_per_pair(tmp_path, capsys):
    from scripts import load_script

    path = write_bag(tmp_path / "b.bag", "ros1", _frames(3, points=400))
    rc = load_script("examples/ros_callback.py").main([str(path), "--model", str(ROOT / "models" / "zeroflow.onnx")])
    out = capsys.readouterr().out
    assert rc == 0 and "2 flows published" in out and out.count(" points, ") == 2


def _rigid(yaw, t):
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:3, 3] = t
    return T


def test_predict_takes_the_ego_motion_from_tf(tmp_path):
    """A sensor driving through a static scene: odom -> base_link on /tf (10 Hz poses at the sweeps'
    times and between them), base_link -> lidar on /tf_static. The pairs' ego motion is the true one."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from scipy.spatial.transform import Rotation

    from flowkit.cli import main
    from flowkit.data.bag import tf_poses
    from flowkit.runtime.geometry import invert_rigid, transform

    rng = np.random.default_rng(1)
    world = np.column_stack([rng.uniform(-30, 30, (3000, 2)), rng.uniform(-1.5, 2.5, 3000), np.zeros(3000)])
    mount = _rigid(0.0, [1.2, 0.0, 1.8])  # base_link <- lidar

    def base(t):  # odom <- base_link: 10 m/s with a slow turn
        return _rigid(0.05 * t, [10.0 * t, 0.5 * t * t, 0.0])

    stamps = [100.0, 100.1, 100.2]
    path = tmp_path / "tf"
    T_ = TS.types
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        pc = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=TS)
        tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=TS)
        tfs = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=TS)

        def tf_msg(parent, child, T, t):
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            sec = int(t)
            return T_["tf2_msgs/msg/TFMessage"](transforms=[T_["geometry_msgs/msg/TransformStamped"](
                header=T_["std_msgs/msg/Header"](stamp=T_["builtin_interfaces/msg/Time"](
                    sec=sec, nanosec=int(round((t - sec) * 1e9))), frame_id=parent), child_frame_id=child,
                transform=T_["geometry_msgs/msg/Transform"](
                    translation=T_["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                    rotation=T_["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))])

        w.write(tfs, int(99.9e9), TS.serialize_cdr(tf_msg("base_link", "lidar", mount, 99.9), "tf2_msgs/msg/TFMessage"))
        for t in np.arange(99.95, 100.26, 0.05):
            w.write(tf, int(t * 1e9), TS.serialize_cdr(tf_msg("odom", "base_link", base(t), t), "tf2_msgs/msg/TFMessage"))
        for t in stamps:
            sensor = base(t) @ mount  # odom <- lidar
            pts = transform(invert_rigid(sensor), world[:, :3])
            w.write(pc, int(t * 1e9), TS.serialize_cdr(cloud_msg(np.column_stack([pts, np.zeros(len(pts))])
                                                                  .astype(np.float32), stamp=t), "sensor_msgs/msg/PointCloud2"))
    pose_at = tf_poses(path, "lidar")
    np.testing.assert_allclose(pose_at(100.1), base(100.1) @ mount, atol=1e-4)
    np.testing.assert_allclose(pose_at(100.125), base(100.125) @ mount, atol=2e-3)  # between samples
    assert pose_at(101.0) is None  # outside the recorded span
    out = tmp_path / "flows"
    assert main(["predict", "--bag", str(path), "-o", str(out), "--model", str(ROOT / "models" / "zeroflow.onnx")]) == 0
    index = json.loads((out / "index.json").read_text())
    for k, entry in enumerate(index["pairs"]):
        want = np.linalg.solve(base(stamps[k + 1]) @ mount, base(stamps[k]) @ mount)
        assert entry["ego_source"] == "tf"
        np.testing.assert_allclose(np.array(entry["ego_motion"]), want, atol=2e-3)


def test_an_empty_sweep_skips_its_pairs_and_the_run_goes_on(tmp_path):
    from flowkit.cli import main

    frames = _frames(4, points=300)
    frames[2] = (frames[2][0], np.zeros((0, 4), np.float32))  # a dropout
    path = write_bag(tmp_path / "b.bag", "ros1", frames)
    out = tmp_path / "flows"
    model = str(ROOT / "models" / "zeroflow.onnx")
    assert main(["predict", "--bag", str(path), "-o", str(out), "--model", model, "--ego-motion", "none"]) == 0
    pairs = {e["file"]: e for e in json.loads((out / "index.json").read_text())["pairs"]}
    assert sorted(pairs) == ["000000.npy", "000001.npy", "000002.npy"]
    assert "skipped" in pairs["000001.npy"] and "skipped" in pairs["000002.npy"]
    assert np.load(out / "000000.npy").shape == (300, 3)
    assert main(["predict", "--bag", str(path), "-o", str(out), "--model", model, "--ego-motion", "none"]) == 0
    assert main(["predict", "--bag", str(path), "-o", str(out), "--details", "d.npz"]) == 2  # not with --bag


def test_tf_with_repeated_stamps_and_leading_slashes(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from flowkit.data.bag import tf_poses

    T_ = TS.types

    def tf_msg(parent, child, x, t):
        return T_["tf2_msgs/msg/TFMessage"](transforms=[T_["geometry_msgs/msg/TransformStamped"](
            header=T_["std_msgs/msg/Header"](stamp=T_["builtin_interfaces/msg/Time"](sec=int(t), nanosec=0),
                                             frame_id=parent), child_frame_id=child,
            transform=T_["geometry_msgs/msg/Transform"](translation=T_["geometry_msgs/msg/Vector3"](x=x, y=0.0, z=0.0),
                                                        rotation=T_["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))])

    path = tmp_path / "tf"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=TS)
        for t, x in ((1.0, 1.0), (1.0, 1.0), (2.0, 2.0), (3.0, 3.0)):  # stamp 1 twice, as two publishers do
            w.write(tf, int(t * 1e9), TS.serialize_cdr(tf_msg("/odom", "/velodyne", x, t), "tf2_msgs/msg/TFMessage"))
    pose_at = tf_poses(path, "velodyne")  # the cloud's header has no slash
    assert pose_at is not None and pose_at(1.5)[0, 3] == pytest.approx(1.5)
