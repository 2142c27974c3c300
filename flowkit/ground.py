"""Map-free ground removal (numpy only).

Method: a progressive morphological filter (Zhang et al., 2003) on a BEV
raster of the lowest point per cell. Opening the raster with windows that grow
past the size of the largest object removes objects (cars, buses, walls) while
following the terrain; a height threshold that grows with the window lets the
filter follow slopes. A point is ground when it lies within ``max_height`` of
the estimated ground surface at its cell.

Why this method: it needs no sensor model (works for any lidar or depth
camera whose z axis points up), no training, and runs in a few milliseconds
with separable min/max filters on a coarse raster.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GroundConfig:
    cell: float = 1.0            # raster cell size, m
    windows: tuple = (3, 5, 9, 17)  # opening window sizes, cells (largest > biggest object)
    slope: float = 0.15          # terrain slope the filter tolerates (rise over run)
    base_threshold: float = 0.3  # object height threshold at the smallest window, m
    max_threshold: float = 2.5   # threshold cap, m
    max_height: float = 0.3      # a point this close above the surface is ground, m


def _min_filter(a: np.ndarray, w: int) -> np.ndarray:
    """Separable square min filter with window w (odd) and +inf padding."""
    r = w // 2
    for axis in (0, 1):
        pad = [(0, 0), (0, 0)]
        pad[axis] = (r, r)
        p = np.pad(a, pad, constant_values=np.inf)
        win = np.lib.stride_tricks.sliding_window_view(p, w, axis=axis)
        a = win.min(axis=-1)
    return a


def _max_filter(a: np.ndarray, w: int) -> np.ndarray:
    return -_min_filter(-a, w)


def ground_surface(xyz: np.ndarray, cfg: GroundConfig = GroundConfig()):
    """Estimate the ground height per raster cell.

    Returns ``(surface, cell_index)``: a 2D array of ground heights and the flat
    raster index of each input point (``-1`` for non-finite points).
    """
    n = len(xyz)
    finite = np.isfinite(xyz).all(axis=1)
    cell_index = np.full(n, -1, dtype=np.int64)
    if not finite.any():
        return np.zeros((1, 1), dtype=np.float64), cell_index
    pts = xyz[finite]
    ij = np.floor(pts[:, :2] / cfg.cell).astype(np.int64)
    lo = ij.min(axis=0)
    ij -= lo
    shape = tuple(ij.max(axis=0) + 1)
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    cell_index[finite] = flat

    zmin = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(zmin, flat, pts[:, 2].astype(np.float64))
    zmin = zmin.reshape(shape)
    occupied = np.isfinite(zmin)

    # Progressive opening. Cells whose lowest point rises more than the
    # threshold above the opened surface are object cells; the surface that is
    # kept for them is the opened one.
    surface = zmin.copy()
    is_object = np.zeros(shape, dtype=bool)
    prev_w = 1
    for w in cfg.windows:
        eroded = _min_filter(surface, w)
        eroded[~np.isfinite(eroded)] = -np.inf
        opened = _max_filter(eroded, w)
        thr = min(cfg.base_threshold + cfg.slope * (w - prev_w) * cfg.cell, cfg.max_threshold)
        rising = occupied & np.isfinite(opened) & (surface - opened > thr)
        is_object |= rising
        surface = np.where(rising, opened, surface)
        prev_w = w
    return surface, cell_index


def ground_mask(xyz: np.ndarray, cfg: GroundConfig = GroundConfig()) -> np.ndarray:
    """Boolean mask, True for ground points. Non-finite rows are never ground.

    ``xyz`` is (N, 3) in a frame whose z axis points up (the usual lidar/ego
    frame). The filter is local, so slopes and undulating roads are handled.
    """
    xyz = np.asarray(xyz)
    mask = np.zeros(len(xyz), dtype=bool)
    if len(xyz) == 0:
        return mask
    surface, cell_index = ground_surface(xyz, cfg)
    ok = cell_index >= 0
    h = surface.reshape(-1)[cell_index[ok]]
    mask[ok] = xyz[ok, 2] - h <= cfg.max_height
    return mask
