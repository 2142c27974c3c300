"""Baseline scene flow methods: the yardsticks every table prints.

All three take the estimator's signature, ``f(pc_t, pc_t1, *, ego_motion=None)``,
and return (N, 3) float32 flow for every row of ``pc_t`` in the Argoverse 2
convention (``pc_t + flow`` lands in ``pc_t1``'s coordinates, ego motion
included). ``ego_motion`` is the 4x4 transform frame t+1 <- frame t; when given,
``pc_t`` is first brought into ``pc_t1``'s frame and the ego part is added back
to the output.

- :func:`zero_flow`: ego motion only (no object moves). After compensation it
  scores exactly 1.0 Dynamic Normalized EPE.
- :func:`nearest_neighbor_flow`: each non-ground point moves to its nearest
  non-ground neighbour in ``pc_t1``; matches further than 2 m are dropped
  (no object motion), as in the baseline of Chodosh et al.
- :func:`icp_flow`: one rigid transform fitted by point-to-point ICP between
  the non-ground clouds, applied to every point (it refines, or with no
  ``ego_motion`` estimates, the ego motion; movers get no motion of their own).

Rows of ``pc_t`` with NaN or inf coordinates get NaN flow; non-finite rows of
``pc_t1`` are ignored. scipy is needed by the last two (``flowkit[trackflow]``).
"""
from __future__ import annotations

import numpy as np

from flowkit.runtime.geometry import as_points, as_rigid, finite_rows, rigid_flow, transform
from flowkit.runtime.ground import ground_mask

NN_MAX_DISTANCE_M = 2.0


def _prepare(pc_t, pc_t1, ego_motion):
    """Validated float64 xyz of both clouds, the ego transform, and finite-row masks."""
    a = as_points(pc_t, "pc_t")
    b = as_points(pc_t1, "pc_t1")
    T = np.eye(4) if ego_motion is None else as_rigid(ego_motion, "ego_motion")
    xa = a[:, :3].astype(np.float64)
    xb = b[:, :3].astype(np.float64)
    return xa, xb, T, finite_rows(xa), finite_rows(xb)


def _non_ground(xyz: np.ndarray, finite: np.ndarray, remove_ground: bool) -> np.ndarray:
    keep = finite.copy()
    if remove_ground and keep.any():
        keep[keep] = ~ground_mask(xyz[keep])
    return keep


def _kdtree(points):
    try:
        from scipy.spatial import cKDTree
    except ImportError as exc:  # scipy is an optional extra of the runtime
        raise ImportError("this baseline needs scipy: pip install 'flowkit[trackflow]'") from exc
    return cKDTree(points)


def _finish(ego_flow: np.ndarray, finite: np.ndarray) -> np.ndarray:
    out = ego_flow.astype(np.float32)
    out[~finite] = np.nan
    return out


def zero_flow(pc_t, pc_t1, *, ego_motion=None) -> np.ndarray:
    """Ego-motion-only flow: ``T p - p`` (zeros when ``ego_motion`` is None)."""
    xa, _, T, fa, _ = _prepare(pc_t, pc_t1, ego_motion)
    return _finish(rigid_flow(T, np.where(fa[:, None], xa, 0.0)), fa)


def nearest_neighbor_flow(pc_t, pc_t1, *, ego_motion=None, max_distance_m: float = NN_MAX_DISTANCE_M,
                          remove_ground: bool = True) -> np.ndarray:
    """Move each non-ground point of ``pc_t`` to its nearest non-ground point of ``pc_t1``.

    Matches further than ``max_distance_m`` (after ego compensation) and ground
    points (``flowkit.runtime.ground.ground_mask``; skip with ``remove_ground=False``
    for clouds that are already ground-removed) get ego-only flow.
    """
    xa, xb, T, fa, fb = _prepare(pc_t, pc_t1, ego_motion)
    moved = transform(T, np.where(fa[:, None], xa, 0.0))  # pc_t in pc_t1's frame
    flow = moved - xa
    src = _non_ground(xa, fa, remove_ground)
    dst = _non_ground(xb, fb, remove_ground)
    if src.any() and dst.any():
        tree = _kdtree(xb[dst])
        dist, idx = tree.query(moved[src], k=1, distance_upper_bound=max_distance_m)
        hit = np.isfinite(dist)
        rows = np.flatnonzero(src)[hit]
        flow[rows] += xb[dst][idx[hit]] - moved[rows]
    return _finish(flow, fa)


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform dst <- src (4x4) for paired points."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])  # no reflections
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


def icp_transform(src: np.ndarray, dst: np.ndarray, *, max_iterations: int = 80,
                  max_correspondence_m: float = 5.0, min_correspondence_m: float = 0.25,
                  tolerance_m: float = 1e-4, max_points: int = 20000, seed: int = 0) -> np.ndarray:
    """Point-to-point ICP: the 4x4 rigid transform that maps ``src`` onto ``dst``.

    Correspondences further than a threshold are dropped each round (trimmed
    ICP), so movers and clutter do not drag the fit. The threshold shrinks from
    ``max_correspondence_m`` to ``min_correspondence_m`` (x0.8 per round): a
    wide start captures the initial offset, a tight end limits the bias that
    sparse lidar rings give point-to-point matching. ``src`` is subsampled to
    ``max_points`` (fixed seed, so results repeat). Returns the identity when
    either cloud has fewer than 3 points.
    """
    if len(src) < 3 or len(dst) < 3:
        return np.eye(4)
    if len(src) > max_points:
        src = src[np.random.default_rng(seed).choice(len(src), max_points, replace=False)]
    tree = _kdtree(dst)
    radius = float(np.abs(src).max())
    T = np.eye(4)
    cur = src
    for i in range(max_iterations):
        limit = max(min_correspondence_m, max_correspondence_m * 0.8 ** i)
        dist, idx = tree.query(cur, k=1, distance_upper_bound=limit)
        ok = np.isfinite(dist)
        if ok.sum() < 3:
            break
        step = _kabsch(cur[ok], dst[idx[ok]])
        T = step @ T
        cur = transform(step, cur)
        # Converged when, at the final threshold, no source point moved more than the tolerance.
        moved = np.linalg.norm(step[:3, 3]) + np.linalg.norm(step[:3, :3] - np.eye(3), 2) * radius
        if limit == min_correspondence_m and moved < tolerance_m:
            break
    return T


def icp_flow(pc_t, pc_t1, *, ego_motion=None, remove_ground: bool = True, **icp_options) -> np.ndarray:
    """Flow of one rigid transform fitted by ICP between the non-ground clouds.

    With ``ego_motion`` ICP starts from the compensated cloud and only refines;
    without it ICP estimates the ego motion from scratch (good for small
    inter-frame motion, as at 10 Hz). The transform is applied to every point,
    ground included. Extra keywords go to :func:`icp_transform`.
    """
    xa, xb, T, fa, fb = _prepare(pc_t, pc_t1, ego_motion)
    xa0 = np.where(fa[:, None], xa, 0.0)
    moved = transform(T, xa0)
    src = _non_ground(xa, fa, remove_ground)
    dst = _non_ground(xb, fb, remove_ground)
    refine = icp_transform(moved[src], xb[dst], **icp_options)
    return _finish(transform(refine @ T, xa0) - xa0, fa)

