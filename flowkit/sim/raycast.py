"""Vectorized ray casting against boxes, vertical cylinders, spheres and a height field.

Every primitive is stored in its own local frame (rotation ``R`` world <- local,
centre ``c``). A ray is moved into that frame once and tested against an
axis-aligned shape there, so tilted objects cost nothing extra.

Why azimuth culling: a spinning lidar's rays are sorted by world azimuth once
per sweep; a primitive can only be hit by rays whose azimuth falls inside the
angle its bounding circle subtends at the sensor, which is a contiguous slice
of the sorted rays. Each primitive then tests only a few hundred rays instead
of all of them, which keeps a 57k-ray sweep against hundreds of primitives in
tens of milliseconds with plain numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOX, CYLINDER, SPHERE = 0, 1, 2
GROUND = -1   # primitive index reported for height-field hits
MISS = -2     # primitive index reported for rays that hit nothing


def rotate(x: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``x @ R.T`` for (N, 3) rows, without BLAS.

    A matrix product with an inner size of 3 gains nothing from BLAS, and a
    threaded BLAS on a busy machine makes it many times slower than these
    three broadcast multiply-adds.
    """
    return x[:, 0:1] * R[:, 0] + x[:, 1:2] * R[:, 1] + x[:, 2:3] * R[:, 2]


@dataclass
class Primitives:
    """Struct of arrays, one row per primitive."""
    kind: np.ndarray      # (P,) int8: BOX, CYLINDER or SPHERE
    R: np.ndarray         # (P, 3, 3) world <- local rotation
    c: np.ndarray         # (P, 3) centre in world
    size: np.ndarray      # (P, 3): box half extents; cylinder (r, r, half height); sphere (r, r, r)
    owner: np.ndarray     # (P,) int32: index of the object it belongs to, -1 for static structure
    reflect: np.ndarray   # (P,) reflectivity in [0, 1] (drives intensity)
    porosity: np.ndarray  # (P,) chance that a ray passes through (vegetation)

    @staticmethod
    def empty() -> "Primitives":
        return Primitives(np.zeros(0, np.int8), np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)),
                          np.zeros(0, np.int32), np.zeros(0), np.zeros(0))

    def __len__(self) -> int:
        return len(self.kind)

    @staticmethod
    def concat(parts: list) -> "Primitives":
        parts = [p for p in parts if len(p)]
        if not parts:
            return Primitives.empty()
        return Primitives(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                            ("kind", "R", "c", "size", "owner", "reflect", "porosity")))

    def take(self, idx) -> "Primitives":
        return Primitives(self.kind[idx], self.R[idx], self.c[idx], self.size[idx], self.owner[idx],
                          self.reflect[idx], self.porosity[idx])

    def moved(self, pose: np.ndarray) -> "Primitives":
        """These primitives (given in an object's frame) placed by a 4x4 world <- object pose."""
        Rp = pose[:3, :3]
        return Primitives(self.kind, Rp @ self.R, rotate(self.c, Rp) + pose[:3, 3], self.size, self.owner,
                          self.reflect, self.porosity)

    def bounding_radius_xy(self) -> np.ndarray:
        # Conservative: the full 3D half-diagonal covers any tilt.
        return np.linalg.norm(self.size, axis=1)


def make_part(kind: int, center, half, yaw: float = 0.0, reflect: float = 0.5, porosity: float = 0.0,
              owner: int = -1) -> Primitives:
    """One primitive with a yaw-only orientation."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Primitives(np.array([kind], np.int8), R[None], np.asarray(center, float)[None],
                      np.asarray(half, float)[None], np.array([owner], np.int32),
                      np.array([reflect], float), np.array([porosity], float))


def signed_distance(prims: Primitives, xyz: np.ndarray) -> np.ndarray:
    """(N, P) signed distance of world points to each primitive's surface (negative inside)."""
    q = np.einsum("npk,pkj->npj", xyz[:, None, :] - prims.c[None], prims.R)  # local coords
    h = prims.size[None]
    out = np.empty(q.shape[:2])
    box = prims.kind == BOX
    if box.any():
        d = np.abs(q[:, box]) - h[:, box]
        out[:, box] = np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)
    cyl = prims.kind == CYLINDER
    if cyl.any():
        d = np.stack([np.linalg.norm(q[:, cyl, :2], axis=-1) - h[:, cyl, 0],
                      np.abs(q[:, cyl, 2]) - h[:, cyl, 2]], axis=-1)
        out[:, cyl] = np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)
    sph = prims.kind == SPHERE
    if sph.any():
        out[:, sph] = np.linalg.norm(q[:, sph], axis=-1) - h[:, sph, 0]
    return out


def _hit_box(o, d, half):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    tmin = np.where(np.isnan(tmin), -np.inf, tmin)
    tmax = np.where(np.isnan(tmax), np.inf, tmax)
    near = tmin.max(axis=1)
    far = tmax.min(axis=1)
    hit = (near <= far) & (near > 0)
    axis = tmin.argmax(axis=1)
    n = np.zeros_like(d)
    rows = np.arange(len(d))
    n[rows, axis] = -np.sign(d[rows, axis])
    return np.where(hit, near, np.inf), n


def _hit_cylinder(o, d, half):
    r, hz = half[0], half[2]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (o[0] * d[:, 0] + o[1] * d[:, 1])
    c = o[0] ** 2 + o[1] ** 2 - r * r
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    zs = o[2] + ts * d[:, 2]
    ts = np.where((disc > 0) & (a > 1e-12) & (ts > 0) & (np.abs(zs) <= hz), ts, np.inf)
    # End caps (seen from above or below).
    cap_z = np.where(d[:, 2] < 0, hz, -hz)
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = (cap_z - o[2]) / d[:, 2]
    xc = o[0] + tc * d[:, 0]
    yc = o[1] + tc * d[:, 1]
    tc = np.where((tc > 0) & (xc * xc + yc * yc <= r * r), tc, np.inf)
    t = np.minimum(ts, tc)
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    n = np.zeros_like(d)
    side = ts <= tc
    n[side, 0] = p[side, 0] / r
    n[side, 1] = p[side, 1] / r
    n[~side, 2] = np.sign(-d[~side, 2])
    return t, n


def _hit_sphere(o, d, half):
    r = half[0]
    b = 2 * (d[:, 0] * o[0] + d[:, 1] * o[1] + d[:, 2] * o[2])
    c = o @ o - r * r
    disc = b * b - 4 * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / 2
    t = np.where((disc > 0) & (t > 0), t, np.inf)
    p = o + np.where(np.isfinite(t), t, 0)[:, None] * d
    return t, p / r


_HIT = {BOX: _hit_box, CYLINDER: _hit_cylinder, SPHERE: _hit_sphere}


def cast(origin: np.ndarray, dirs: np.ndarray, prims: Primitives, max_range: float, rng: np.random.Generator,
         height_fn=None, cull: bool = True):
    """Closest hit along each ray.

    Returns ``(t, index, normal)``: range (inf on a miss), the index of the
    primitive hit (``GROUND`` for the height field, ``MISS`` for nothing) and
    the world-frame surface normal (used for intensity). ``cull=False``
    tests every ray against every primitive (the slow reference the
    benchmark compares with).
    """
    n = len(dirs)
    best = np.full(n, np.inf)
    index = np.full(n, MISS, np.int32)
    normal = np.zeros((n, 3))
    if len(prims):
        _cast_primitives(origin, dirs, prims, max_range, rng, best, index, normal, cull)
    if height_fn is not None:
        # After the primitives, so rays that already hit something close skip the ground search.
        tg = ground_hit(origin, dirs, height_fn, max_range, limit=best)
        hit = tg < best
        best[hit] = tg[hit]
        index[hit] = GROUND
    return _finish(origin, dirs, best, index, normal, height_fn)


def _cast_primitives(origin, dirs, prims, max_range, rng, best, index, normal, cull=True):
    az = np.arctan2(dirs[:, 1], dirs[:, 0])
    order = np.argsort(az, kind="stable")
    az_sorted = az[order]
    dz_sorted = dirs[order, 2]
    rel = prims.c - origin
    dist = np.hypot(rel[:, 0], rel[:, 1])
    dist3 = np.linalg.norm(rel, axis=1)
    rad = prims.bounding_radius_xy()
    center_az = np.arctan2(rel[:, 1], rel[:, 0])
    center_el = np.arctan2(rel[:, 2], dist)
    # Nearest first: rays stopped by something near skip everything behind it.
    for p in np.argsort(dist3):
        if dist[p] - rad[p] >= max_range:
            continue
        if not cull:
            sel = order
        elif dist3[p] <= rad[p] + 1e-6:
            sel = order[best[order] > 0]
        else:
            half = np.arcsin(min(1.0, rad[p] / dist[p])) + 1e-3 if dist[p] > rad[p] else np.pi
            spans = _azimuth_range(az_sorted, center_az[p] - half, center_az[p] + half)
            half_el = np.arcsin(rad[p] / dist3[p]) + 1e-3
            z_lo = np.sin(max(center_el[p] - half_el, -np.pi / 2))
            z_hi = np.sin(min(center_el[p] + half_el, np.pi / 2))
            sel, dz = _take(order, spans), _take(dz_sorted, spans)
            sel = sel[(dz >= z_lo) & (dz <= z_hi)]
            sel = sel[best[sel] > dist3[p] - rad[p]]
        if len(sel) == 0:
            continue
        R = prims.R[p]
        o_local = (origin - prims.c[p]) @ R
        d_local = rotate(dirs[sel], R.T)
        t, n_local = _HIT[int(prims.kind[p])](o_local, d_local, prims.size[p])
        if prims.porosity[p] > 0:
            t = np.where(rng.random(len(t)) < prims.porosity[p], np.inf, t)
        closer = t < best[sel]
        if not closer.any():
            continue
        idx = sel[closer]
        best[idx] = t[closer]
        index[idx] = p
        normal[idx] = rotate(n_local[closer], R)


def _take(a, spans):
    """a over one or two (start, stop) spans."""
    if len(spans) == 1:
        return a[spans[0][0]:spans[0][1]]
    return np.concatenate([a[i0:i1] for i0, i1 in spans])


def _azimuth_range(az_sorted, lo, hi):
    """Spans of positions of the sorted azimuths inside [lo, hi], wrapping at +-pi."""
    n = len(az_sorted)
    if hi - lo >= 2 * np.pi:
        return [(0, n)]
    lo = (lo + np.pi) % (2 * np.pi) - np.pi
    hi = (hi + np.pi) % (2 * np.pi) - np.pi
    i0 = int(np.searchsorted(az_sorted, lo, "left"))
    i1 = int(np.searchsorted(az_sorted, hi, "right"))
    if lo <= hi:
        return [(i0, i1)]
    return [(i0, n), (0, i1)]  # the interval crosses +-pi


def _finish(origin, dirs, best, index, normal, height_fn):
    g = index == GROUND
    if g.any():
        p = origin + best[g, None] * dirs[g]
        eps = 0.05
        h = height_fn(p[:, 0], p[:, 1])
        gx = (height_fn(p[:, 0] + eps, p[:, 1]) - h) / eps
        gy = (height_fn(p[:, 0], p[:, 1] + eps) - h) / eps
        nrm = np.stack([-gx, -gy, np.ones_like(gx)], axis=1)
        normal[g] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    return best, index, normal


def ground_hit(origin, dirs, height_fn, max_range, limit=None, samples: int = 5, refine: int = 9):
    """First crossing of each ray with the surface ``z = height_fn(x, y)``.

    ``height_fn`` may describe itself with ``plane = (a, b, c)`` (z = a x + b y
    + c) and ``residual = (lo, hi)``, the bounds of the height minus that
    plane. Then each ray only searches the range between its crossings of the
    two bounding planes, which is short: a few samples find the first
    crossing (so a kerb step is found where it is) and bisection plus a final
    secant step refines it. Rays whose ``limit`` (an object hit) comes first
    are not searched. Only rays pointing down are tested.
    """
    n = len(dirs)
    t_out = np.full(n, np.inf)
    limit = np.full(n, max_range) if limit is None else np.minimum(limit, max_range)
    a, b, c = getattr(height_fn, "plane", (0.0, 0.0, 0.0))
    lo_res, hi_res = getattr(height_fn, "residual", (-np.inf, np.inf))
    normal = np.array([-a, -b, 1.0])
    # Signed height of the origin over the plane and the ray's rate of descent towards it.
    h0 = origin[2] - (a * origin[0] + b * origin[1] + c)
    rate = dirs[:, 0] * normal[0] + dirs[:, 1] * normal[1] + dirs[:, 2] * normal[2]
    cand = np.flatnonzero(rate < -1e-4)
    if len(cand) == 0:
        return t_out
    rate = rate[cand]
    if np.isfinite(lo_res):
        t_lo = np.maximum((h0 - hi_res) / -rate, 0.0)
        t_hi = (h0 - lo_res) / -rate
    else:
        t_lo = np.zeros(len(cand))
        t_hi = np.full(len(cand), max_range)
    t_hi = np.minimum(t_hi, limit[cand])
    keep = t_lo <= t_hi
    cand, t_lo, t_hi = cand[keep], t_lo[keep], t_hi[keep]
    d = dirs[cand]

    def gap(t, rows=slice(None)):
        p = origin + t[:, None] * d[rows]
        return p[:, 2] - height_fn(p[:, 0], p[:, 1])

    # Coarse samples over each ray's bracket, end point included; first one below ground wins.
    if np.isfinite(lo_res):
        frac = np.linspace(0.0, 1.0, samples + 1)[1:]
        ts = t_lo[:, None] + (t_hi - t_lo)[:, None] * frac[None, :]
    else:  # no bounds: geometric samples over the whole range (slower, 4x the samples)
        ts = np.minimum(np.geomspace(0.3, max_range, 4 * samples)[None, :], t_hi[:, None])
    p = origin + ts[..., None] * d[:, None, :]
    h = p[..., 2] - height_fn(p[..., 0], p[..., 1])
    below = h <= 0
    first = below.argmax(axis=1)
    rows = np.flatnonzero(below[np.arange(len(d)), first])
    hi = ts[rows, first[rows]]
    lo = np.where(first[rows] > 0, ts[rows, np.maximum(first[rows] - 1, 0)], t_lo[rows])
    for _ in range(refine):
        mid = 0.5 * (lo + hi)
        above = gap(mid, rows) > 0
        lo = np.where(above, mid, lo)
        hi = np.where(above, hi, mid)
    # Final secant step inside the small bracket: exact on locally planar ground.
    glo, ghi = gap(lo, rows), gap(hi, rows)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(glo - ghi > 1e-12, lo + (hi - lo) * glo / (glo - ghi), hi)
    t_out[cand[rows]] = t
    return t_out
