"""Preprocessing shared by training and inference (numpy only).

Both the torch student (``flowkit.train.student``) and the ONNX runtime
(``flowkit.runtime.estimator``) get their network inputs from :func:`prepare_pair`, so
the two cannot drift apart.

Steps, each a plain function of arrays:

1. :func:`compensate` - bring ``pc_t`` into ``pc_t1``'s frame with a known ego motion
   (float64 arithmetic, :func:`flowkit.runtime.geometry.rigid_flow`).
2. ground removal - :func:`flowkit.runtime.ground.ground_mask` on the points of both clouds
   inside the grid's x, y footprint (when the model expects ground-free input).
3. :func:`in_range` - finite points inside the model's grid.
4. :func:`voxelize` - sort the kept points by pillar and build the 9 point
   features (xyz, xyz minus the pillar's mean, xyz minus the pillar's centre)
   plus the index arrays the network needs.

:func:`prepare_pair` runs all of them; training and inference both call it.

Why sorted points and CSR offsets: the network must average its learned
point features per pillar. A scatter with a reduction does that in one op, but
it exports badly to ONNX and runs sequentially in onnxruntime. With the points
sorted by pillar, the average is a cumulative sum, two gathers at the segment
boundaries and a division, all of which export cleanly and run fast.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from flowkit.runtime.geometry import rigid_flow, xyz32
from flowkit.runtime.threads import both

# Order of the 9 per-point feature columns (recorded in the model metadata).
FEATURE_LAYOUT = (
    "x", "y", "z",
    "x_minus_pillar_mean", "y_minus_pillar_mean", "z_minus_pillar_mean",
    "x_minus_pillar_center", "y_minus_pillar_center", "z_minus_pillar_center",
)
NUM_FEATURES = len(FEATURE_LAYOUT)

# Names of the network inputs, in the order of ``FastFlow3D.forward`` and of the ONNX graph.
INPUT_NAMES = (
    "points_t", "pillar_offsets_t", "pillar_cells_t", "point_pillars_t",
    "points_t1", "pillar_offsets_t1", "pillar_cells_t1",
)


@dataclass(frozen=True)
class Grid:
    """A BEV pillar grid: ranges in metres (min inclusive, max exclusive) and pillar size."""

    x_range: tuple = (-51.2, 51.2)
    y_range: tuple = (-51.2, 51.2)
    z_range: tuple = (-3.0, 3.0)
    pillar_size: tuple = (0.2, 0.2)

    def __post_init__(self):
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ValueError(f"Grid.{name} must be (min, max) with max > min, got {(lo, hi)}")
        if min(self.pillar_size) <= 0:
            raise ValueError(f"Grid.pillar_size must be positive, got {self.pillar_size}")
        for name, size in (("x_range", self.pillar_size[0]), ("y_range", self.pillar_size[1])):
            lo, hi = getattr(self, name)
            n = (hi - lo) / size
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"Grid.{name} {(lo, hi)} is not a whole number of {size} m pillars")

    @property
    def nx(self) -> int:
        return int(round((self.x_range[1] - self.x_range[0]) / self.pillar_size[0]))

    @property
    def ny(self) -> int:
        return int(round((self.y_range[1] - self.y_range[0]) / self.pillar_size[1]))

    @property
    def num_cells(self) -> int:
        return self.nx * self.ny

    def to_dict(self) -> dict:
        return {k: list(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "Grid":
        return cls(**{k: tuple(float(x) for x in d[k]) for k in ("x_range", "y_range", "z_range", "pillar_size")})


@dataclass
class Voxels:
    """One cloud, voxelized. ``n`` kept points, ``p`` non-empty pillars.

    - ``features`` (n, 9) float32, rows sorted by pillar (layout: FEATURE_LAYOUT)
    - ``pillar_offsets`` (p + 1,) int64: pillar k holds feature rows
      ``pillar_offsets[k]:pillar_offsets[k + 1]`` (CSR layout)
    - ``pillar_cells`` (p,) int64: flat BEV cell ``iy * nx + ix`` of each pillar, unique, ascending
    - ``point_pillars`` (n,) int64: pillar (0..p-1) of each feature row
    - ``point_index`` (n,) int64: row of the input cloud that each feature row came from
    """

    features: np.ndarray
    pillar_offsets: np.ndarray
    pillar_cells: np.ndarray
    point_pillars: np.ndarray
    point_index: np.ndarray

    @property
    def num_points(self) -> int:
        return len(self.features)

    @property
    def num_pillars(self) -> int:
        return len(self.pillar_cells)


@dataclass
class PairInputs:
    """Network inputs for one pair; ``arrays()`` gives them by input name.

    ``xyz_t`` is ``pc_t`` in the common frame (after ego compensation);
    ``ground_t`` / ``ground_t1`` are the ground masks (all False when ground
    removal is off; only rows inside the grid's x, y footprint can be ground);
    ``in_range_t`` marks the finite rows of ``xyz_t`` inside the grid;
    ``ego_flow_t`` is ``T p - p`` per row of ``pc_t`` (float32, None without ego motion).
    """

    t: Voxels
    t1: Voxels
    grid: Grid
    xyz_t: np.ndarray
    ground_t: np.ndarray
    ground_t1: np.ndarray
    in_range_t: np.ndarray
    ego_flow_t: np.ndarray | None = None

    def arrays(self) -> dict:
        return {
            "points_t": self.t.features,
            "pillar_offsets_t": self.t.pillar_offsets,
            "pillar_cells_t": self.t.pillar_cells,
            "point_pillars_t": self.t.point_pillars,
            "points_t1": self.t1.features,
            "pillar_offsets_t1": self.t1.pillar_offsets,
            "pillar_cells_t1": self.t1.pillar_cells,
        }


def compensate(xyz: np.ndarray, ego_motion: np.ndarray) -> np.ndarray:
    """Points of frame t expressed in frame t+1 (``ego_motion``: 4x4, t+1 <- t), float32."""
    return _compensate(xyz, ego_motion)[0]


def _compensate(points, ego_motion):
    """(compensated xyz, ego flow), both float32, from float64 arithmetic on the original values.

    The ego flow is :func:`flowkit.runtime.geometry.rigid_flow` of the input as given
    (float64 input keeps its precision); each result is rounded to float32 once.
    """
    p = np.asarray(points)[:, :3]
    ego = rigid_flow(ego_motion, p, dtype=np.float64)
    comp = np.empty((len(p), 3), np.float32)
    # Rows that are non-finite or beyond float32's range come out inf/NaN here,
    # exactly as xyz32 makes them; the callers treat them as invalid (NaN rows out).
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(3):  # p + ego summed in float64, stored as float32
            np.add(p[:, j], ego[:, j], out=comp[:, j], casting="same_kind")
        return comp, ego.astype(np.float32)


def in_range(xyz: np.ndarray, grid: Grid) -> np.ndarray:
    """Mask of finite points inside the grid (NaN compares False, so it drops out)."""
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    with np.errstate(invalid="ignore"):
        return (
            (x >= grid.x_range[0]) & (x < grid.x_range[1])
            & (y >= grid.y_range[0]) & (y < grid.y_range[1])
            & (z >= grid.z_range[0]) & (z < grid.z_range[1])
        )


def voxelize(xyz: np.ndarray, grid: Grid, keep: np.ndarray | None = None) -> Voxels:
    """Voxelize the points of ``xyz`` (N, 3) that are in range and, if given, in ``keep``.

    Vectorized: one argsort by flat cell, then ``np.add.reduceat`` over the
    sorted segments for the pillar means.
    """
    xyz = xyz32(np.asarray(xyz))
    mask = in_range(xyz, grid)
    if keep is not None:
        mask &= keep
    return _voxelize_rows(xyz, grid, np.flatnonzero(mask))


def _voxelize_rows(xyz: np.ndarray, grid: Grid, idx: np.ndarray) -> Voxels:
    """Voxelize rows ``idx`` of float32 ``xyz``; they must be finite and in range."""
    n = len(idx)
    if n == 0:
        return Voxels(
            features=np.zeros((0, NUM_FEATURES), np.float32),
            pillar_offsets=np.zeros(1, np.int64),
            pillar_cells=np.zeros(0, np.int64),
            point_pillars=np.zeros(0, np.int64),
            point_index=np.zeros(0, np.int64),
        )
    # np.take along axis 0 is several times faster than fancy indexing for row gathers.
    sel = np.take(xyz, idx, axis=0)
    ix = ((sel[:, 0] - np.float32(grid.x_range[0])) * np.float32(1.0 / grid.pillar_size[0])).astype(np.int32)
    iy = ((sel[:, 1] - np.float32(grid.y_range[0])) * np.float32(1.0 / grid.pillar_size[1])).astype(np.int32)
    # Float rounding at the max edge can give nx; clamp (the point is in range by the mask).
    np.minimum(ix, grid.nx - 1, out=ix)
    np.minimum(iy, grid.ny - 1, out=iy)
    cells = iy * np.int32(grid.nx) + ix
    order = _cell_order(cells, grid.num_cells)
    cells = np.take(cells, order)
    point_index = np.take(idx, order)
    pts = np.take(sel, order, axis=0)

    starts = np.flatnonzero(np.concatenate(([True], cells[1:] != cells[:-1])))
    offsets = np.append(starts, n).astype(np.int64)
    counts = np.diff(offsets)
    pillar_cells = cells[starts].astype(np.int64)

    # Pillar means in float64: sums of many float32 coordinates near 50 m lose mm otherwise.
    means = (np.add.reduceat(pts.astype(np.float64), starts, axis=0) / counts[:, None]).astype(np.float32)
    centers = np.empty((len(starts), 3), np.float32)
    centers[:, 0] = grid.x_range[0] + (pillar_cells % grid.nx + 0.5) * grid.pillar_size[0]
    centers[:, 1] = grid.y_range[0] + (pillar_cells // grid.nx + 0.5) * grid.pillar_size[1]
    centers[:, 2] = 0.5 * (grid.z_range[0] + grid.z_range[1])

    features = np.empty((n, NUM_FEATURES), np.float32)
    features[:, 0:3] = pts
    # np.repeat over contiguous segments is cheaper than a fancy-index gather per point.
    np.subtract(pts, np.repeat(means, counts, axis=0), out=features[:, 3:6])
    np.subtract(pts, np.repeat(centers, counts, axis=0), out=features[:, 6:9])
    point_pillar = np.repeat(np.arange(len(starts), dtype=np.int64), counts)
    return Voxels(features, offsets, pillar_cells, point_pillar, point_index)


def _cell_order(cells: np.ndarray, num_cells: int) -> np.ndarray:
    """Stable argsort of non-negative int32 ``cells`` below ``num_cells``.

    numpy sorts 16-bit keys stably by radix (linear time) and wider ones by comparison,
    so the cells are sorted as two 16-bit digits, low digit first; that is about twice as
    fast as one int32 quicksort. Stable: points keep their input order inside a pillar.
    """
    order = np.argsort(cells.astype(np.uint16), kind="stable")
    if num_cells > 1 << 16:
        high = (cells >> 16).astype(np.uint16)
        order = np.take(order, np.argsort(np.take(high, order), kind="stable"))
    return order


def prepare_pair(xyz_t, xyz_t1, grid: Grid, *, ego_motion=None, remove_ground: bool = True,
                 timings: dict | None = None, parallel: bool = False) -> PairInputs:
    """Network inputs for one pair of clouds.

    ``xyz_t`` / ``xyz_t1``: (N, >=3) / (M, >=3) numeric arrays (validated by
    the caller; only x, y, z are used). ``ego_motion``: optional 4x4 rigid
    transform (t+1 <- t, already validated); without it both clouds must be in
    ``pc_t1``'s sensor frame. Pass ``xyz_t`` in its original dtype: with
    ``ego_motion`` the ego flow is computed in float64 from it. Network output
    row i belongs to input row ``result.t.point_index[i]`` of ``xyz_t``; rows
    that are ground, out of range or non-finite get no prediction.
    ``timings``, when given, receives milliseconds per stage. ``parallel``: voxelize the
    two clouds at the same time, ``pc_t`` on a helper thread
    (:mod:`flowkit.runtime.threads`); the result is the same either way.
    """
    from flowkit.runtime.ground import ground_mask  # local: ground.py is replaced independently

    clock = _Clock(timings)
    ego_flow_t = None
    if ego_motion is not None:
        xyz_t, ego_flow_t = _compensate(xyz_t, ego_motion)
    else:
        xyz_t = xyz32(np.asarray(xyz_t))
    xyz_t1 = xyz32(np.asarray(xyz_t1))
    clock.lap("compensate")
    if remove_ground:
        # Serial even with ``parallel``: the ground filter's scatter steps hold the GIL, and two
        # threads of it were no faster than one.
        ground_t = ground_in_footprint(xyz_t, grid, ground_mask)
        ground_t1 = ground_in_footprint(xyz_t1, grid, ground_mask)
    else:
        ground_t, ground_t1 = np.zeros(len(xyz_t), bool), np.zeros(len(xyz_t1), bool)
    clock.lap("ground")
    in_range_t = in_range(xyz_t, grid)
    rows_t = np.flatnonzero(in_range_t & ~ground_t)
    rows_t1 = np.flatnonzero(in_range(xyz_t1, grid) & ~ground_t1)
    vox_t, vox_t1 = both(lambda: _voxelize_rows(xyz_t, grid, rows_t),
                         lambda: _voxelize_rows(xyz_t1, grid, rows_t1), parallel)
    clock.lap("voxelize")
    return PairInputs(vox_t, vox_t1, grid, xyz_t, ground_t, ground_t1, in_range_t, ego_flow_t)


def ground_in_footprint(xyz, grid: Grid, ground_mask) -> np.ndarray:
    """Ground mask computed on the rows inside the grid's x, y footprint only; False elsewhere.

    The per-cloud ground step of :func:`prepare_pair` (each cloud is classified
    on its own), so a caller that keeps one frame's mask for two pairs, such
    as :class:`flowkit.runtime.stream.FlowStream`, gets exactly the same rows.
    ``ground_mask`` is the classifier, :func:`flowkit.runtime.ground.ground_mask`.

    Points outside the footprint never reach the network, so classifying them
    is wasted work (about half the ground time on a real AV2 sweep). z is not
    cropped: the filter needs the points below and above the grid's z range.
    """
    x, y = xyz[:, 0], xyz[:, 1]
    with np.errstate(invalid="ignore"):
        foot = (x >= grid.x_range[0]) & (x < grid.x_range[1]) & (y >= grid.y_range[0]) & (y < grid.y_range[1])
    if foot.all():
        return ground_mask(xyz)
    out = np.zeros(len(xyz), bool)
    if foot.any():
        out[foot] = ground_mask(np.take(xyz, np.flatnonzero(foot), axis=0))
    return out


class _Clock:
    """Adds elapsed milliseconds per named stage to a dict (no-op without one)."""

    def __init__(self, timings):
        self.timings = timings
        self.t0 = time.perf_counter()

    def lap(self, name):
        if self.timings is not None:
            t = time.perf_counter()
            self.timings[name] = self.timings.get(name, 0.0) + 1e3 * (t - self.t0)
            self.t0 = t


def collate(pairs: list) -> dict:
    """Stack several pairs into one batch of network inputs (numpy).

    Points and pillars are concatenated; cells of pair b are shifted by
    ``b * grid.num_cells``, CSR offsets by the points before it and point
    pillar indices by the pillars before it, so the network can scatter every
    pair into its own BEV canvas. Call the model
    with ``batch_size=len(pairs)``. Output rows follow the concatenated
    ``t.point_index`` of the pairs, in order.
    """
    if not pairs:
        raise ValueError("collate needs at least one pair")
    grid = pairs[0].grid
    out = {name: [] for name in INPUT_NAMES}
    base = {"t": 0, "t1": 0}
    pillar_base = 0
    for b, pair in enumerate(pairs):
        if pair.grid != grid:
            raise ValueError("all pairs in a batch must share one grid")
        shift = b * grid.num_cells
        for key, vox in (("t", pair.t), ("t1", pair.t1)):
            offsets = vox.pillar_offsets + base[key]
            # Drop the leading 0 of every pair but the first: offsets stay one CSR array.
            out[f"pillar_offsets_{key}"].append(offsets if b == 0 else offsets[1:])
            out[f"points_{key}"].append(vox.features)
            out[f"pillar_cells_{key}"].append(vox.pillar_cells + shift)
            base[key] += vox.num_points
        out["point_pillars_t"].append(pair.t.point_pillars + pillar_base)
        pillar_base += pair.t.num_pillars
    return {name: np.concatenate(parts) for name, parts in out.items()}
