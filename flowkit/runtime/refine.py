"""Rigid refinement of object motion: fit the network's movers by ICP, and search what it left static or slow.

A network's flow is smooth but not exact. The shipped student gets a vehicle's
heading right and under-predicts its speed (real cars at about half their
speed, ``benchmarks/object_speed.py``), and it barely moves pedestrians,
because its teachers barely do. Most movers on a road are rigid over a tenth of
a second, so the geometry of the next cloud can fix both.

Steps, all in the common frame (``pc_t`` compensated into ``pc_t1``'s frame):

1. movers (:func:`refine_movers`): the points the network saw moving faster
   than ``min_motion_m`` per frame are clustered (connected components at
   ``cluster_radius_m`` on a voxel grid of half that size; neighbours whose
   predicted motions differ by more than ``max_flow_diff_m`` do not link, so a
   cyclist beside a car stays apart);
2. each cluster of at least ``min_points`` is registered onto the non-ground
   points of ``pc_t1`` by trimmed point-to-point ICP (:class:`flowkit.runtime.neighbours.PointTree`
   for the matches, a Kabsch fit per iteration, all clusters in one query per
   iteration), once from its median predicted motion and once from each multiple
   of it in ``start_scales``: from the network's own start, ICP slides into the
   nearest minimum along a long side. The run that starts best is kept, unless
   another run ends clearly better (``start_margin``);
3. the fit replaces the network's motion on the cluster only when it matches
   better than the network's motion, moves the cluster's median by at most
   ``max_change_m`` (or its own predicted motion) from it and turns it by at most
   ``max_rotation_deg``;
4. search (:func:`search_static`, ``search=True``): the rest of the points the
   network saw, now static or slow (``search_below_m``: the movers' fit leaves
   slow rows alone), are clustered at ``search_radius_m``. A small cluster
   (``search_max_extent_m``) that matches ``pc_t1`` badly where it stands is
   registered from rest and from short horizontal offsets; a fit that matches
   clearly better, moves horizontally, not too fast and not along the length of
   a line-shaped cluster is taken. This is where pedestrians get their motion.

Other points keep the network's flow. Needs pykdtree (a dependency of the runtime); scipy only
for ``search_min_cost_spacing``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from flowkit.runtime.geometry import finite64, finite_rows, row_norm
from flowkit.runtime.neighbours import PointTree

STATIC_M = 0.05  # object motion per frame below which a row counts as static (the evaluation's threshold)
# The search's fixed settings: its matches reach less far than the movers' (a small mover moves little,
# and farther matches are clutter), it fits at most so many rows of a cluster, and it ranks its start
# offsets on fewer (the ranking only picks ICP's starts; on all the fitted rows it measured the same,
# docs/runtime.md).
SEARCH_MATCH_M = 0.5
SEARCH_FIT_POINTS = 150
SEARCH_SCAN_POINTS = 30
# A searched cluster is a line when its horizontal spread across is below this fraction (variance) of
# its spread along; motions within acos(LINE_COS) of that direction are refused.
LINE_RATIO = 0.1
LINE_COS = 0.9


@dataclass(frozen=True)
class RefineConfig:
    """Settings of the rigid refinement (``Estimator(refine=RefineConfig(...))``). Each field carries
    a comment where it is defined; in short:

    Parameters
    ----------
    min_motion_m : float
        Points moving less than this per frame keep the network's flow.
    cluster_radius_m, max_flow_diff_m, min_points : float, float, int
        How movers form clusters (closer than the radius, predicted motions within the
        difference), and the smallest cluster that is fitted.
    max_fit_points, iterations, start_scales : int, int, tuple
        ICP's budget per cluster, and the multiples of the network's motion it starts from.
    start_margin, accept_margin, match_radius_m, trim : float
        How much better a fit must match ``pc_t1`` than the network's motion, which matches count,
        and the fraction of the closest matches it fits on.
    max_change_m, max_rotation_deg : float
        Fits that move a cluster farther from the network's motion, or turn it more, are refused.
    search : bool
        Also search the small clusters left static or slow (at most ``search_below_m`` after the
        movers' fit; pedestrians, mostly) for motion; the
        ``search_*`` fields set that search's clustering, thresholds and limits.
    """

    min_motion_m: float = 0.15       # per frame: slower points keep the network's flow
    cluster_radius_m: float = 1.0    # candidates closer than this join one cluster,
    max_flow_diff_m: float = 0.1     # unless their predicted motions differ by more than this (per frame)
    min_points: int = 30             # smaller clusters keep the network's flow
    max_fit_points: int = 200        # ICP runs on at most this many points of a cluster
    iterations: int = 10
    # ICP runs from each of these multiples of the network's motion: 0 for static structure the
    # network moves a little, above 1 for movers it under-predicts (real cars at about half speed).
    start_scales: tuple = (0.0, 1.0, 1.3, 1.6, 2.0)
    start_margin: float = 0.1        # a start (or an end) must match this fraction better to beat the network's
    # ICP runs only from the starts that match within this multiple of a cluster's best start (and
    # always from the network's motion; inf: from every start). A run from a start that matches far
    # worse was measured to end best nowhere that mattered (docs/runtime.md).
    start_cost_ratio: float = 2.0
    accept_margin: float = 0.05      # the fit must match this fraction better than the network's motion
    match_radius_m: float = 1.0      # matches farther than this are not used
    trim: float = 0.8                # fit on this fraction of the closest matches
    max_change_m: float = 1.0        # refuse fits that move the cluster farther than this, or than its own
                                     # predicted motion when that is longer, from the network's motion
    max_rotation_deg: float = 15.0   # refuse fits that turn the cluster more than this per frame
    # The search for movers the network left static or moves too slowly (pedestrians, mostly: the
    # teachers barely move them, so neither does the student). See search_static.
    search: bool = True
    # Per frame: the rows at most this fast after the movers' fit are searched. The movers' fit leaves
    # rows below min_motion_m alone, and a walker the network moves at 0.05-0.15 m would keep that
    # under-predicted motion if only the rows at rest were searched.
    search_below_m: float = 0.15
    search_radius_m: float = 0.5     # the rest of the points cluster at this radius (a person beside a wall stays apart)
    search_min_points: int = 8
    search_max_extent_m: float = 2.5  # wider clusters are not searched (walls, vegetation, parked rows)
    search_min_cost_m: float = 0.02  # only clusters matching pc_t1 worse than this where they stand are fitted,
    search_min_cost_spacing: float = 0.0  # and worse than this multiple of their own mean point spacing (0: off)
    search_step_m: float = 0.15      # the 8 horizontal start offsets of the search lie this far out
    # ICP runs from rest and from the search_runs - 1 offsets that match best; a third run costs time
    # and gained nothing measurable (docs/runtime.md, "After the network").
    search_runs: int = 2
    # A run from an offset is made only where that offset matches below this multiple of the cost at
    # rest, on the scanned rows (inf: always). Static clusters match best at rest.
    search_offset_ratio: float = 1.25
    search_ratio: float = 0.8        # a fit is taken when it matches below this fraction of the cost at rest
    search_min_gain_m: float = 0.01  # and at least this much better
    search_max_motion_m: float = 0.6  # per frame; faster fits are refused (a small mover is slow)
    search_max_vertical_m: float = 0.1  # refuse fits that mostly move up or down (ring-to-ring slides)
    # False: the search fits translations only. A walker's swinging legs pull a rigid fit into
    # turning, past max_rotation_deg, and the fit is refused; over one frame a walker barely turns.
    search_rotation: bool = False
    # False: the search's fits move a cluster horizontally only. Between two sweeps a small cluster's
    # points lie on the same few scan rings, and a free fit slides up or down between them by a
    # sizeable part of a walker's motion; over one frame a walker on the ground does not climb.
    search_vertical: bool = False

    def __post_init__(self):
        for name in ("min_motion_m", "cluster_radius_m", "max_flow_diff_m", "match_radius_m", "max_change_m", "max_rotation_deg",
                     "search_below_m", "search_radius_m", "search_max_extent_m", "search_min_cost_m", "search_step_m",
                     "search_max_motion_m", "search_max_vertical_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"RefineConfig.{name} must be a finite number > 0, got {v!r}")
        if self.search_below_m > self.search_max_motion_m:
            # Rows faster than any fit the search may take would only be slowed down by it.
            raise ValueError(f"RefineConfig.search_below_m ({self.search_below_m!r}) must be at most "
                             f"search_max_motion_m ({self.search_max_motion_m!r})")
        if not (isinstance(self.start_cost_ratio, (int, float)) and self.start_cost_ratio >= 1):
            raise ValueError(f"RefineConfig.start_cost_ratio must be a number >= 1 (inf: every start), "
                             f"got {self.start_cost_ratio!r}")
        if not (isinstance(self.search_offset_ratio, (int, float)) and self.search_offset_ratio > 0):
            raise ValueError(f"RefineConfig.search_offset_ratio must be a number > 0 (inf: always), "
                             f"got {self.search_offset_ratio!r}")
        if not (isinstance(self.search_runs, (int, np.integer)) and 1 <= self.search_runs <= 9):
            raise ValueError(f"RefineConfig.search_runs must be an integer from 1 to 9 (rest and 8 offsets), "
                             f"got {self.search_runs!r}")
        for name in ("min_points", "max_fit_points", "iterations", "search_min_points"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 1):
                raise ValueError(f"RefineConfig.{name} must be an integer >= 1, got {v!r}")
        scales = self.start_scales
        if (not isinstance(scales, (tuple, list)) or not scales
                or not all(isinstance(v, (int, float)) and np.isfinite(v) and v >= 0 for v in scales)):
            raise ValueError(f"RefineConfig.start_scales must be a non-empty tuple of finite numbers >= 0, got {scales!r}")
        object.__setattr__(self, "start_scales", tuple(float(v) for v in scales))
        for name in ("search", "search_rotation", "search_vertical"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"RefineConfig.{name} must be True or False, got {getattr(self, name)!r}")
        if not (isinstance(self.search_min_gain_m, (int, float)) and 0 <= self.search_min_gain_m < np.inf):
            raise ValueError(f"RefineConfig.search_min_gain_m must be a finite number >= 0, got {self.search_min_gain_m!r}")
        if not (isinstance(self.search_min_cost_spacing, (int, float)) and 0 <= self.search_min_cost_spacing < np.inf):
            raise ValueError("RefineConfig.search_min_cost_spacing must be a finite number >= 0, "
                             f"got {self.search_min_cost_spacing!r}")
        if not (isinstance(self.search_ratio, (int, float)) and 0 < self.search_ratio <= 1):
            raise ValueError(f"RefineConfig.search_ratio must be in (0, 1], got {self.search_ratio!r}")
        for name in ("start_margin", "accept_margin"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v < 1):
                raise ValueError(f"RefineConfig.{name} must be in [0, 1), got {v!r}")
        if not (0 < self.trim <= 1):
            raise ValueError(f"RefineConfig.trim must be in (0, 1], got {self.trim!r}")

    def to_dict(self) -> dict:
        return asdict(self)


# The refinement that teachers' labels go through: the defaults, with every ICP run the two ratios
# below would leave out (the movers' fit from every start, the search from the best offset for every
# cluster). Labels are made once, offline, so the time those rules save is not worth the few walkers
# they lose there (docs/runtime.md, "After the network").
LABEL_REFINE = RefineConfig(search_offset_ratio=np.inf, start_cost_ratio=np.inf)


def label_settings() -> dict:
    """Every setting that shapes the output of the teachers' refinement (:data:`LABEL_REFINE`): its
    :class:`RefineConfig` fields and the module's fixed search settings. Label stores of teachers that
    run the refinement key their labels on it, so a label made by another version of these steps is
    made again. ``start_cost_ratio`` and ``search_offset_ratio`` are left out at inf, the rules before
    the fields existed, so the stores made then keep their keys."""
    settings = asdict(LABEL_REFINE)
    for later in ("start_cost_ratio", "search_offset_ratio"):
        if settings[later] == np.inf:
            del settings[later]
    return {**settings, "fixed": {
        "static_m": STATIC_M, "search_match_m": SEARCH_MATCH_M, "search_fit_points": SEARCH_FIT_POINTS,
        "search_scan_points": SEARCH_SCAN_POINTS, "line_ratio": LINE_RATIO, "line_cos": LINE_COS}}


def runtime_option(value, cls, arg: str):
    """None (off) or the config to use, from a runtime argument such as ``refine`` or
    ``static_gate``: False/None, True (``cls()``, the defaults) or an instance of ``cls``.
    Both steps match points against the next cloud, so a missing pykdtree is named here."""
    if value is False or value is None:
        return None
    if not (value is True or isinstance(value, cls)):
        raise TypeError(f"{arg} must be False, True or a flowkit.{cls.__name__}, got {value!r}")
    try:
        import pykdtree.kdtree  # noqa: F401  (the nearest-neighbour search)
    except ModuleNotFoundError as exc:
        raise RuntimeError(f"{arg} needs pykdtree; {exc.name} is missing: "
                           f"pip install pykdtree, or use {arg}=False") from None
    return cls() if value is True else value


def refine_config(refine) -> RefineConfig | None:
    """The config of a runtime ``refine`` argument (see :func:`runtime_option`)."""
    return runtime_option(refine, RefineConfig, "refine")


def _pack(ijk: np.ndarray, span: np.ndarray) -> np.ndarray:
    """One int64 key per row of non-negative cell indices ``ijk`` (each axis below ``span``)."""
    return (ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]


def _unpack(keys: np.ndarray, span: np.ndarray) -> np.ndarray:
    """The cell indices of :func:`_pack`'s keys."""
    return np.stack([keys // (span[1] * span[2]), (keys // span[2]) % span[1], keys % span[2]], axis=1)


def unique_keys(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(keys, return_inverse=True)`` of non-negative int64 ``keys``, the same arrays.

    numpy sorts plain int64 values with its SIMD sort, but ``np.unique``'s inverse needs an argsort,
    which has no such path; so each key carries its row in its low bits, one sort of those values
    gives both the order and the sorted keys. Falls back to ``np.unique`` where a key has no room
    for the row bits.
    """
    keys = np.asarray(keys, dtype=np.int64)
    n = len(keys)
    bits = max(int(n - 1).bit_length(), 1)
    if n == 0 or keys.min() < 0 or int(keys.max()) >= 1 << (62 - bits):
        out, inverse = np.unique(keys, return_inverse=True)
        return out, inverse.reshape(-1)
    packed = np.sort((keys << bits) | np.arange(n, dtype=np.int64))
    ordered = packed >> bits
    first = np.empty(n, dtype=bool)
    first[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
    inverse = np.empty(n, dtype=np.int64)
    inverse[packed & ((1 << bits) - 1)] = np.cumsum(first) - 1
    return ordered[first], inverse


def even_stride(group: np.ndarray, k: int, limit: int) -> np.ndarray:
    """Bool mask of rows to use: an even stride through each of the ``k`` groups (in row order), at most
    ``limit`` rows per group, so a large group costs no more than a small one and is still covered
    end to end, the same on every run."""
    count = np.bincount(group, minlength=k)
    order = np.argsort(group, kind="stable")
    rank = np.empty(len(group), dtype=np.int64)
    rank[order] = np.arange(len(group)) - np.concatenate([[0], np.cumsum(count)[:-1]])[group[order]]
    return rank % np.maximum(1, -(-count // limit))[group] == 0


def group_median(values: np.ndarray, group: np.ndarray, k: int) -> np.ndarray:
    """Median of each of the ``k`` groups' rows of ``values`` (n, d), (k, d): bit for bit what
    ``np.median`` gives per group (the middle value, or the mean of the two middle values; +0.0 for
    a zero; NaN for a group with a NaN), in one sort per column instead of a call per group.
    Raises ValueError when a group has no row."""
    n = np.bincount(group, minlength=k)
    if len(n) > k or not n.all():
        raise ValueError(f"group_median needs every one of the {k} groups to have a row")
    first = np.concatenate([[0], np.cumsum(n)[:-1]])
    lo, hi = first + (n - 1) // 2, first + n // 2
    out = np.empty((k, values.shape[1]))
    for c in range(values.shape[1]):
        col = values[:, c]
        s = col[np.lexsort((col, group))]
        # One middle value is taken as is (halving a doubled value could overflow); + 0.0 turns -0.0
        # into 0.0 as np.median's mean does.
        with np.errstate(over="ignore"):  # the mean is not used where lo == hi
            out[:, c] = np.where(lo == hi, s[lo], (s[lo] + s[hi]) / 2) + 0.0
        nan = np.bincount(group, weights=np.isnan(col), minlength=k) > 0
        out[nan, c] = np.nan
    return out


def group_bounds(values: np.ndarray, group: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-group minimum and maximum of each column of ``values`` (n, d): two (k, d) arrays."""
    lo = np.empty((k, values.shape[1]))
    hi = np.empty((k, values.shape[1]))
    # One column at a time: ufunc.at on 1-D arrays takes a fast path that 2-D rows do not.
    for c in range(values.shape[1]):
        col = np.full(k, np.inf)
        np.minimum.at(col, group, values[:, c])
        lo[:, c] = col
        col = np.full(k, -np.inf)
        np.maximum.at(col, group, values[:, c])
        hi[:, c] = col
    return lo, hi


def finite_points(xyz_t, idx: np.ndarray, flow: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(idx, points)``: rows ``idx`` of ``xyz_t`` as float64 (n, 3), less the rows whose point (or,
    with ``flow``, whose row of ``flow``) is not finite."""
    p = np.take(np.asarray(xyz_t)[:, :3], idx, axis=0).astype(np.float64)
    finite = finite_rows(p)
    if flow is not None:
        finite &= finite_rows(np.take(flow, idx, axis=0))
    return (idx, p) if finite.all() else (idx[finite], p[finite])


# Voxels of half the radius link when their centres are at most the radius apart: integer offsets with
# a squared length of at most 4. One half of that stencil (the other half is the same pairs reversed).
_STENCIL = np.array([o for o in np.ndindex(5, 5, 5) if sum((v - 2) ** 2 for v in o) <= 4
                     and tuple(v - 2 for v in o) > (0, 0, 0)], dtype=np.int64) - 2
# The same stencil by column: ((di, dj), its dk values, ascending and consecutive).
_STENCIL_COLUMNS = [((int(di), int(dj)), sorted(int(o[2]) for o in _STENCIL if (o[0], o[1]) == (di, dj)))
                    for di, dj in sorted({(o[0], o[1]) for o in _STENCIL})]


def clusters(points: np.ndarray, radius: float, flow: np.ndarray | None = None, max_flow_diff: float = np.inf) -> np.ndarray:
    """Cluster label per point: connected components of occupied voxels (size radius / 2) within ``radius``.

    With ``flow``, two voxels link only when their mean flows differ by at most
    ``max_flow_diff``, so a cyclist beside a faster car is a cluster of its own.
    """
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    # Cell indices per column (reductions over the rows of an (N, 3) array are slow), two cells in
    # from the edge of their box so that no stencil offset leaves it.
    ijk = [col.astype(np.int64) for col in np.floor(points / (0.5 * radius)).T]
    for col in ijk:
        col -= col.min() - 2
    span = np.array([col.max() + 3 for col in ijk])
    # One integer key per cell (as _pack makes it): unique keys are much faster to find than unique rows,
    # and their sorted order lets each stencil offset find its neighbours by one search of sorted values.
    keys, point_cell = unique_keys((ijk[0] * span[1] + ijk[1]) * span[2] + ijk[2])
    pairs, last = [], len(keys) - 1
    for (di, dj), dks in _STENCIL_COLUMNS:
        # Inside the box a shift of the key is a shift of the cell. The stencil's offsets with one (di, dj)
        # are consecutive in dk, hence in key: with ``pos`` the first key at or above the lowest of them,
        # the cell dk - dks[0] higher is one of the keys dk - dks[0] or fewer places after it (the keys
        # are unique integers), so one search serves the whole column.
        low = int(_pack(np.array([[di, dj, dks[0]]]), span)[0])
        pos = np.arange(1, len(keys) + 1) if low == 1 else np.searchsorted(keys, keys + low)
        at = [np.minimum(pos + t, last) for t in range(len(dks))]
        after = [keys[a] for a in at]
        for m in range(len(dks)):
            want = keys + (low + m)
            for t in range(m + 1):  # a key equal to the target is the target cell (found once per t at most)
                hit = np.flatnonzero(after[t] == want)
                pairs.append(np.stack([hit, at[t][hit]], axis=1))
    edges = np.concatenate(pairs)
    if flow is not None and len(edges):
        count = np.bincount(point_cell, minlength=len(keys))[:, None]
        per_cell = np.stack([np.bincount(point_cell, weights=flow[:, k], minlength=len(keys)) for k in range(3)], axis=1) / count
        edges = edges[row_norm(per_cell[edges[:, 0]] - per_cell[edges[:, 1]]) <= max_flow_diff]
    return components(len(keys), edges[:, 0], edges[:, 1])[point_cell]


def components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected-component label (0..k-1) of each of ``n`` nodes joined by the edges ``a[i] - b[i]``,
    numbered in the order of each component's smallest node, as ``scipy.sparse.csgraph``'s
    ``connected_components`` numbers them.

    Min-label hooking with pointer jumping, in numpy: the voxel graphs here converge in a few rounds,
    and the runtime then needs no scipy import (about 35 MB of peak memory: scipy maps its own BLAS).
    """
    label = np.arange(n)
    while True:
        la, lb = label[a], label[b]
        if np.array_equal(la, lb):  # every edge joins equal labels: each is its component's smallest node
            break
        low = np.minimum(la, lb)
        np.minimum.at(label, la, low)  # hook each edge's roots onto the smaller one
        np.minimum.at(label, lb, low)
        while True:  # point every node at its root
            up = label[label]
            if np.array_equal(up, label):
                break
            label = up
    return (np.cumsum(label == np.arange(n)) - 1)[label]


def _batched_kabsch(src, dst, group, weight, k, rotate: bool = True, vertical: bool = True):
    """Per-group rigid fits ``(R (k, 3, 3), t (k, 3), n (k,))`` of weighted point pairs, in one pass
    (``rotate=False``: translations only, R = I; ``vertical=False``: each group's weighted centroid
    keeps its height, so the fit moves it horizontally only)."""
    n = np.bincount(group, weights=weight, minlength=k)
    safe = np.maximum(n, 1e-12)[:, None]
    cs = np.stack([np.bincount(group, weights=weight * src[:, i], minlength=k) for i in range(3)], 1) / safe
    cd = np.stack([np.bincount(group, weights=weight * dst[:, i], minlength=k) for i in range(3)], 1) / safe
    if not rotate:
        t = cd - cs
        if not vertical:
            t[:, 2] = 0.0
        return np.repeat(np.eye(3)[None], k, axis=0), t, n
    a, b = src - cs[group], dst - cd[group]
    h = np.stack([np.bincount(group, weights=weight * a[:, i] * b[:, j], minlength=k)
                  for i in range(3) for j in range(3)], 1).reshape(k, 3, 3)
    u, _, vt = np.linalg.svd(h)
    d = np.ones((k, 3))
    d[:, 2] = np.sign(np.linalg.det(np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)))
    r = np.swapaxes(vt, 1, 2) @ (d[:, :, None] * np.swapaxes(u, 1, 2))
    t = cd - np.einsum("kij,kj->ki", r, cs)
    if not vertical:  # the centroid's height after the fit, r cs + t, is set back to cs's
        t[:, 2] = cs[:, 2] - np.einsum("kj,kj->k", r[:, 2], cs)
    return r, t, n


def _trimmed_cost(tree, pts, group, k, cfg):
    """Per-group trimmed mean match distance (misses count as the match radius) and the matches kept."""
    d, j = tree.query(pts, cfg.match_radius_m)
    d = np.minimum(d, cfg.match_radius_m)
    # Rank each point's distance within its group: sort by (group, distance), as one float key (the
    # scaled distance lies in [0, 0.5], below the next group's key); several times faster than a lexsort.
    order = np.argsort(group + d * (0.5 / cfg.match_radius_m))
    size = np.bincount(group, minlength=k)
    first = np.concatenate([[0], np.cumsum(size)[:-1]])
    rank = np.empty(len(d), dtype=np.int64)
    rank[order] = np.arange(len(d)) - first[group[order]]
    limit = np.maximum(1, (cfg.trim * size).astype(np.int64))
    trimmed = rank < limit[group]
    cost = np.bincount(group, weights=np.where(trimmed, d, 0.0), minlength=k) / np.maximum(limit, 1)
    keep = trimmed & (d < cfg.match_radius_m)
    return cost, keep, np.minimum(j, tree.n - 1)


def _icp(src, group, start, tree, cfg: RefineConfig, rotate: bool = True, vertical: bool = True, first=None):
    """Trimmed point-to-point ICP of every group of ``src`` onto ``tree``'s points at once.

    ``start`` (k, 3): each group's initial translation. Returns ``(R, t, cost_start, cost_end)``
    per group. The groups still moving share one nearest-neighbour query per iteration; a
    group stops once its translation changes by less than a millimetre. ``first``: the
    :func:`_trimmed_cost` of ``src`` at the starts, when the caller has it.
    """
    k = len(start)
    r = np.repeat(np.eye(3)[None], k, axis=0)
    t = np.asarray(start, dtype=np.float64).copy()
    cost0, keep, j = _trimmed_cost(tree, src + t[group], group, k, cfg) if first is None else first
    cost = cost0.copy()
    active = np.ones(k, dtype=bool)
    for _ in range(cfg.iterations):
        rows = active[group]
        r_new, t_new, n = _batched_kabsch(src[rows], tree.points[j[rows]], group[rows], keep[rows].astype(np.float64), k,
                                          rotate, vertical)
        moved = active & (n >= 3)  # groups with too few matches keep their transform and stop
        step = np.abs(t_new - t).max(axis=1)
        r[moved], t[moved] = r_new[moved], t_new[moved]
        active = moved & (step >= 1e-3)
        rows = moved[group]
        if not rows.any():
            break
        # Without rotations R is the identity, and R p is p exactly: the per-row matrix product is skipped.
        turned = np.einsum("pij,pj->pi", r[group[rows]], src[rows]) if rotate else src[rows]
        c, kp, jj = _trimmed_cost(tree, turned + t[group[rows]], group[rows], k, cfg)
        cost[moved], keep[rows], j[rows] = c[moved], kp, jj
        if not active.any():
            break
    return r, t, cost0, cost


def fit_clusters(src, group, start, tree, cfg: RefineConfig):
    """The best of several ICP runs per group of ``src``: ``(R, t, cost_network, cost_end)``.

    ``start`` (k, 3) is each group's predicted motion. ICP runs from every multiple of it in
    ``cfg.start_scales`` and from the motion itself, all groups and starts at once; ``cost_network``
    is the trimmed match distance at the predicted motion.
    """
    k = len(start)
    start = np.asarray(start, dtype=np.float64)
    # Networks get the heading of a mover right more reliably than its speed, and ICP slides into the
    # nearest minimum along a long side, so each speed along the predicted direction gets its own run.
    scales = [1.0] + [s for s in cfg.start_scales if s != 1.0]
    m = len(scales)
    starts = np.concatenate([s * start for s in scales])
    rows = np.tile(src, (m, 1))
    groups = np.concatenate([group + i * k for i in range(m)])
    first = _trimmed_cost(tree, rows + starts[groups], groups, m * k, cfg)
    c0 = first[0].reshape(m, k)
    run = c0 <= cfg.start_cost_ratio * c0.min(axis=0)
    run[0] = True  # the network's own motion: every comparison below is against it
    r, t, c = _some_runs(rows, groups, starts, run.reshape(-1), tree, cfg, first)
    r, t, c = (v.reshape(m, k, *v.shape[1:]) for v in (r, t, c))
    pick = np.arange(k)
    # The run to keep is the one from the best-matching start, and another only when its end is clearly
    # better: a long flat side matches itself almost as well at any speed along it (the aperture
    # problem), and there the network knows more. Starts and ends are compared the same way.
    base = np.zeros(k, dtype=np.int64)
    for i in range(1, m):
        base[c0[i] < np.minimum(c0[base, pick], (1.0 - cfg.start_margin) * c0[0])] = i
    best = base.copy()
    for i in range(m):
        best[c[i] < np.minimum(c[best, pick], (1.0 - cfg.start_margin) * c[base, pick])] = i
    return r[best, pick], t[best, pick], c0[0], c[best, pick]


def _some_runs(src, group, starts, run, tree, cfg, first=None, rotate: bool = True, vertical: bool = True):
    """:func:`_icp` of the groups with ``run`` True only: ``(R, t, cost_end)`` of every group, the
    identity, the start and inf for the others. ``first``: the trimmed cost of every group at its start,
    when the caller has it."""
    ids = np.flatnonzero(run)
    position = np.full(len(run), -1)
    position[ids] = np.arange(len(ids))
    rows = np.flatnonzero(position[group] >= 0)
    if first is not None:
        cost0, keep, j = first
        first = (cost0[ids], keep[rows], j[rows])
    r_run, t_run, _, end = _icp(src[rows], position[group[rows]], starts[ids], tree, cfg, rotate, vertical, first)
    r = np.repeat(np.eye(3)[None], len(run), axis=0)
    t = np.array(starts, dtype=np.float64)
    cost = np.full(len(run), np.inf)
    r[ids], t[ids], cost[ids] = r_run, t_run, end
    return r, t, cost


def _near_any(q: np.ndarray, anchors: np.ndarray, size: float) -> np.ndarray:
    """The rows of ``q`` in a cell (of edge ``size``) that holds an anchor or touches one that does.

    Every row within ``size`` of an anchor is kept; building the search tree over
    these rows instead of the whole cloud is most of the refinement's saving on a
    large sweep with few movers.
    """
    a = np.floor(anchors / size).astype(np.int64)
    lo, hi = a.min(axis=0) - 1, a.max(axis=0) + 1
    span = hi - lo + 1
    scaled = q / size
    # floor(v) >= lo exactly when v >= lo, and floor(v) <= hi when v < hi + 1 (integer bounds), so
    # the box test runs per column on the scaled values and only the rows inside it are floored.
    inside = np.ones(len(q), dtype=bool)
    for c in range(3):
        v = scaled[:, c]
        inside &= (v >= lo[c]) & (v < hi[c] + 1)
    rows = np.flatnonzero(inside)
    cq = np.floor(np.take(scaled, rows, axis=0)).astype(np.int64) - lo
    offsets = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    cells = _unpack(np.unique(_pack(a - lo, span)), span)
    dilated = np.unique(_pack(np.clip((cells[:, None, :] + offsets[None]).reshape(-1, 3), 0, span - 1), span))
    return np.take(q, rows[np.isin(_pack(cq, span), dilated)], axis=0)


def _reach_tree(q: np.ndarray, anchors: np.ndarray, size: float) -> PointTree | None:
    """A tree over the rows of ``q`` within ``size`` of an anchor (:func:`_near_any`), for a caller
    without a shared tree; None when fewer than 3 rows are left."""
    q = _near_any(q, anchors, size)
    return PointTree(q) if len(q) >= 3 else None


def refine(xyz_t, xyz_t1, object_flow, candidates, cfg: RefineConfig = RefineConfig(), *, tree: PointTree | None = None):
    """Refined object motion ``(N, 3)`` float32 and the number of clusters whose fit was taken.

    The clusters the network moves are fitted first; then, with ``cfg.search``, small clusters
    that are left static or slow (``search_below_m``) are searched for motion (:func:`search_static`).
    """
    out, taken = refine_movers(xyz_t, xyz_t1, object_flow, candidates, cfg, tree=tree)
    if cfg.search:
        out, found = search_static(xyz_t, xyz_t1, out, candidates, cfg, tree=tree)
        taken += found
    return out, taken


def refine_movers(xyz_t, xyz_t1, object_flow, candidates, cfg: RefineConfig = RefineConfig(), *,
                  tree: PointTree | None = None):
    """Object motion ``(N, 3)`` float32 with the network's movers fitted, and how many fits were taken.

    ``xyz_t`` (N, 3): ``pc_t`` in the common frame; ``xyz_t1`` (M, 3): the points
    of ``pc_t1`` to register onto (ground removed); ``object_flow`` (N, 3): the
    network's motion; ``candidates`` (N,) bool: rows that may be refined (the
    network saw them). Rows outside the taken clusters are returned unchanged. ``tree``: a
    :class:`PointTree` over the finite rows of ``xyz_t1`` (as float64) to match against, when the
    caller shares one between steps; the matches are then searched in it instead of a tree built here.
    """
    out = np.array(object_flow, dtype=np.float32, copy=True)
    # Non-finite rows never join a cluster (one inf flow would poison its voxel's mean motion).
    with np.errstate(invalid="ignore"):
        idx = np.flatnonzero(np.asarray(candidates, bool) & (row_norm(out) > cfg.min_motion_m))
    idx, p = finite_points(xyz_t, idx, out)
    q = finite64(xyz_t1) if tree is None else tree.points
    if len(idx) < cfg.min_points or len(q) < 3:
        return out, 0
    flow = out[idx].astype(np.float64)
    label = clusters(p, cfg.cluster_radius_m, flow, cfg.max_flow_diff_m)
    counts = np.bincount(label)
    big = np.flatnonzero(counts >= cfg.min_points)
    if len(big) == 0:
        return out, 0
    group_of = np.full(len(counts), -1)
    group_of[big] = np.arange(len(big))
    g = group_of[label]
    # The clusters' rows sorted by cluster (each cluster one contiguous run of ``order``, in row order).
    order = np.flatnonzero(g >= 0)
    order = order[np.argsort(g[order], kind="stable")]
    gs = g[order]
    start = group_median(flow[order], gs, len(big))
    if tree is None:  # no shared tree: one over the part of pc_t1 a cluster can reach from any of its starts
        scales = sorted({0.0, 1.0, 2.0, *cfg.start_scales})
        anchors = np.concatenate([p[order] + s * flow[order] for s in scales])
        tree = _reach_tree(q, anchors, cfg.max_change_m + cfg.match_radius_m)
        if tree is None:
            return out, 0
    fit = order[even_stride(gs, len(big), cfg.max_fit_points)]
    r, t, cost0, cost = fit_clusters(p[fit], g[fit], start, tree, cfg)
    moved = np.einsum("pij,pj->pi", r[gs], p[order]) + t[gs] - p[order]
    median_moved = group_median(moved, gs, len(big))
    # The network's speed error is proportional to the speed (about 0.55x on real cars), so the fit
    # may move a cluster by up to its own predicted motion, and by max_change_m at least.
    allowed = np.maximum(cfg.max_change_m, np.linalg.norm(start, axis=1))
    cos_max = np.cos(np.radians(cfg.max_rotation_deg))
    take = ((cost < (1.0 - cfg.accept_margin) * cost0)
            & ((np.trace(r, axis1=1, axis2=2) - 1) / 2 >= cos_max)
            & (np.linalg.norm(median_moved - start, axis=1) <= allowed))
    rows = take[gs]
    out[idx[order[rows]]] = moved[rows]
    return out, int(take.sum())



def _best_run(src, group, k, clusters_of_run, starts, tree, cfg):
    """The search's ICP runs, all at once: run j fits the clusters ``clusters_of_run[j]`` (ascending; rows
    ``src`` of ``group``, k clusters), from ``starts`` (one row per fitted cluster, run after run). Per
    cluster, the run that ends with the lowest cost: ``(R (k, 3, 3), t (k, 3), cost (k,))``; run 0 must
    fit every cluster."""
    m = len(clusters_of_run)
    run = np.zeros((m, k), dtype=bool)
    for j, which in enumerate(clusters_of_run):
        run[j, which] = True
    every = np.zeros((m, k, 3))
    every[run] = starts  # run-major, clusters ascending: the order of ``starts``
    r, t, cost = _some_runs(np.tile(src, (m, 1)), np.concatenate([group + j * k for j in range(m)]),
                            every.reshape(-1, 3), run.reshape(-1), tree, cfg,
                            rotate=cfg.search_rotation, vertical=cfg.search_vertical)
    best = cost.reshape(m, k).argmin(axis=0) * k + np.arange(k)  # the first of equal ends
    return r[best], t[best], cost[best]


def _along_a_line(xy: np.ndarray, group: np.ndarray, k: int, motion_xy: np.ndarray) -> np.ndarray:
    """Per group: True when its points ``xy`` lie along a horizontal line (``LINE_RATIO``) and its
    ``motion_xy`` runs along that line (``LINE_COS``). Such a cluster (a rail, a kerb edge, a ring on
    a far wall) matches itself anywhere along its length, so that motion is not observable."""
    n = np.maximum(np.bincount(group, minlength=k), 1)[:, None]
    centre = np.stack([np.bincount(group, weights=xy[:, i], minlength=k) for i in range(2)], axis=1) / n
    d = xy - centre[group]
    cov = np.stack([np.bincount(group, weights=d[:, i] * d[:, j], minlength=k) for i, j in ((0, 0), (0, 1), (1, 1))], 1) / n
    w, v = np.linalg.eigh(np.stack([cov[:, [0, 1]], cov[:, [1, 2]]], axis=1))
    along = np.abs((motion_xy * v[:, :, 1]).sum(axis=1)) > LINE_COS * np.linalg.norm(motion_xy, axis=1)
    return (w[:, 0] < LINE_RATIO * w[:, 1]) & along


def search_static(xyz_t, xyz_t1, object_flow, candidates, cfg: RefineConfig = RefineConfig(), *,
                  tree: PointTree | None = None):
    """Object motion ``(N, 3)`` float32 with small movers that the network left static or too slow fitted, and their count.

    The rows of ``candidates`` whose motion is at most ``search_below_m`` are clustered at
    ``search_radius_m``. A cluster at most ``search_max_extent_m`` wide, of at least
    ``search_min_points`` points, that matches ``xyz_t1`` worse than ``search_min_cost_m``
    where it stands (trimmed mean distance) is registered by ICP (translations only unless
    ``search_rotation``, horizontal only unless ``search_vertical``) from rest and from the ``search_runs`` - 1 best-matching (on
    ``SEARCH_SCAN_POINTS`` of its rows) of the offsets ``search_step_m`` out in 8 horizontal
    directions, each where it matches below ``search_offset_ratio`` times rest on those rows. The best end is taken when it matches
    below ``search_ratio`` of the cost at rest and ``search_min_gain_m`` better, and its
    median motion is horizontal, at least ``STATIC_M`` and at most ``search_max_motion_m``, and
    does not run along a line-shaped cluster (:func:`_along_a_line`). Arguments as for :func:`refine`.
    """
    cfg = replace(cfg, match_radius_m=SEARCH_MATCH_M)
    out = np.array(object_flow, dtype=np.float32, copy=True)
    with np.errstate(invalid="ignore"):
        idx = np.flatnonzero(np.asarray(candidates, bool) & (row_norm(out) <= cfg.search_below_m))
    idx, p = finite_points(xyz_t, idx)
    q = finite64(xyz_t1) if tree is None else tree.points
    if len(idx) < cfg.search_min_points or len(q) < 3:
        return out, 0
    label = clusters(p, cfg.search_radius_m)
    count = np.bincount(label)
    lo, hi = group_bounds(p[:, :2], label, len(count))
    small = (count >= cfg.search_min_points) & ((hi - lo).max(axis=1) <= cfg.search_max_extent_m)
    rows = np.flatnonzero(small[label])  # rows of p in small clusters, and their cluster 0..k-1
    if len(rows) == 0:
        return out, 0
    g, k = (np.cumsum(small) - 1)[label[rows]], int(small.sum())
    if tree is None:  # no shared tree: one over the part of pc_t1 these clusters can reach
        tree = _reach_tree(q, p[rows], cfg.search_max_motion_m + cfg.match_radius_m)
        if tree is None:
            return out, 0
    # Each cluster is fitted on at most SEARCH_FIT_POINTS of its rows; the fit then moves all of them.
    fit = even_stride(g, k, SEARCH_FIT_POINTS)
    cost0 = _trimmed_cost(tree, p[rows[fit]], g[fit], k, cfg)[0]
    # Most small clusters are static and match where they stand; only the others are fitted.
    bad = cost0 >= cfg.search_min_cost_m
    if cfg.search_min_cost_spacing > 0:
        # Sparse clutter matches no better than its own point spacing even when static.
        from scipy.spatial import cKDTree

        own = cKDTree(p[rows[fit]]).query(p[rows[fit]], k=2)[0][:, 1]
        spacing = np.bincount(g[fit], weights=own, minlength=k) / np.maximum(np.bincount(g[fit], minlength=k), 1)
        bad &= cost0 >= cfg.search_min_cost_spacing * spacing
    if not bad.any():
        return out, 0
    keep = bad[g]
    rows, fit, g = rows[keep], fit[keep], (np.cumsum(bad) - 1)[g[keep]]
    k, cost0 = int(bad.sum()), cost0[bad]
    src, gf = p[rows[fit]], g[fit]
    angle = np.arange(8) * (np.pi / 4)
    offsets = cfg.search_step_m * np.stack([np.cos(angle), np.sin(angle), np.zeros(8)], axis=1)
    # The scan: the 8 offsets and rest on at most SEARCH_SCAN_POINTS rows of each cluster, in one query
    # (copy i of cluster g is group i * k + g; copy 8 is at rest).
    scan = even_stride(gf, k, SEARCH_SCAN_POINTS)
    tried = np.concatenate([offsets, np.zeros((1, 3))])
    pts, grp = src[scan], gf[scan]
    scanned = _trimmed_cost(tree, (pts[None] + tried[:, None]).reshape(-1, 3),
                            (grp[None] + k * np.arange(9)[:, None]).reshape(-1), 9 * k, cfg)[0].reshape(9, k)
    ranked = np.argsort(scanned[:8], axis=0)
    # ICP runs from rest for every cluster, and from each of the search_runs - 1 best offsets where that
    # offset matches better than search_offset_ratio times rest on the scanned rows. A static cluster
    # matches best where it stands, and runs from afar for all of those were most of the search's time.
    clusters_of_run, starts = [np.arange(k)], [np.zeros((k, 3))]
    for i in range(cfg.search_runs - 1):
        which = np.flatnonzero(scanned[ranked[i], np.arange(k)] < cfg.search_offset_ratio * scanned[8])
        clusters_of_run.append(which)
        starts.append(offsets[ranked[i][which]])
    r, t, cost = _best_run(src, gf, k, clusters_of_run, np.concatenate(starts), tree, cfg)
    moved = np.einsum("pij,pj->pi", r[g], p[rows]) + t[g] - p[rows]
    median = group_median(moved, g, k)
    take = (~_along_a_line(p[rows, :2], g, k, median[:, :2])
            & (cost < cfg.search_ratio * cost0) & (cost0 - cost >= cfg.search_min_gain_m)
            & (np.linalg.norm(median[:, :2], axis=1) >= STATIC_M)
            & (np.linalg.norm(median, axis=1) <= cfg.search_max_motion_m)
            & (np.abs(median[:, 2]) <= cfg.search_max_vertical_m)
            & ((np.trace(r, axis1=1, axis2=2) - 1) / 2 >= np.cos(np.radians(cfg.max_rotation_deg))))
    hit = take[g]
    out[idx[rows[hit]]] = moved[hit]
    return out, int(take.sum())
