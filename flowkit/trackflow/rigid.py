"""Tracked boxes -> per-point rigid flow.

A point inside a tracked box at t moves with that box: the box's rigid motion
from t to t+1 is a rotation about the box centre plus a translation,
``M = pose_{t+1} @ inv(pose_t)``. Every other point is static in the world and
gets ego-only flow.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from flowkit.geometry import invert_rigid

from .boxes import Boxes


def box_motion(boxes_t: Boxes, boxes_t1: Boxes) -> np.ndarray:
    """(M, 4, 4) rigid motions taking box m at t onto box m at t+1 (same frame)."""
    if len(boxes_t) != len(boxes_t1):
        raise ValueError(f"boxes_t and boxes_t1 must pair up, got {len(boxes_t)} and {len(boxes_t1)}")
    P0, P1 = boxes_t.poses(), boxes_t1.poses()
    inv0 = np.stack([invert_rigid(p) for p in P0]) if len(P0) else P0
    return P1 @ inv0


def rigid_point_flow(xyz: np.ndarray, boxes_t: Boxes, motions: np.ndarray, *, margin: float = 0.2,
                     margin_z: float = 0.1, ego_motion: np.ndarray | None = None,
                     which: np.ndarray | None = None):
    """Flow for ``xyz`` (N, 3) at t: ``E M_b p - p`` inside box b, ``E p - p`` elsewhere.

    ``boxes_t`` and ``motions`` are in the frame of ``xyz``; ``ego_motion``
    (4x4, frame t+1 <- frame t, identity when None) carries the result into
    the t+1 frame. ``margin`` grows each box in length and width for the
    membership test, ``margin_z`` in height (a little, so that points on the
    top face survive float32 rounding without reaching far into the road). Returns ``(flow float32 (N, 3), box_index (N,))``.
    Non-finite rows come back as NaN rows.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    E = np.eye(4) if ego_motion is None else np.asarray(ego_motion, np.float64)
    if which is None:  # the caller may already know each point's box
        which = boxes_t.point_box_index(xyz, margin=margin, margin_z=margin_z)
    moved = xyz.copy()
    inside = which >= 0
    if inside.any():
        M = motions[which[inside]]
        p = xyz[inside]
        moved[inside] = np.einsum("nij,nj->ni", M[:, :3, :3], p) + M[:, :3, 3]
    with np.errstate(invalid="ignore"):  # NaN rows stay NaN
        flow = moved @ E[:3, :3].T + E[:3, 3] - xyz
    flow[~np.isfinite(xyz).all(axis=1)] = np.nan
    return flow.astype(np.float32), which


def _fit_yaw_rigid(src: np.ndarray, dst: np.ndarray, rotate: bool = True) -> np.ndarray:
    """Least-squares rigid motion about z (x, y, yaw, plus dz) taking src to dst."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src[:, :2] - ms[:2], dst[:, :2] - md[:2]
    # 2D Kabsch: the angle that best aligns the centred point sets.
    num = np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    den = np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])
    th = np.arctan2(num, den) if rotate else 0.0
    c, s = np.cos(th), np.sin(th)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = md[:2] - T[:2, :2] @ ms[:2]
    T[2, 3] = md[2] - ms[2]
    return T


def alignment_cost(src: np.ndarray, tree: cKDTree, M: np.ndarray, cap: float = 0.5) -> float:
    """Mean nearest-neighbour distance of the moved points, each capped at ``cap``."""
    d, _ = tree.query(src @ M[:3, :3].T + M[:3, 3], distance_upper_bound=cap)
    return float(np.minimum(d, cap).mean())


def refine_motion(src: np.ndarray, tree: cKDTree, dst: np.ndarray, M0: np.ndarray, *, iterations: int = 8,
                  max_dist: float = 0.5, min_points: int = 8, rotate: bool = True) -> np.ndarray | None:
    """Refine a box motion by ICP of the box's points at t onto the cloud at t+1.

    Why: a box fitted to a partial view moves with the visible part of the
    object (its centre jumps when a side comes into view), while the points
    themselves overlap closely between two 10 Hz sweeps. Starting from the
    tracker's motion ``M0``, each step matches the moved points to their
    nearest neighbours in ``dst`` (within ``max_dist``, shrinking) and solves
    the rigid motion about z in closed form (``rotate=False``: translation
    only, for objects too small for their heading change to be observable).
    Returns None when too few points match, so the caller keeps ``M0``.
    """
    if len(src) < min_points:
        return None
    M = M0.copy()
    radius = max_dist
    for _ in range(iterations):
        moved = src @ M[:3, :3].T + M[:3, 3]
        d, j = tree.query(moved, distance_upper_bound=radius)
        ok = np.isfinite(d)
        if ok.sum() < min_points:
            return None
        step = _fit_yaw_rigid(moved[ok], dst[j[ok]], rotate)
        M = step @ M
        radius = max(0.15, 0.6 * radius)
        if np.abs(step[:3, 3]).max() < 1e-3 and radius == 0.15:
            break  # settled at the final matching radius (1 mm steps)
    return M
