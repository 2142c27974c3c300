"""Map-free ground removal (numpy only; it runs inside every ``predict``).

Method, on a bird's-eye-view raster of ``cell``-sized columns:

1. Per column, the *bottom layer* is the set of points within ``layer`` of
   the column's lowest point. A column is a ground candidate only when that
   layer is thin (z standard deviation <= ``flat_std``) and few of the
   column's points stand on it (fraction of points between ``layer`` and
   ``stack_height`` above the lowest point <= ``max_stack``). This rejects
   walls, car sides, trunks and vegetation, whose lowest points are the
   bottom of a vertical surface rather than a horizontal one.
2. A candidate must also be locally low: its layer height may rise at most
   ``rise + slope * reach_distance`` above the lowest surface seen within
   ``reach`` cells of a 2x coarser raster. This rejects flat tops of objects
   (car hoods and roofs, shelter roofs) wherever anything lower was seen
   around them. Coarse cells more than ``pit_depth`` below the median of
   their neighbours (multipath returns under the road) do not count as the
   lowest surface seen.
3. Accepted columns must belong to a connected surface (neighbours differ
   by at most ``step``) of at least ``min_area`` coarse cells. The bottom
   ring of an isolated object, which is the lowest thing left in a cloud
   whose ground was removed, is flat and low but small.
4. Columns that are not accepted (mixed columns where an object stands on
   the road, or empty ones) take the mean height of accepted neighbours
   within ``fill`` cells; columns with no accepted neighbour have no ground.
5. A point is ground when it lies at most ``max_height`` above its column's
   ground height (``max_height_borrowed`` in borrowing columns, which hold an
   object standing on the road).

Why not a plain lowest-point or morphological filter: on clouds whose ground
was already removed (common in published scene-flow data, such as both real
Argoverse 2 pairs used in this project), the lowest point of every column is
the bottom of an object, so such filters label the lower 0.3 m of every car
and wall as ground and the model then gives those points no object motion.
Requiring an observed horizontal surface makes the filter remove (almost)
nothing from such clouds while still removing a raw sweep's road.

The z axis must point up; the ground need not be at z = 0 (any sensor height
works) and may slope gently. The defaults suit street scenes; for small ones
(a depth camera over a table) use ``GroundConfig().scaled(0.1)``. Non-finite rows and points farther than
``max_range`` (in x or y) from the origin are never ground.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from flowkit.runtime.geometry import as_points


@dataclass(frozen=True)
class GroundConfig:
    cell: float = 1.0          # raster column size, m
    layer: float = 0.25        # thickness of a column's bottom layer, m
    flat_std: float = 0.05     # max z standard deviation of a ground column's bottom layer, m
    stack_height: float = 2.0  # points up to this height above the bottom count as standing on it, m
    max_stack: float = 0.15    # max fraction of a ground column's points standing on the bottom layer
    reach: int = 3             # half window of the lowness test, in coarse (2 * cell) columns
    rise: float = 0.25         # a ground column may be this much above the local low surface, m ...
    slope: float = 0.1         # ... plus this rise per metre of reach (terrain grade)
    step: float = 0.5          # max height step between neighbouring coarse cells of one ground surface, m
    pit_depth: float = 0.5     # a coarse cell this far below its neighbours' median is a multipath pit, m (0: off)
    link: int = 2              # coarse cells this far apart still join one surface (bridges ring gaps)
    min_area: int = 12         # a ground surface must span this many coarse (2 * cell)^2 cells
    fill: int = 1              # columns up to this many cells from accepted ground borrow its height
    max_height: float = 0.2    # a point this close above its column's ground height is ground, m
    max_height_borrowed: float = 0.1  # the same in columns that borrow a neighbour's height, m
    max_range: float = 300.0   # points beyond this |x| or |y| (m) are never ground; bounds the raster

    def scaled(self, factor: float) -> "GroundConfig":
        """The same filter for a scene ``factor`` times the size of a street.

        All lengths shrink together (cells, layer, heights, steps, range), so the
        counts and ratios keep their meaning; e.g. ``scaled(0.1)`` for a depth
        camera over a table, where the default 1 m cells would see one cell.
        """
        if not factor > 0:
            raise ValueError(f"factor must be > 0, got {factor!r}")
        lengths = ("cell", "layer", "flat_std", "stack_height", "rise", "step", "pit_depth", "max_height",
                   "max_height_borrowed", "max_range")
        return replace(self, **{name: getattr(self, name) * factor for name in lengths})


_MAX_CELLS = 16_000_000  # 600 x 600 m at 0.15 m cells; the default 1 m cells need 0.36 M at most


def _shift_min(a: np.ndarray, r: int, axis: int) -> np.ndarray:
    """Running minimum over a window of 2r+1 along one axis (+inf outside)."""
    out = a.copy()
    n = a.shape[axis]
    for k in range(1, min(r, n - 1) + 1):
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(0, n - k), slice(k, n)
        np.minimum(out[tuple(lo)], a[tuple(hi)], out=out[tuple(lo)])
        np.minimum(out[tuple(hi)], a[tuple(lo)], out=out[tuple(hi)])
    return out


def _erode(a: np.ndarray, r: int) -> np.ndarray:
    return _shift_min(_shift_min(a, r, 0), r, 1)


def _fill_pits(low: np.ndarray, depth: float) -> np.ndarray:
    """``low`` with each cell that lies more than ``depth`` below the median of its seen 8
    neighbours raised to that median.

    Why: multipath returns (a beam reflected off a car or a window) land as short arcs well below
    the road. Left in, one such arc is the "lowest surface seen" for every column within the
    lowness window, which then rejects a whole block of true road. A real low surface (the road
    beside a car's hood, the foot of a slope) has neighbours at its own height, so it stays.
    """
    Hc, Wc = low.shape
    pad = np.pad(low, 1, constant_values=np.inf).reshape(-1)
    rows, cols = np.nonzero(np.isfinite(low))  # only seen cells: the raster is mostly empty
    centre = (rows + 1) * (Wc + 2) + cols + 1
    steps = np.array([di * (Wc + 2) + dj for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj])
    nb = pad[centre[:, None] + steps]
    seen = np.isfinite(nb)
    here = low[rows, cols]
    # The median only where some neighbour is that much higher: few cells, and cheap to find.
    top = np.where(seen, nb, -np.inf).max(axis=1)
    maybe = np.flatnonzero((here < top - depth) & (seen.sum(axis=1) >= 3))
    out = low.copy()
    if len(maybe):
        # np.nanmedian along rows of 8 is slow (a Python-level path per row); sorting puts the
        # unseen (+inf) neighbours last, so the median of the n seen ones is the mean of the
        # middle pair of the first n, exactly as np.nanmedian computes it.
        s = np.sort(nb[maybe], axis=1)
        n = seen[maybe].sum(axis=1)
        at = np.arange(len(maybe))
        med = (s[at, (n - 1) // 2] + s[at, n // 2]) / 2
        pit = here[maybe] < med - depth
        out[rows[maybe[pit]], cols[maybe[pit]]] = med[pit]
    return out


def _components(ok: np.ndarray, h: np.ndarray, step: float, radius: int = 1) -> np.ndarray:
    """Connected-component labels of the True cells of a 2D mask.

    Cells up to ``radius`` cells apart (Chebyshev distance; 1 = 8-connected)
    join when their heights ``h`` differ by at most ``step``.
    Returns one label per cell (-1 where ``ok`` is False). Labels are found by
    min-label hooking with pointer jumping, which needs a few dozen vectorized
    rounds at most instead of one round per cell of component diameter.
    """
    Hc, Wc = ok.shape
    ids = np.flatnonzero(ok.reshape(-1))
    lab = np.full(Hc * Wc, -1, dtype=np.int64)
    if len(ids) == 0:
        return lab
    lab[ids] = ids
    hf = h.reshape(-1)
    a_list, b_list = [], []
    r, c = np.divmod(ids, Wc)
    # Each undirected neighbour pair once: the half of the window "after" a cell.
    offsets = [(0, dc) for dc in range(1, radius + 1)]
    offsets += [(dr, dc) for dr in range(1, radius + 1) for dc in range(-radius, radius + 1)]
    for dr, dc in offsets:
        rr, cc = r + dr, c + dc
        inside = (rr < Hc) & (cc >= 0) & (cc < Wc)
        a = ids[inside]
        b = rr[inside] * Wc + cc[inside]
        keep = ok.reshape(-1)[b] & (np.abs(hf[a] - hf[b]) <= step)
        a_list.append(a[keep])
        b_list.append(b[keep])
    a = np.concatenate(a_list)
    b = np.concatenate(b_list)
    for _ in range(200):
        la, lb = lab[a], lab[b]
        m = np.minimum(la, lb)
        before = lab[ids].copy()
        np.minimum.at(lab, la, m)  # hook each root onto the smaller label
        np.minimum.at(lab, lb, m)
        while True:  # pointer jumping: point every cell at its root
            nxt = lab[lab[ids]]
            if np.array_equal(nxt, lab[ids]):
                break
            lab[ids] = nxt
        if np.array_equal(before, lab[ids]):
            break
    return lab


def ground_height(xyz: np.ndarray, cfg: GroundConfig = GroundConfig()):
    """Ground height per point's column (NaN where no ground was found).

    Returns ``(height, accepted)``: ``height`` (N,) float64 and ``accepted``
    (N,) bool, True where the point's own column was accepted as ground (as
    opposed to borrowing its height from neighbours).
    """
    n = len(xyz)
    height = np.full(n, np.nan)
    accepted_pt = np.zeros(n, dtype=bool)
    x, y = xyz[:, 0], xyz[:, 1]
    z = np.asarray(xyz[:, 2], dtype=np.float64)
    # Column-wise tests: much faster than .all(axis=1) on (N, 3); NaN and inf fail them.
    use = (np.abs(x) <= cfg.max_range) & (np.abs(y) <= cfg.max_range) & np.isfinite(z)
    idx = None
    if not use.all():
        idx = np.flatnonzero(use)
        if len(idx) == 0:
            return height, accepted_pt
        x, y, z = x[idx], y[idx], z[idx]

    # Raster with an even number of cells per side so the 2x coarse raster tiles it.
    i = np.floor(x * (1.0 / cfg.cell)).astype(np.int64)
    j = np.floor(y * (1.0 / cfg.cell)).astype(np.int64)
    i -= i.min()
    j -= j.min()
    H = int(i.max()) + 1
    W = int(j.max()) + 1
    H, W = H + H % 2, W + W % 2
    if H * W > _MAX_CELLS:  # dense rasters below; refuse instead of exhausting memory
        raise ValueError(f"ground raster of {H} x {W} cells of {cfg.cell} m is too large "
                         f"(limit {_MAX_CELLS}); use a larger GroundConfig.cell or a smaller max_range")
    flat = i * W + j
    count_grid = np.bincount(flat, minlength=H * W)
    occ = np.flatnonzero(count_grid)  # occupied columns; all statistics live on these
    pos = np.zeros(H * W, dtype=np.int64)
    pos[occ] = np.arange(len(occ))
    k = pos[flat]  # compact column index of each point
    m = len(occ)
    count = count_grid[occ]

    zmin = np.full(m, np.inf)
    np.minimum.at(zmin, k, z)
    dz = z - zmin[k]
    in_layer = dz <= cfg.layer
    kl, dl = k[in_layer], dz[in_layer]
    lc = np.bincount(kl, minlength=m)
    lmean = np.bincount(kl, weights=dl, minlength=m) / lc  # relative to zmin: no precision loss
    lstd = np.sqrt(np.maximum(np.bincount(kl, weights=dl * dl, minlength=m) / lc - lmean ** 2, 0.0))
    sc = np.bincount(k[dz <= cfg.stack_height], minlength=m) - lc  # points standing on the layer
    lheight = zmin + lmean
    cand = (lstd <= cfg.flat_std) & (sc <= cfg.max_stack * count)

    # Lowness: no ground column may stand clearly above the lowest surface seen
    # within ``reach`` coarse cells. Only columns with >= 2 points in their
    # bottom layer count as "seen", so single low outliers (multipath) do not
    # drag the reference down. A plain minimum, not an opening: an object
    # next to the sensor plus its occlusion shadow can be wider than any
    # opening window, and its flat hood would survive an opening.
    Hc, Wc = H // 2, W // 2
    ci, cj = np.divmod(occ, W)
    ccell = (ci // 2) * Wc + cj // 2  # coarse cell of each occupied column
    ncoarse = Hc * Wc
    coarse = np.full(ncoarse, np.inf)
    seen = lc >= 2
    np.minimum.at(coarse, ccell[seen], zmin[seen])
    r = max(int(cfg.reach), 1)
    coarse = coarse.reshape(Hc, Wc)
    if cfg.pit_depth > 0:
        coarse = _fill_pits(coarse, cfg.pit_depth)
    low = _erode(coarse, r).reshape(-1)
    allowed = cfg.rise + cfg.slope * (r + 0.5) * 2 * cfg.cell
    cand &= ~(lheight - low[ccell] > allowed)  # inf low (nothing seen): keep

    # Support: true ground forms wide connected surfaces; the bottom ring of an
    # isolated object (what a ground-removed cloud leaves lowest) does not.
    cc = ccell[cand]
    n_acc = np.bincount(cc, minlength=ncoarse)
    h_coarse = np.bincount(cc, weights=lheight[cand], minlength=ncoarse) / np.maximum(n_acc, 1)
    lab = _components((n_acc > 0).reshape(Hc, Wc), h_coarse, cfg.step, cfg.link)
    labelled = lab >= 0
    size = np.bincount(lab[labelled], minlength=ncoarse)
    big = np.zeros(ncoarse, dtype=bool)
    big[labelled] = size[lab[labelled]] >= cfg.min_area
    accepted_occ = cand & big[ccell]

    # Ground height per column: own layer where accepted, neighbours' mean where
    # not (gathered for the occupied columns only, the raster can be large).
    acc_grid = np.zeros(H * W, dtype=bool)
    acc_grid[occ[accepted_occ]] = True
    g_grid = np.zeros(H * W)
    g_grid[occ[accepted_occ]] = lheight[accepted_occ]
    ground = np.where(accepted_occ, lheight, np.nan)
    todo = np.flatnonzero(~accepted_occ)
    if cfg.fill > 0 and len(todo):
        ti, tj = ci[todo], cj[todo]
        gs = np.zeros(len(todo))
        gc = np.zeros(len(todo))
        for di in range(-cfg.fill, cfg.fill + 1):
            for dj in range(-cfg.fill, cfg.fill + 1):
                ni, nj = ti + di, tj + dj
                inside = (ni >= 0) & (ni < H) & (nj >= 0) & (nj < W)
                nb = np.where(inside, ni * W + nj, 0)
                hit = inside & acc_grid[nb]
                gs += np.where(hit, g_grid[nb], 0.0)
                gc += hit
        with np.errstate(invalid="ignore", divide="ignore"):
            ground[todo] = np.where(gc > 0, gs / gc, np.nan)

    if idx is None:
        return ground[k], accepted_occ[k]
    height[idx] = ground[k]
    accepted_pt[idx] = accepted_occ[k]
    return height, accepted_pt


def ground_mask(xyz: np.ndarray, cfg: GroundConfig = GroundConfig()) -> np.ndarray:
    """Boolean mask, True for ground points.

    ``xyz`` is (N, >=3) with z up. Non-finite rows are never ground. Clouds
    whose ground was already removed come back (almost) all False.
    """
    xyz = as_points(xyz, "xyz")
    if len(xyz) == 0:
        return np.zeros(0, dtype=bool)
    return mask_from_height(xyz[:, 2], *ground_height(xyz, cfg), cfg)


def mask_from_height(z: np.ndarray, height: np.ndarray, own: np.ndarray, cfg: GroundConfig = GroundConfig()) -> np.ndarray:
    """:func:`ground_mask` from :func:`ground_height`'s ``(height, own)`` of the points with heights ``z``."""
    # Borrowing columns hold an object standing on the road (that is why they
    # were rejected), so only points very close to the road height are ground.
    limit = np.where(own, cfg.max_height, cfg.max_height_borrowed)
    with np.errstate(invalid="ignore"):
        return np.asarray(z, dtype=np.float64) - height <= limit
