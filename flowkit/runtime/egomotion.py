"""Ego-motion estimation between two lidar sweeps (robust point-to-plane ICP).

``estimate(pc_t, pc_t1)`` returns the 4x4 rigid transform *frame t+1 <- frame t*:
``transform(T, pc_t)`` lies on ``pc_t1``'s static structure. This is the
``ego_motion`` argument of :meth:`flowkit.Estimator.predict`.

How, and why:

- Ground points are removed first (:func:`flowkit.runtime.ground.ground_mask`). A
  spinning lidar draws the same rings on the road in every sweep, wherever
  the vehicle is, so point-to-point matches on the road pull the estimate
  towards "no motion". A thinned set of ground points is kept for the
  point-to-plane term only (``ground_weight``): their normals are vertical,
  so they fix height, roll and pitch without that bias.
- Coarse to fine: both clouds are voxel-averaged at each level of
  ``voxels``; the match gate shrinks with the voxel, so the first level
  captures motions of a couple of metres and the last one refines to cm.
- Point-to-plane residuals with normals from the target's local covariance,
  Huber-weighted, so points on moving objects (which do not fit the rigid
  motion) lose influence instead of biasing it.
- Far outliers cannot steer it: the working frame is centred on the source's
  median (one point at 1e10 m moves a mean by that much / N), and points
  farther than ``max_range`` from it are left out, so voxel keys stay small
  integers and no single row can merge or stretch the voxel grid.

scipy's KD-tree does the neighbour search; scipy is imported inside the
function, so ``import flowkit`` does not need it (it ships with the
``trackflow`` extra).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowkit.runtime.geometry import as_points, as_rigid, finite_rows, xyz32
from flowkit.runtime.ground import ground_mask


class DegenerateEgoMotionWarning(UserWarning):
    """The clouds do not constrain every direction of the motion (a plane, a line, a corridor):
    the estimate along that direction is a guess. :meth:`flowkit.Estimator.predict` warns with it."""


@dataclass(frozen=True)
class EgoMotionInfo:
    """Diagnostics of one estimate."""
    inlier_fraction: float   # source points matched within the last gate
    rmse: float              # point-to-plane RMS residual of the matched points, m
    iterations: int          # total ICP iterations over all levels
    weakest_share: float     # share of the normals' weight along the least constrained translation (<= 1/3)
    degenerate: bool         # weakest_share < 0.005: a direction is barely observable (corridor, open field)
    n_source: int            # points used from pc_t at the finest level
    n_target: int            # points used from pc_t1 at the finest level


def _voxel_mean(xyz: np.ndarray, voxel: float, weight: np.ndarray | None = None):
    """Weighted centroid of the points in each occupied voxel, and the voxel weights."""
    key = np.floor(xyz / voxel).astype(np.int64)
    key -= key.min(axis=0)
    dims = key.max(axis=0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0 ** 62:
        flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
        _, inv = np.unique(flat, return_inverse=True)
    else:  # a flat index would overflow int64 and merge distant voxels (tiny voxels over a wide cloud)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
    m = int(inv.max()) + 1
    w = np.ones(len(xyz)) if weight is None else weight
    total = np.bincount(inv, weights=w, minlength=m)
    out = np.empty((m, 3))
    for c in range(3):
        out[:, c] = np.bincount(inv, weights=xyz[:, c] * w, minlength=m) / total
    return out, total


def _pyramid(xyz: np.ndarray, voxels) -> list:
    """Voxel centroids for each voxel size, built finest first: each coarser
    level averages the finer centroids (weighted by their point counts), so
    only the finest level sorts the full cloud."""
    if len(xyz) == 0:
        return [np.zeros((0, 3)) for _ in voxels]
    order = np.argsort(voxels)
    out = [None] * len(voxels)
    pts, w = xyz, None
    for i in order:
        pts, w = _voxel_mean(pts, voxels[i], w)
        out[i] = pts
    return out


def _normals(tree, pts: np.ndarray, at: np.ndarray, k: int, workers: int):
    """Unit normals of ``pts[at]`` from their k nearest neighbours, and a planarity score in [0, 1].

    Planarity is (l2 - l1) / l3 of the neighbourhood covariance eigenvalues:
    near 1 on walls and road, near 0 on foliage and on lines (one lidar ring),
    whose normal is undetermined.
    """
    k = min(k, len(pts))
    _, nb = tree.query(pts[at], k=k, workers=workers)
    nbp = pts[nb]  # (M, k, 3)
    centred = nbp - nbp.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", centred, centred) / k
    w, v = np.linalg.eigh(cov)  # ascending eigenvalues
    planarity = (w[:, 1] - w[:, 0]) / np.maximum(w[:, 2], 1e-12)
    return v[:, :, 0], np.clip(planarity, 0.0, 1.0)


def _skew_rotation(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (Rodrigues)."""
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def _clean(points, name: str) -> np.ndarray:
    """x, y, z of the valid rows as float64: the rows the runtime's float32 copy keeps finite.

    Like :meth:`flowkit.Estimator.predict`, a row is invalid when a coordinate
    is NaN/inf or beyond float32's range (|v| > 3.4e38, inf in float32); such
    rows are ignored, not an error.
    """
    arr = as_points(points, name)
    valid = finite_rows(xyz32(arr))
    xyz = np.array(arr[:, :3], dtype=np.float64)
    return xyz if valid.all() else xyz[valid]


def _near(xyz: np.ndarray, centre: np.ndarray, reach: float) -> np.ndarray:
    """Rows within ``reach`` of ``centre`` in every axis (the L-infinity box)."""
    d = np.abs(xyz - centre)
    return xyz[(d[:, 0] <= reach) & (d[:, 1] <= reach) & (d[:, 2] <= reach)]


def estimate(pc_t, pc_t1, *, init=None, voxels=(1.0, 0.3), gates=(3.0, 0.5),
             iterations=(12, 10), max_points: int = 2500, ground_weight: float = 1.0,
             remove_ground: bool = True, huber: float = 0.1, seed: int = 0,
             workers: int = 1, max_range: float = 1000.0, return_info: bool = False):
    """Rigid ego motion (4x4, frame t+1 <- frame t) that aligns ``pc_t`` to ``pc_t1``.

    Parameters
    ----------
    pc_t, pc_t1 : (N, >=3) array-likes of numbers, raw sensor/ego frames, z up.
        Extra columns are ignored; rows with a NaN/inf coordinate or one beyond
        float32's range (|v| > 3.4e38) are ignored, as in
        :meth:`flowkit.Estimator.predict`.
    init : optional 4x4 rigid transform, the starting guess (e.g. the previous
        frame's motion for a constant-velocity prior). Identity by default,
        which recovers motions up to about 4.5 m and 17 degrees per frame.
    voxels, gates, iterations : per level of the coarse-to-fine schedule: voxel
        size (m), the largest match distance (m) and the number of iterations.
    max_points : at most this many source points per level (random subset).
    ground_weight : weight of the (thinned) ground points in the point-to-plane
        term; 0 drops the ground entirely.
    remove_ground : set False when both clouds are already ground-free.
    huber : Huber threshold on the point-to-plane residual, m.
    seed : seed of the source subsampling (the result is deterministic).
    workers : threads for the KD-tree queries (scipy's ``workers``; -1 = all
        cores). 1 by default: the queries are small, so thread start-up costs
        more than it saves, and callers often run several estimates at once.
    max_range : points farther than this (m, in x, y or z) from the median of
        ``pc_t`` (for ``pc_t1``: from where ``init`` moves that median) are
        ignored. 1 km is several times any automotive lidar's range, so only
        corrupt far rows go, which could not be matched anyway.
    return_info : also return an :class:`EgoMotionInfo`.

    Raises
    ------
    TypeError, ValueError
        Non-numeric or wrongly shaped inputs, a bad ``init`` or ``max_range``,
        or clouds with fewer than 20 valid points within ``max_range``.
    """
    try:
        from scipy.spatial import cKDTree  # lazy: scipy is not a core dependency
    except ImportError:
        raise ImportError("flowkit.runtime.egomotion.estimate needs scipy: pip install 'flowkit[trackflow]' "
                          "(or pass a known 4x4 ego_motion instead)") from None

    src_all = _clean(pc_t, "pc_t")
    dst_all = _clean(pc_t1, "pc_t1")
    T = np.eye(4) if init is None else as_rigid(init, "init").copy()
    if len(voxels) != len(gates) or len(voxels) != len(iterations):
        raise ValueError(f"voxels, gates and iterations need one entry per level, got "
                         f"{len(voxels)}, {len(gates)} and {len(iterations)}")
    # Numbers only: float("35") would accept a string, and True would mean 1 m.
    number = isinstance(max_range, (int, float, np.integer, np.floating)) and not isinstance(max_range, bool)
    if not (number and np.isfinite(max_range) and max_range > 0):
        raise ValueError(f"max_range must be a finite number > 0 (m), got {max_range!r}")
    # The median, not the mean: one far finite row (1e10 m) would drag a mean
    # (and so the working frame and the range box) off the cloud.
    centre = np.median(src_all, axis=0) if len(src_all) else np.zeros(3)
    src_all = _near(src_all, centre, max_range)
    dst_all = _near(dst_all, T[:3, :3] @ centre + T[:3, 3], max_range)
    for name, arr in (("pc_t", src_all), ("pc_t1", dst_all)):
        if len(arr) < 20:
            raise ValueError(f"{name} needs at least 20 valid points (finite, within max_range={max_range:g} m "
                             f"of the source's median) for ego-motion estimation, got {len(arr)}")

    if remove_ground:
        g_src, g_dst = ground_mask(src_all), ground_mask(dst_all)
    else:
        g_src = np.zeros(len(src_all), bool)
        g_dst = np.zeros(len(dst_all), bool)
    # Work about the source's median: the rotation is linearised about the
    # origin, which is badly conditioned for clouds given in map coordinates
    # (x ~ 1e5 m). T_centred = C T C^-1 with C a translation by -centre.
    src_all = src_all - centre
    dst_all = dst_all - centre
    T[:3, 3] += T[:3, :3] @ centre - centre
    rng = np.random.default_rng(seed)
    total_iters = 0
    info_inliers, info_rmse, weakest = 0.0, float("nan"), 0.0
    n_src = n_dst = 0

    use_ground = ground_weight > 0 and g_src.any() and g_dst.any()
    # Objects at each level's voxel size, ground at 4x (it only fixes z, roll, pitch).
    gvox = [4 * v for v in voxels]
    src_objs, dst_objs = _pyramid(src_all[~g_src], voxels), _pyramid(dst_all[~g_dst], voxels)
    src_gnds = _pyramid(src_all[g_src] if use_ground else src_all[:0], gvox)
    dst_gnds = _pyramid(dst_all[g_dst] if use_ground else dst_all[:0], gvox)
    for level, (gate, iters) in enumerate(zip(gates, iterations)):
        src_obj, src_gnd = src_objs[level], src_gnds[level]
        dst_obj, dst_gnd = dst_objs[level], dst_gnds[level]
        src = np.vstack([src_obj, src_gnd])
        src_w = np.r_[np.ones(len(src_obj)), np.full(len(src_gnd), ground_weight)]
        dst = np.vstack([dst_obj, dst_gnd])
        if len(src) < 6 or len(dst) < 6:
            continue
        if len(src) > max_points:
            pick = rng.choice(len(src), max_points, replace=False)
            src, src_w = src[pick], src_w[pick]
        tree = cKDTree(dst)
        n_src, n_dst = len(src), len(dst)
        # Normals are computed lazily, only for target points that get matched
        # (far fewer than the target holds); the kNN query is the costly part.
        normal = np.zeros((len(dst), 3))
        planarity = np.zeros(len(dst))
        has_normal = np.zeros(len(dst), dtype=bool)

        for _ in range(iters):
            total_iters += 1
            p = src @ T[:3, :3].T + T[:3, 3]
            dist, j = tree.query(p, distance_upper_bound=gate, workers=workers)
            ok = np.isfinite(dist)
            if ok.sum() < 6:
                break
            jj = j[ok]
            need = np.unique(jj[~has_normal[jj]])
            if len(need):
                normal[need], planarity[need] = _normals(tree, dst, need, 10, workers)
                has_normal[need] = True
            pj, q, n = p[ok], dst[jj], normal[jj]
            r = np.einsum("ij,ij->i", pj - q, n)
            # Huber weights, times how planar the target patch is and the ground weight.
            a = np.abs(r)
            w = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-12))
            w = w * src_w[ok] * (0.2 + 0.8 * planarity[jj])
            J = np.hstack([np.cross(pj, n), n])  # d r / d (rotation vector, translation)
            JW = J * w[:, None]
            Hm = JW.T @ J
            b = -JW.T @ r
            try:
                delta = np.linalg.solve(Hm + 1e-9 * np.eye(6), b)
            except np.linalg.LinAlgError:
                break
            step = np.eye(4)
            step[:3, :3] = _skew_rotation(delta[:3])
            step[:3, 3] = delta[3:]
            T = step @ T
            info_inliers = float(ok.mean())
            info_rmse = float(np.sqrt(np.sum(w * r * r) / max(np.sum(w), 1e-12)))
            # Share of the weighted normals along the least constrained
            # translation direction, min over unit d of mean(w (n . d)^2): about
            # 1/3 for well spread normals, near 0 along a straight corridor or
            # over an open field, where that direction is not observable.
            weakest = float(np.linalg.eigvalsh(Hm[3:, 3:])[0] / max(np.sum(w), 1e-12))
            if np.linalg.norm(delta[:3]) < 1e-5 and np.linalg.norm(delta[3:]) < 1e-4:
                break

    # Re-orthonormalise (many small updates accumulate rounding), then undo the centring.
    u, _, vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = u @ vt
    T[:3, 3] += centre - T[:3, :3] @ centre
    if return_info:
        return T, EgoMotionInfo(info_inliers, info_rmse, total_iters, weakest, weakest < 0.005, n_src, n_dst)
    return T
