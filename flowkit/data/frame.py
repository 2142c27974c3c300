"""One lidar sweep with its pose and optional ground truth.

Conventions (the Argoverse 2 ones, so real and synthetic data read alike):

- ``points`` are in the ego frame at the sweep's timestamp (x forward, y left,
  z up), float32, columns x, y, z and optionally intensity.
- ``pose`` maps ego coordinates to world coordinates (world <- ego).
- ``flow`` is where each point is at the next sweep, expressed in the NEXT
  sweep's ego frame, minus the point: ``points + flow`` lies in ``pc_t1``'s
  coordinates, so it includes the ego motion.
- ``flow_compensated`` is the object motion alone, in THIS sweep's axes
  (zero on static points). The two are related by
  ``flow = rigid_flow(T, p) + R @ m`` with ``T = ego_motion(frame_t, frame_t1)``
  and ``R`` its rotation block.

Label fields are ``None`` for unlabelled logs.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from flowkit.runtime.geometry import as_points, as_rigid, invert_rigid

# The names a point file or a PointCloud2 may give its intensity field, in the order they are tried.
INTENSITY_NAMES = ("intensity", "reflectance", "i", "remission", "scalar_intensity")
LABEL_FIELDS = ("classes", "instance", "boxes", "is_ground", "flow", "flow_compensated")


@dataclass(eq=False)  # arrays have no single truth value; compare fields explicitly
class Frame:
    points: np.ndarray                 # (N, 3+) float32, ego frame
    pose: np.ndarray                   # (4, 4) float64, world <- ego
    timestamp: float = 0.0             # seconds
    classes: np.ndarray | None = None  # (N,) int16 index into class_names, -1 = background
    class_names: tuple = field(default_factory=tuple)
    instance: np.ndarray | None = None  # (N,) int32 track id, 0 = background
    boxes: np.ndarray | None = None    # (M, 9) float64 x y z l w h yaw class_index track_id, ego frame
    is_ground: np.ndarray | None = None  # (N,) bool
    flow: np.ndarray | None = None     # (N, 3) float32, AV2 convention (includes ego motion)
    flow_compensated: np.ndarray | None = None  # (N, 3) float32, object motion in this frame's axes

    def __post_init__(self):
        self.points = as_points(self.points, "points")
        self.pose = as_rigid(self.pose, "pose")
        self.timestamp = float(self.timestamp)
        self.class_names = tuple(str(c) for c in self.class_names)
        n = len(self.points)
        for name, width in (("classes", None), ("instance", None), ("is_ground", None),
                            ("flow", 3), ("flow_compensated", 3)):
            value = getattr(self, name)
            if value is None:
                continue
            value = np.asarray(value)
            shape = (n,) if width is None else (n, width)
            if value.shape != shape:
                raise ValueError(f"{name} must have shape {shape} to match points, got shape={value.shape}, dtype={value.dtype}")
            setattr(self, name, value)
        if self.boxes is not None:
            boxes = np.asarray(self.boxes, dtype=np.float64)
            if boxes.ndim != 2 or boxes.shape[1] != 9:
                raise ValueError(f"boxes must have shape (M, 9), got shape={boxes.shape}, dtype={boxes.dtype}")
            self.boxes = boxes

    @property
    def xyz(self) -> np.ndarray:
        """The x, y, z columns as float32."""
        return np.ascontiguousarray(self.points[:, :3], dtype=np.float32)

    @property
    def labelled(self) -> bool:
        return self.flow is not None

    def ego_motion_to(self, next_frame: "Frame") -> np.ndarray:
        """4x4 transform next frame <- this frame (see :func:`ego_motion`)."""
        return ego_motion(self, next_frame)

    def label_dict(self) -> dict:
        """The label fields that are present, by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name in LABEL_FIELDS and getattr(self, f.name) is not None}


def ego_motion(frame_t: Frame, frame_t1: Frame) -> np.ndarray:
    """Rigid transform that maps frame t ego coordinates into frame t+1's: ``inv(pose_t1) @ pose_t``."""
    return invert_rigid(frame_t1.pose) @ frame_t.pose
