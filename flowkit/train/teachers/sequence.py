"""Run a teacher on raw sensor frames and return labels in each frame's own coordinates.

Steps: label-free ground removal (:func:`flowkit.runtime.ground.ground_mask`, never a
dataset's ground-truth mask, so the same code runs on a user's logs), ego
compensation with the poses, the teacher fit, and conversion back to the
Argoverse 2 convention: ``points + flow`` is the point's position at ``t+1``
expressed in frame ``t+1``'s ego coordinates. Ground points are taken as
static, so their flow is the ego motion alone.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowkit.runtime.geometry import as_points, as_rigid, finite_rows, invert_rigid, transform
from flowkit.runtime.ground import GroundConfig, ground_mask


@dataclass
class Prepared:
    """Frames after ground removal and ego compensation into one common frame.

    ``clouds[t]`` are the non-ground finite points of frame ``t``
    (``points[t][keep[t]]``) in the common frame; ``to_common[t]`` maps frame
    ``t``'s ego coordinates into it. The common frame is the middle frame's
    ego frame, which keeps coordinates small over a long drive.
    """

    points: list          # (N_t, 3) float32 ego-frame xyz per frame
    keep: list            # (N_t,) bool: finite and not ground
    ground: list          # (N_t,) bool: estimated ground
    to_common: list       # 4x4 float64 per frame
    clouds: list          # (K_t, 3) float32 per frame, common frame


def prepare_frames(frames, ground_config: GroundConfig | None = None) -> Prepared:
    """Ground-remove and ego-compensate a list of frames (objects with ``points`` and ``pose``)."""
    if len(frames) < 2:
        raise ValueError(f"a sequence needs at least two frames, got {len(frames)}")
    cfg = ground_config or GroundConfig()
    poses = [as_rigid(f.pose, f"frames[{i}].pose") for i, f in enumerate(frames)]
    anchor = invert_rigid(poses[len(poses) // 2])
    points, keep, ground, to_common, clouds = [], [], [], [], []
    for i, f in enumerate(frames):
        xyz = as_points(f.points, f"frames[{i}].points")[:, :3].astype(np.float32)
        finite = finite_rows(xyz)
        g = np.zeros(len(xyz), dtype=bool)
        if finite.any():
            g[finite] = ground_mask(xyz[finite], cfg)
        k = finite & ~g
        A = anchor @ poses[i]
        points.append(xyz)
        keep.append(k)
        ground.append(g)
        to_common.append(A)
        clouds.append(transform(A, xyz[k]).astype(np.float32))
    return Prepared(points, keep, ground, to_common, clouds)


def to_frame_flow(prep: Prepared, t: int, motion_common: np.ndarray) -> np.ndarray:
    """AV2-convention flow of frame ``t`` from motion-only flow of its kept points (common frame)."""
    A_t, A_next = prep.to_common[t], prep.to_common[t + 1]
    xyz = prep.points[t]
    # Static everywhere, then add each kept point's own motion (rotated into
    # ego_t axes) before moving everything into frame t+1's ego coordinates.
    moved = xyz.astype(np.float64).copy()
    moved[prep.keep[t]] += motion_common.astype(np.float64) @ A_t[:3, :3]
    step = invert_rigid(A_next) @ A_t
    flow = (transform(step, moved) - xyz).astype(np.float32)
    flow[~finite_rows(xyz)] = np.nan
    return flow


def label_frames(frames, teacher, ground_config: GroundConfig | None = None, timestamps=None) -> list[dict]:
    """Pseudo-label every frame but the last.

    Returns one dict per frame with ``flow`` (N_t, 3) float32 in the AV2
    convention, ``valid`` (finite input rows whose flow is finite) and
    ``ground`` (the estimated ground mask).
    """
    prep = prepare_frames(frames, ground_config)
    n = len(prep.clouds)
    if getattr(teacher, "name", None) == "eulerflow":
        motion = teacher.fit(prep.clouds, timestamps=timestamps)
    elif getattr(teacher, "sensor_frame", False):
        # A network trained in the sensor frame of t+1 (a flowkit model) sees each pair there;
        # its motion vectors are rotated back into the common frame's axes.
        motion = []
        for t in range(n - 1):
            to_t1 = invert_rigid(prep.to_common[t + 1])
            m = teacher.fit(transform(to_t1, prep.clouds[t]), transform(to_t1, prep.clouds[t + 1]))
            motion.append(np.asarray(m, dtype=np.float64) @ prep.to_common[t + 1][:3, :3].T)
    else:
        # Pair teachers see each pair in one frame; its coordinates are the
        # common frame's, which only differs from frame t's by a rigid motion.
        motion = [teacher.fit(prep.clouds[t], prep.clouds[t + 1]) for t in range(n - 1)]
    labels = []
    for t in range(n - 1):
        flow = to_frame_flow(prep, t, motion[t])
        labels.append({"flow": flow, "valid": finite_rows(flow), "ground": prep.ground[t]})
    return labels
