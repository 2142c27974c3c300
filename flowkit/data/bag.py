"""Point clouds from ROS bags without ROS: ``sensor_msgs/PointCloud2`` in ROS1 ``.bag``, ROS2
``.db3`` (sqlite3) and ``.mcap`` recordings, read with the ``rosbags`` library (``flowkit[ros]``).

``read_bag(path, topic=None)`` yields ``(timestamp_s, points)`` per message, points as an (N, 3)
or (N, 4) float32 array (x, y, z and, when the message has it, intensity), decoded by field name
from any point layout: any ``point_step``, field order, padding, row padding and byte order.
"""
from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator

import numpy as np

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
# sensor_msgs/PointField datatypes.
_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def bag_root(path) -> Path:
    """What the reader opens: a ROS2 bag is a folder (metadata.yaml and storage files), so a lone
    .db3 or .mcap file is read through its folder; a ROS1 bag is its one file."""
    path = Path(path)
    return path.parent if path.suffix in (".db3", ".mcap") and path.is_file() else path


def _reader(path: Path):
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise ImportError("reading ROS bags needs rosbags: pip install 'flowkit[ros]'") from None
    # Bags without embedded definitions (ROS2 sqlite) decode with the standard message types.
    return AnyReader([bag_root(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE))


@contextlib.contextmanager
def _opened(path: Path):
    if not path.exists():
        raise FileNotFoundError(f"no such bag: {path}")
    reader = _reader(path)
    try:
        reader.open()
    except Exception as exc:  # rosbags' own error types
        raise ValueError(f"{path}: not a readable ROS bag ({type(exc).__name__}: {exc})") from None
    try:
        yield reader
    finally:
        reader.close()


def read_bag(path, topic: str | None = None) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(timestamp_s, points)`` for every PointCloud2 message of ``topic`` in time order.

    ``topic`` None: the bag's only PointCloud2 topic (a ValueError lists them when there are
    several). The timestamp is the message header's stamp (the bag's receive time when the stamp
    is zero). Raises FileNotFoundError for a missing path and ValueError naming the bag for one
    that cannot be read, has no such topic, or holds a malformed message.
    """
    path = Path(path)
    with _opened(path) as reader:
        clouds = sorted({c.topic for c in reader.connections if c.msgtype == POINTCLOUD2})
        if topic is None:
            if not clouds:
                raise ValueError(f"{path}: no {POINTCLOUD2} topic")
            if len(clouds) > 1:
                raise ValueError(f"{path}: {len(clouds)} {POINTCLOUD2} topics {clouds}; pass topic= to pick one")
            topic = clouds[0]
        elif topic not in clouds:
            raise ValueError(f"{path}: no {POINTCLOUD2} topic {topic!r} (PointCloud2 topics: {clouds})")
        conns = [c for c in reader.connections if c.topic == topic]
        for k, (conn, t_ns, raw) in enumerate(reader.messages(connections=conns)):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                points = decode_pointcloud2(msg)
            except ValueError as exc:
                raise ValueError(f"{path}: message {k} on {topic}: {exc}") from None
            except Exception as exc:
                raise ValueError(f"{path}: message {k} on {topic} cannot be decoded "
                                 f"({type(exc).__name__}: {exc})") from None
            stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            yield (stamp if stamp > 0 else t_ns * 1e-9), points


def decode_pointcloud2(msg) -> np.ndarray:
    """x, y, z [, intensity] of a PointCloud2 message as float32, by field name."""
    from flowkit.data.frame import INTENSITY_NAMES

    fields = {f.name.lower(): f for f in msg.fields}
    for axis in "xyz":
        if axis not in fields:
            raise ValueError(f"no '{axis}' field (fields: {sorted(fields)})")
    names = list("xyz") + [n for n in INTENSITY_NAMES if n in fields][:1]
    order = ">" if msg.is_bigendian else "<"
    step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step <= 0 or width < 0 or height < 0 or int(msg.row_step) < width * step:
        raise ValueError(f"inconsistent layout: point_step {step}, width {width}, row_step {msg.row_step}")
    if data.size < height * int(msg.row_step):
        raise ValueError(f"data holds {data.size} bytes, the layout needs {height * int(msg.row_step)}")
    dtypes = {}
    for n in names:
        f = fields[n]
        if f.datatype not in _FIELD_TYPES:
            raise ValueError(f"field {n!r} has unknown datatype {f.datatype}")
        dt = np.dtype(order + _FIELD_TYPES[f.datatype])
        if f.offset + dt.itemsize > step:
            raise ValueError(f"field {n!r} at offset {f.offset} does not fit a {step}-byte point")
        dtypes[n] = (dt, int(f.offset))
    record = np.dtype({"names": names, "formats": [dtypes[n][0] for n in names],
                       "offsets": [dtypes[n][1] for n in names], "itemsize": step})
    # Rows may be padded past width * point_step: cut each row to its points.
    rows = data[:height * int(msg.row_step)].reshape(height, int(msg.row_step))[:, :width * step]
    points = np.ascontiguousarray(rows).view(record).reshape(-1)
    return np.column_stack([points[n].astype(np.float32) for n in names]) if len(points) else \
        np.zeros((0, len(names)), np.float32)


TF_TOPICS = ("/tf", "/tf_static")
TFMESSAGE = "tf2_msgs/msg/TFMessage"


def cloud_frame_id(path, topic: str | None = None) -> str:
    """The ``header.frame_id`` of the first PointCloud2 message of ``topic`` (see :func:`read_bag`)."""
    path = Path(path)
    with _opened(path) as reader:
        conns = [c for c in reader.connections if c.msgtype == POINTCLOUD2 and (topic is None or c.topic == topic)]
        # (rosbags reads every connection when given none)
        for conn, _, raw in reader.messages(connections=conns[:1]) if conns else ():
            return reader.deserialize(raw, conn.msgtype).header.frame_id
    raise ValueError(f"{path}: no {POINTCLOUD2} message{' on ' + topic if topic else ''}")


def tf_poses(path, frame_id: str):
    """``pose_at(timestamp_s) -> 4x4 | None`` from the bag's ``/tf`` and ``/tf_static``: the pose of
    ``frame_id`` in the root frame of its transform tree (``odom``, ``map``, ...), each moving edge
    interpolated in time (translation linearly, rotation by slerp) and None outside its recorded
    span. None when the bag has no transforms reaching ``frame_id``."""
    from scipy.spatial.transform import Rotation, Slerp

    path = Path(path)
    edges = {}  # child -> (parent, static, [(t, translation, quaternion xyzw)])
    with _opened(path) as reader:
        conns = [c for c in reader.connections if c.topic in TF_TOPICS and c.msgtype == TFMESSAGE]
        for conn, t_ns, raw in reader.messages(connections=conns) if conns else ():  # none: rosbags would read all
            for tr in reader.deserialize(raw, conn.msgtype).transforms:
                t = tr.header.stamp.sec + 1e-9 * tr.header.stamp.nanosec or t_ns * 1e-9
                v, q = tr.transform.translation, tr.transform.rotation
                # tf2 drops a leading "/" (ROS1 bags often keep it in /tf but not in the clouds' header).
                child, parent = tr.child_frame_id.lstrip("/"), tr.header.frame_id.lstrip("/")
                entry = edges.setdefault(child, [parent, True, []])
                entry[1] = entry[1] and conn.topic == "/tf_static"  # one sample on /tf: a moving edge
                entry[2].append((t, (v.x, v.y, v.z), (q.x, q.y, q.z, q.w)))
    chain, frame, seen = [], frame_id.lstrip("/"), set()
    while frame in edges and frame not in seen:  # a cycle in the tree ends the chain
        seen.add(frame)
        chain.append(edges[frame])
        frame = edges[frame][0]
    if not chain or frame in seen:
        return None
    lookups = []
    for parent, static, samples in chain:
        samples.sort(key=lambda s: s[0])
        # One sample per stamp (several publishers, replays): interpolation needs increasing times.
        samples = [smp for k, smp in enumerate(samples) if k == 0 or smp[0] > samples[k - 1][0]]
        times = np.array([s[0] for s in samples])
        trans = np.array([s[1] for s in samples])
        rots = Rotation.from_quat([s[2] for s in samples])
        slerp = Slerp(times, rots) if len(samples) > 1 and not static else None
        lookups.append((static or len(samples) == 1, times, trans, rots, slerp))

    def pose_at(t: float):
        T = np.eye(4)
        for fixed, times, trans, rots, slerp in lookups:  # child up to the root
            if fixed:
                R, p = rots[-1].as_matrix(), trans[-1]
            elif not times[0] <= t <= times[-1]:
                return None
            else:
                R, p = slerp([t]).as_matrix()[0], np.array([np.interp(t, times, trans[:, j]) for j in range(3)])
            E = np.eye(4)
            E[:3, :3], E[:3, 3] = R, p
            T = E @ T  # parent <- child, composed towards the root
        return T

    return pose_at
