"""Tracked boxes -> per-point rigid flow.

A point inside a tracked box at t moves with that box: the box's rigid motion
from t to t+1 is a rotation about the box centre plus a translation,
``M = pose_{t+1} @ inv(pose_t)``. Every other point is static in the world and
gets ego-only flow.
"""
from __future__ import annotations

import numpy as np

from flowkit.runtime.geometry import finite_rows, invert_rigid
from flowkit.runtime.neighbours import PointTree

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
    with np.errstate(over="ignore"):
        flow = flow.astype(np.float32)
    # Rows that are not finite, or whose flow does not fit in float32, are NaN rows.
    flow[~(finite_rows(xyz) & finite_rows(flow))] = np.nan
    return flow, which


def _segment_sum(values: np.ndarray, seg: np.ndarray, n: int) -> np.ndarray:
    """Per-segment sums of (K,) or (K, D) values."""
    if values.ndim == 1:
        return np.bincount(seg, values, minlength=n)
    return np.stack([np.bincount(seg, values[:, d], minlength=n) for d in range(values.shape[1])], axis=1)


def _move(src: np.ndarray, seg: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Apply each point's own box transform ``M[seg]``."""
    return np.einsum("nij,nj->ni", M[seg, :3, :3], src) + M[seg, :3, 3]


def alignment_costs(src: np.ndarray, seg: np.ndarray, tree: PointTree, M: np.ndarray, cap: float = 0.5) -> np.ndarray:
    """Per box: mean nearest-neighbour distance of its moved points, each capped at ``cap``.

    ``src`` (K, 3) are the points of all boxes, ``seg`` (K,) their box index,
    ``M`` (B, 4, 4) one motion per box.
    """
    d, _ = tree.query(_move(src, seg, M), cap)
    n = len(M)
    count = np.maximum(np.bincount(seg, minlength=n), 1)
    return np.bincount(seg, np.minimum(d, cap), minlength=n) / count


def refine_motions(src: np.ndarray, seg: np.ndarray, tree: PointTree, dst: np.ndarray, M0: np.ndarray, *,
                   rotate=True, vertical=True, iterations: int = 6, max_dist: float = 0.5, min_points: int = 8):
    """ICP of every box's points at t onto the cloud at t+1, all boxes at once.

    Why: a box fitted to a partial view moves with the visible part of the
    object (its centre jumps when a side comes into view), while the points
    themselves overlap closely between two 10 Hz sweeps. Starting from
    ``M0`` (B, 4, 4), each step matches the moved points to their nearest
    neighbours in ``dst`` (within ``max_dist``, shrinking to 0.15 m) and
    solves, per box, the least-squares rigid motion about z (x, y, yaw, dz)
    in closed form (a 2D Kabsch over per-box sums, so one KD-tree query
    serves all boxes). ``rotate`` (bool or (B,) bool): False fits translation
    only, for objects too small for a heading change to be observable.
    ``vertical`` (bool or (B,) bool): False keeps dz at 0, for small objects whose
    few scan rings shift in height between sweeps and would pull the fit up or down.
    Returns ``(M, ok)``; ``ok`` is False for boxes that ever had fewer than
    ``min_points`` matches (keep their old motion).
    """
    n = len(M0)
    M = M0.copy()
    ok_box = np.ones(n, bool)
    rot = np.broadcast_to(np.asarray(rotate, bool), (n,))
    vert = np.broadcast_to(np.asarray(vertical, bool), (n,))
    radius = max_dist
    for _ in range(iterations):
        moved = _move(src, seg, M)
        d, j = tree.query(moved, radius)
        hit = np.isfinite(d)
        sg, a, b = seg[hit], moved[hit], dst[j[hit]]
        cnt = np.bincount(sg, minlength=n)
        ok_box &= cnt >= min_points
        c = np.maximum(cnt, 1)[:, None]
        ms, md = _segment_sum(a, sg, n) / c, _segment_sum(b, sg, n) / c
        ac, bc = a[:, :2] - ms[sg, :2], b[:, :2] - md[sg, :2]
        num = np.bincount(sg, ac[:, 0] * bc[:, 1] - ac[:, 1] * bc[:, 0], minlength=n)
        den = np.bincount(sg, ac[:, 0] * bc[:, 0] + ac[:, 1] * bc[:, 1], minlength=n)
        th = np.where(rot, np.arctan2(num, den), 0.0)
        co, si = np.cos(th), np.sin(th)
        step = np.tile(np.eye(4), (n, 1, 1))
        step[:, 0, 0], step[:, 0, 1], step[:, 1, 0], step[:, 1, 1] = co, -si, si, co
        step[:, :2, 3] = md[:, :2] - np.einsum("nij,nj->ni", step[:, :2, :2], ms[:, :2])
        step[:, 2, 3] = np.where(vert, md[:, 2] - ms[:, 2], 0.0)
        step[~ok_box] = np.eye(4)
        M = step @ M
        radius = max(0.15, 0.6 * radius)
    return M, ok_box
