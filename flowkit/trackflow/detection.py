"""Box proposers for TrackFlow: the Detector protocol and three built-ins.

- :class:`GeometricDetector`: class-agnostic, no training. Ground removal,
  BEV connected components, an oriented box fit per cluster, size-based labels.
- :class:`OnnxDetector`: wraps a user's ONNX detector with the user's own pre-
  and post-processing.
- :class:`PrecomputedDetector`: replays given boxes (ground truth gives the
  oracle upper bound of the whole pipeline).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import numpy as np
from scipy import ndimage

from flowkit.runtime.geometry import as_points, describe
from flowkit.runtime.ground import GroundConfig, ground_mask

from .boxes import CAR, CYCLIST, LARGE_VEHICLE, PEDESTRIAN, UNKNOWN, Boxes, check_box_params


@runtime_checkable
class Detector(Protocol):
    """Anything callable as ``detector(points) -> Boxes``.

    ``points`` is an (N, >=3) array in the sensor/ego frame (z up), finite
    rows only. Returned boxes are in the same frame.
    """

    def __call__(self, points: np.ndarray) -> Boxes: ...


def as_boxes(result, name: str = "detector output") -> Boxes:
    """Accept a Boxes or an (M, 7..10) array (see ``Boxes.from_array``)."""
    if isinstance(result, Boxes):
        # Same checks as an array: a NaN or negative size from a custom detector must not reach the flow.
        check_box_params(result.params, name)
        return result
    return Boxes.from_array(result, name)


# ------------------------------------------------------------- geometric
@dataclass(frozen=True)
class GeometricConfig:
    """Options of the geometric detector (metres unless stated).

    Size rules (after the fit, ``l >= w``; checked in this order):
      - dropped: ``l > max_length``, ``h > max_height``, ``h < min_height``
        or fewer than ``min_points`` points (buildings, long walls, trees,
        low clutter: static structure keeps ego-only flow, which is what it
        should get);
      - PEDESTRIAN: ``l <= 1.3``, ``w <= 1.3`` and ``0.8 <= h <= 2.3``;
      - CYCLIST: ``l <= 2.5``, ``w <= 1.3`` and ``0.8 <= h <= 2.3``;
      - CAR: ``l <= 6.5``, ``w <= 2.8``, ``0.8 <= h <= 2.8`` and either
        ``l >= 2.0`` or ``w > 1.3`` (a car seen from one side is a thin box,
        one seen from behind a short wide one);
      - LARGE_VEHICLE: ``4.0 <= l <= 20``, ``w <= 3.5`` and ``1.5 <= h <= 4.5``;
      - UNKNOWN: the rest (poles, thin walls, bushes, fragments).
    """

    remove_ground: bool = True  # False for clouds that are already ground-removed
    ground: GroundConfig = field(default_factory=GroundConfig)
    max_range: float = 60.0      # L-inf x/y crop around the sensor; farther points are not clustered
    cell: float = 0.25           # BEV cell / voxel size in x and y
    connectivity: int = 2        # BEV: 1 = 4-neighbours, 2 = 8-neighbours
    far_range: float = 25.0      # beyond this range (m) ...
    far_gap: int = 2             # ... clusters up to 2 x far_gap cells (1 m) apart join if car-sized together
    cell_z: float = 0.5          # voxel height when an oversized BEV cluster is split in 3D
    min_points: int = 6
    min_height: float = 0.3
    max_length: float = 20.0
    max_height: float = 5.0
    fit_angles: int = 45         # heading candidates over 90 deg for the box fit
    max_fit_points: int = 400    # the fit subsamples bigger clusters (speed)


# Box fits run over clusters in chunks of about this many rows (see fit_boxes_bev).
FIT_CHUNK_ROWS = 2048


def fit_box_bev(xy: np.ndarray, angles: int = 45) -> tuple[float, float, float, float, float]:
    """Oriented rectangle around 2D points: (cx, cy, l, w, yaw).

    L-shape closeness criterion (Zhang et al., 2017): a lidar sees one or two
    sides of an object, so the right heading puts many points close to two
    rectangle edges. Candidate headings span 90 deg (a rectangle repeats
    every 90 deg); the winner's extents give the box, with l >= w.
    """
    xy = np.asarray(xy, dtype=np.float64)
    cx, cy, l, w, yaw = fit_boxes_bev(xy, [len(xy)], angles)
    return float(cx[0]), float(cy[0]), float(l[0]), float(w[0]), float(yaw[0])


def fit_boxes_bev(xy: np.ndarray, sizes, angles: int = 45) -> tuple[np.ndarray, ...]:
    """:func:`fit_box_bev` of many clusters at once: ``xy`` (n, 2) holds them one after another,
    ``sizes`` their row counts (each >= 1). Returns arrays ``(cx, cy, l, w, yaw)``, one entry per
    cluster: the same numbers bit for bit (maxima and minima are exact, and each cluster's sum runs
    over its rows in order either way)."""
    sizes = np.asarray(sizes, dtype=np.int64)
    if sizes.ndim != 1 or (sizes < 1).any() or sizes.sum() != len(xy):
        raise ValueError(f"fit_boxes_bev needs a count >= 1 per cluster that add up to the {len(xy)} rows of xy, "
                         f"got sizes with shape={sizes.shape} and sum {int(sizes.sum())}")
    ends = np.cumsum(sizes)
    # Clusters go in chunks of about FIT_CHUNK_ROWS rows: each (rows, angles) temporary then stays
    # in the CPU's cache, where one pass over every row at once would stream them through memory.
    cut = np.searchsorted(ends, np.arange(FIT_CHUNK_ROWS, ends[-1] if len(ends) else 0, FIT_CHUNK_ROWS), side="right")
    bounds = np.unique(np.concatenate([[0], cut, [len(sizes)]]))
    th = np.linspace(0.0, np.pi / 2, angles, endpoint=False)
    e1 = np.stack([np.cos(th), np.sin(th)])           # (2, K)
    e2 = np.stack([-np.sin(th), np.cos(th)])
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        first = ends[a - 1] if a else 0
        out.append(_fit_chunk(xy[first:ends[b - 1]], sizes[a:b], th, e1, e2))
    return tuple(np.concatenate(v) for v in zip(*out))



def _fit_chunk(xy, sizes, th, e1, e2):
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    group = np.repeat(np.arange(len(sizes)), sizes)
    c1, c2 = xy @ e1, xy @ e2                         # (n, K)
    hi1, lo1 = np.maximum.reduceat(c1, starts, axis=0), np.minimum.reduceat(c1, starts, axis=0)
    hi2, lo2 = np.maximum.reduceat(c2, starts, axis=0), np.minimum.reduceat(c2, starts, axis=0)
    d1 = np.minimum(hi1[group] - c1, c1 - lo1[group])
    d2 = np.minimum(hi2[group] - c2, c2 - lo2[group])
    d = np.maximum(np.minimum(d1, d2), 0.01)          # floor: points on an edge do not explode
    k = np.argmax(np.add.reduceat(1.0 / d, starts, axis=0), axis=1)
    rows = np.arange(len(sizes))
    l, w = hi1[rows, k] - lo1[rows, k], hi2[rows, k] - lo2[rows, k]
    ca, cb = 0.5 * (hi1[rows, k] + lo1[rows, k]), 0.5 * (hi2[rows, k] + lo2[rows, k])
    cx, cy = ca * e1[0, k] + cb * e2[0, k], ca * e1[1, k] + cb * e2[1, k]
    yaw = th[k]
    swap = w > l
    return cx, cy, np.where(swap, w, l), np.where(swap, l, w), np.where(swap, yaw + np.pi / 2, yaw)


def size_label(l: float, w: float, h: float) -> int:
    """Size rule of :class:`GeometricConfig` (l >= w)."""
    if l <= 1.3 and w <= 1.3 and 0.8 <= h <= 2.3:
        return PEDESTRIAN
    if l <= 2.5 and w <= 1.3 and 0.8 <= h <= 2.3:
        return CYCLIST
    if (2.0 <= l <= 6.5 or 1.3 < w) and l <= 6.5 and w <= 2.8 and 0.8 <= h <= 2.8:
        return CAR
    if 4.0 <= l <= 20.0 and w <= 3.5 and 1.5 <= h <= 4.5:
        return LARGE_VEHICLE
    return UNKNOWN


class GeometricDetector:
    """Class-agnostic boxes from geometry alone (see :class:`GeometricConfig`).

    Steps: ground removal (``flowkit.runtime.ground.ground_mask``), a BEV occupancy
    grid of the remaining points, connected components
    (``scipy.ndimage.label``), then one oriented box per component. A
    component too tall or too long for an object is split once more by 3D
    voxel components: in BEV a car under a tree canopy is one blob, in 3D the
    gap under the canopy separates them. (3D everywhere would split sparse
    objects into their scan rings, which lie up to ~0.5 m apart at 20 m.) Boxes get
    ``score`` = min(1, points / 50) so that sparse far clusters rank lower.
    ``last_mask`` after a call holds the non-ground, in-range points used.
    """

    def __init__(self, config: GeometricConfig | None = None, **options):
        if config is not None and options:
            raise TypeError("pass either config or keyword options, not both")
        self.config = config if config is not None else GeometricConfig(**options)
        self.last_mask: np.ndarray | None = None

    def _cells(self, pts: np.ndarray, three_d: bool):
        """Each point's cell (one index array per axis, counted from 0) and the occupancy grid."""
        cfg = self.config
        size = (cfg.cell, cfg.cell, cfg.cell_z) if three_d else (cfg.cell, cfg.cell)
        # Per axis: reductions over the rows of an (N, 2) or (N, 3) array are slow.
        idx = []
        for axis, step in enumerate(size):
            col = np.floor(pts[:, axis] / step).astype(np.int64)
            col -= col.min()
            idx.append(col)
        grid = np.zeros(tuple(int(col.max()) + 1 for col in idx), bool)
        grid[tuple(idx)] = True
        return tuple(idx), grid

    def _components(self, pts: np.ndarray, three_d: bool, bridge: bool = False, cells=None):
        """Connected components (labels 1..n per point, n) of occupied BEV cells or voxels.
        ``cells``: :meth:`_cells` of the same points, when the caller has them."""
        cfg = self.config
        idx, grid = cells if cells is not None else self._cells(pts, three_d)
        structure = ndimage.generate_binary_structure(3, 3) if three_d else \
            ndimage.generate_binary_structure(2, cfg.connectivity)
        if bridge:
            far = np.sqrt(pts[:, 0] * pts[:, 0] + pts[:, 1] * pts[:, 1]) > cfg.far_range
            if far.any():
                g_far = np.zeros_like(grid)
                g_far[tuple(col[far] for col in idx)] = True
                grid = grid | ndimage.binary_dilation(g_far, structure, iterations=cfg.far_gap)  # not in place: shared
        labels, n = ndimage.label(grid, structure=structure)
        return labels[idx], n

    def _groups(self, pts: np.ndarray, three_d: bool, cells=None):
        comp, n = self._components(pts, three_d, cells=cells)
        order = np.argsort(comp, kind="stable")
        bounds = np.searchsorted(comp[order], np.arange(1, n + 2))
        return [order[bounds[k]:bounds[k + 1]] for k in range(n)]

    def _split_3d(self, pts: np.ndarray, groups: list) -> list:
        """``self._groups(pts[idx], True)`` for every ``idx`` of ``groups`` (as rows of ``pts``), all in
        one pass: the occupied voxels of every group, their 26-neighbour links within a group, and
        connected components. The components of a group come in the order ``ndimage.label`` numbers
        them (by their first voxel in x, y, z order), each with its rows in row order."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        cfg = self.config
        rows = np.concatenate(groups)
        owner = np.repeat(np.arange(len(groups)), [len(g) for g in groups])
        ijk = np.floor(pts[rows] / [cfg.cell, cfg.cell, cfg.cell_z]).astype(np.int64)
        ijk -= ijk.min(axis=0) - 1  # a free cell on each side: a neighbour's key never wraps
        span = ijk.max(axis=0) + 2
        if float(len(groups)) * float(np.prod(span.astype(np.float64))) >= 2.0 ** 62:
            # Keys would not fit in int64 (coordinates far apart in z, say): one group at a time.
            return [[idx[sub] for sub in self._groups(pts[idx], True)] for idx in groups]
        # One key per voxel, ordered by group, then x, y, z: a group's voxels in ndimage's scan order.
        key = ((owner * span[0] + ijk[:, 0]) * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]
        voxels, voxel_of = np.unique(key, return_inverse=True)
        voxel_of = voxel_of.reshape(-1)
        steps = [(a * span[1] + b) * span[2] + c for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)]
        src, dst = [], []
        for step in steps:
            if step <= 0:
                continue  # each pair of neighbours once
            at = np.minimum(np.searchsorted(voxels, voxels + step), len(voxels) - 1)
            hit = voxels[at] == voxels + step
            src.append(np.flatnonzero(hit))
            dst.append(at[hit])
        src, dst = np.concatenate(src), np.concatenate(dst)
        graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(len(voxels), len(voxels)))
        _, comp = connected_components(graph, directed=False)
        # Renumber components by their first voxel (voxels are sorted, so by first occurrence).
        first = np.full(comp.max() + 1, len(voxels))
        np.minimum.at(first, comp, np.arange(len(voxels)))
        rank = np.empty(len(first), np.int64)
        rank[np.argsort(first)] = np.arange(len(first))
        point_comp = rank[comp[voxel_of]]
        # Rows sorted by component (components are numbered group by group), row order kept within.
        order = np.argsort(point_comp, kind="stable")
        bounds = np.searchsorted(point_comp[order], np.arange(len(first) + 1))
        comp_owner = owner[order[bounds[:-1]]]
        out = [[] for _ in groups]
        for c in range(len(first)):
            out[comp_owner[c]].append(rows[order[bounds[c]:bounds[c + 1]]])
        return out

    def _join_fragments(self, pts: np.ndarray, groups: list, cells=None) -> list:
        """Join far clusters separated by small gaps when the union is vehicle-sized.

        Far away, a side seen at a grazing angle is hit by the scan rings in
        separate strips up to ~1 m apart, so one car falls apart into
        pedestrian-sized pieces. Gaps of up to 2 x ``far_gap`` cells beyond
        ``far_range`` are bridged, but a bridged union is kept only when its
        box is at most car-sized (6.5 x 2.8 m): two parked cars in a row or a
        car and a wall stay apart.
        """
        bridged, _ = self._components(pts, False, bridge=True, cells=cells)
        by_label: dict = {}
        for g in groups:
            by_label.setdefault(int(bridged[g[0]]), []).append(g)
        joined = [np.concatenate(parts) for parts in by_label.values() if len(parts) > 1]
        small = iter(())
        if joined:
            xy = [pts[idx[:: max(1, len(idx) // self.config.max_fit_points)], :2] for idx in joined]
            _, _, l, w, _ = fit_boxes_bev(np.concatenate([c - c.mean(axis=0) for c in xy]), [len(c) for c in xy],
                                          self.config.fit_angles)
            small = iter((l <= 6.5) & (w <= 2.8))
        unions = iter(joined)
        out = []
        for parts in by_label.values():
            if len(parts) > 1:
                idx = next(unions)
                if next(small):
                    out.append(idx)
                    continue
            out += parts
        return out

    def __call__(self, points) -> Boxes:
        cfg = self.config
        xyz = as_points(points, "points")[:, :3].astype(np.float64)
        keep = np.isfinite(xyz).all(axis=1)
        keep &= (np.abs(xyz[:, 0]) <= cfg.max_range) & (np.abs(xyz[:, 1]) <= cfg.max_range)
        if cfg.remove_ground and keep.any():
            g = np.zeros(len(xyz), bool)
            g[keep] = ground_mask(xyz[keep], cfg.ground)
            keep &= ~g
        self.last_mask = keep
        pts = xyz[keep]
        if len(pts) < cfg.min_points:
            return Boxes.empty()
        kept, fit_xy = [], []  # per cluster that passes the height rules: (z0, z1, h, points), its fit rows
        rng = np.random.default_rng(0)  # deterministic subsampling
        cells = self._cells(pts, False)  # the BEV cells both clusterings start from
        groups = self._groups(pts, False, cells)
        if cfg.far_gap > 0:
            groups = self._join_fragments(pts, groups, cells)
        # Each cluster's height and extent, all at once (exact: minima and maxima).
        sizes = np.array([len(g) for g in groups])
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        rows = pts[np.concatenate(groups)]
        lo, hi = np.minimum.reduceat(rows, starts, axis=0), np.maximum.reduceat(rows, starts, axis=0)
        # Too big for an object: in BEV a car under a tree or an awning merges with it. Voxel components
        # split them apart.
        big = (sizes >= cfg.min_points) & (((hi[:, 2] - lo[:, 2]) > cfg.max_height)
                                           | ((hi[:, :2] - lo[:, :2]).max(axis=1) > cfg.max_length))
        parts = iter(self._split_3d(pts, [groups[i] for i in np.flatnonzero(big)]) if big.any() else ())
        split_of = {int(i): next(parts) for i in np.flatnonzero(big)}
        todo = [(i, False) for i in range(len(groups))]
        while todo:
            idx, split = todo.pop()
            if not split:
                i, idx = idx, groups[idx]
                if i in split_of:
                    todo += [(sub, True) for sub in split_of[i]]
                    continue
            if len(idx) < cfg.min_points:
                continue
            c = pts[idx]
            if split:
                z0, z1 = c[:, 2].min(), c[:, 2].max()
            else:
                z0, z1 = lo[i, 2], hi[i, 2]
            h = z1 - z0
            if h < cfg.min_height or h > cfg.max_height:
                continue
            xy = c[:, :2]
            if len(xy) > cfg.max_fit_points:
                xy = xy[rng.choice(len(xy), cfg.max_fit_points, replace=False)]
            kept.append((z0, z1, h, len(idx)))
            fit_xy.append(xy)
        if not kept:
            return Boxes.empty()
        # All box fits in one pass; each cluster is centred on its own mean first.
        means = [xy.mean(axis=0) for xy in fit_xy]
        fits = fit_boxes_bev(np.concatenate([xy - m for xy, m in zip(fit_xy, means)]), [len(xy) for xy in fit_xy],
                             cfg.fit_angles)
        rows, labs, scores = [], [], []
        for (z0, z1, h, n), mean, cx, cy, l, w, yaw in zip(kept, means, *(v.tolist() for v in fits)):
            if l > cfg.max_length:
                continue
            # The fit is on a subsample; a small pad keeps every point inside.
            l, w = max(l, 0.1) + 0.02, max(w, 0.1) + 0.02
            rows.append([cx + mean[0], cy + mean[1], 0.5 * (z0 + z1), l, w, h + 0.02, yaw])
            labs.append(size_label(l, w, h))
            scores.append(min(1.0, n / 50.0))
        return Boxes.from_params(np.array(rows).reshape(-1, 7), scores, labs)


# ------------------------------------------------------------------ ONNX
class OnnxDetector:
    """A user's ONNX detector with the user's own pre- and post-processing.

    ``preprocess(points) -> {input_name: array}`` (or one array, fed to the
    model's first input); ``postprocess(outputs, points) -> Boxes`` or an
    (M, 7..10) array (x, y, z, l, w, h, yaw[, score, label, track]), where
    ``outputs`` is the list onnxruntime returns. ``min_score`` drops weak
    boxes; the TrackFlow chapter found a low threshold (about 0.2) best,
    because recall matters more than precision for flow.
    """

    def __init__(self, model, preprocess: Callable, postprocess: Callable, *, min_score: float = 0.2,
                 num_threads: int | None = None):
        from flowkit.runtime.session import open_session

        if not callable(preprocess) or not callable(postprocess):
            raise TypeError("preprocess and postprocess must be callables")
        self.session = open_session(model, num_threads=num_threads, what="ONNX detector")
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.preprocess, self.postprocess, self.min_score = preprocess, postprocess, float(min_score)

    def __call__(self, points) -> Boxes:
        points = as_points(points, "points")
        feeds = self.preprocess(points)
        if not isinstance(feeds, dict):
            feeds = {self.input_names[0]: feeds}
        missing = set(self.input_names) - set(feeds)
        if missing:
            raise ValueError(f"preprocess did not provide ONNX inputs {sorted(missing)}")
        outputs = self.session.run(None, feeds)
        boxes = as_boxes(self.postprocess(outputs, points), "postprocess output")
        return boxes[boxes.score >= self.min_score]


# ----------------------------------------------------------- precomputed
def fingerprint(points) -> str:
    """Content hash of a cloud's finite xyz rows (float32), to find its boxes."""
    xyz = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float32)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    return hashlib.blake2b(xyz.tobytes(), digest_size=16).hexdigest()


class PrecomputedDetector:
    """Replays known boxes, e.g. ground truth (the oracle upper bound).

    With ``points`` (one cloud per entry of ``boxes``) a call looks its boxes
    up by the cloud's content, so any call order works and an unknown cloud
    is a clear KeyError. Without ``points`` the boxes are returned in call
    order (``reset()`` rewinds).
    """

    def __init__(self, boxes, points=None):
        self.boxes = [as_boxes(b, f"boxes[{i}]") for i, b in enumerate(boxes)]
        self._by_key = None
        if points is not None:
            points = list(points)
            if len(points) != len(self.boxes):
                raise ValueError(f"points and boxes must have one entry per frame, got {len(points)} and {len(self.boxes)}")
            self._by_key = {fingerprint(as_points(p, f"points[{i}]")): b for i, (p, b) in enumerate(zip(points, self.boxes))}
        self._cursor = 0

    @classmethod
    def from_frames(cls, frames) -> "PrecomputedDetector":
        """Ground-truth boxes of sim frames (``flowkit.sim`` Frame objects)."""
        frames = list(frames)
        return cls([Boxes.from_sim(f.boxes, f.class_names) for f in frames], [f.points for f in frames])

    def reset(self) -> None:
        self._cursor = 0

    def __call__(self, points) -> Boxes:
        if self._by_key is not None:
            key = fingerprint(as_points(points, "points"))
            if key not in self._by_key:
                raise KeyError(f"PrecomputedDetector has no boxes for this cloud ({describe(np.asarray(points))})")
            return self._by_key[key]
        if self._cursor >= len(self.boxes):
            raise IndexError(f"PrecomputedDetector ran out of frames ({len(self.boxes)} given)")
        self._cursor += 1
        return self.boxes[self._cursor - 1]
