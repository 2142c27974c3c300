"""Plots for scene flow results (matplotlib, the ``flowkit[viz]`` extra).

- :func:`bev_flow_png`: bird's-eye view of a cloud, each point coloured by its
  flow direction (hue) and speed (brightness), static points grey, arrows on a
  sample of moving points, a colour wheel as legend.
- :func:`residual_heatmaps_png`: ZeroFlow's endpoint-residual plots. For each
  moving point the BEV residual ``pred - gt`` is rotated so the ground-truth
  vector points up (+y); the 2D histogram of those residuals (linear and log
  colour scales) shows whether a method lags (mass below the centre), lurches
  ahead (above) or drifts sideways.
- :func:`class_bar_chart_png`: per-meta-class Dynamic Normalized EPE of
  several methods side by side, with the zero-flow level (1.0) marked.

matplotlib is imported only when a plot is made, with the Agg canvas (no
display needed and no global pyplot state). Files are written atomically.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

import numpy as np

from flowkit.eval.metrics import DYNAMIC_META_CLASSES, DYNAMIC_THRESHOLD_MPS
from flowkit.fileutil import atomic_write
from flowkit.runtime.geometry import as_points, describe

MOVING_THRESHOLD_M = DYNAMIC_THRESHOLD_MPS / 10.0  # m/frame at 10 Hz: the Threeway EPE split
DYNAMIC_CLASSES = DYNAMIC_META_CLASSES


def _figure(width: float, height: float):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError("plots need matplotlib: pip install 'flowkit[viz]'") from exc
    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> Path:
    # The temporary name ends in .tmp, so the format must be given, not guessed from it.
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", bbox_inches="tight"))


def flow_colors(flow_xy: np.ndarray, max_speed: float, moving_threshold: float = MOVING_THRESHOLD_M) -> np.ndarray:
    """RGB (N, 3): hue = BEV direction, value = speed / max_speed; slower than the threshold: grey."""
    from matplotlib.colors import hsv_to_rgb

    speed = np.linalg.norm(flow_xy, axis=1)
    hue = (np.arctan2(flow_xy[:, 1], flow_xy[:, 0]) / (2 * np.pi)) % 1.0
    value = 0.35 + 0.65 * np.clip(speed / max(max_speed, 1e-9), 0, 1)
    moving = speed > moving_threshold
    hsv = np.stack([hue, np.where(moving, 1.0, 0.0), np.where(moving, value, 0.55)], axis=1)
    return hsv_to_rgb(hsv)


def _color_wheel(ax):
    from matplotlib.colors import hsv_to_rgb

    n = 128
    y, x = np.mgrid[-1:1:n * 1j, -1:1:n * 1j]
    r = np.hypot(x, y)
    hsv = np.stack([(np.arctan2(y, x) / (2 * np.pi)) % 1.0, np.ones_like(r), 0.35 + 0.65 * np.clip(r, 0, 1)], -1)
    rgba = np.concatenate([hsv_to_rgb(hsv), (r <= 1)[..., None].astype(float)], -1)
    ax.imshow(rgba, origin="lower", extent=(-1, 1, -1, 1))
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_frame_on(False)
    ax.set_title("direction\n(brighter = faster)", fontsize=7)


def bev_flow_png(path, points, flow, *, ego_motion=None, extent_m: float | None = 40.0,
                 moving_threshold: float = MOVING_THRESHOLD_M, max_arrows: int = 200, arrow_scale: float = 3.0,
                 title: str | None = None, seed: int = 0) -> Path:
    """BEV picture of ``flow`` on ``points`` (x forward, y left).

    ``flow`` should be motion-compensated; pass ``ego_motion`` (4x4, frame t+1
    <- frame t) to have an AV2-convention flow compensated first. Points with
    |x| or |y| beyond ``extent_m`` are not drawn (None: draw everything).
    """
    pts = as_points(points, "points")
    fl = as_points(flow, "flow")
    if fl.shape != (len(pts), 3):
        raise ValueError(f"flow must have shape ({len(pts)}, 3) to match points, got {describe(fl)}")
    xyz = pts[:, :3].astype(np.float64)
    f = fl.astype(np.float64)
    if ego_motion is not None:
        from flowkit.eval.evaluation import compensate
        from flowkit.runtime.geometry import as_rigid
        f = compensate(f, xyz, as_rigid(ego_motion, "ego_motion"))
    ok = np.isfinite(xyz).all(1) & np.isfinite(f).all(1)
    if extent_m is not None:
        ok &= (np.abs(xyz[:, :2]) <= extent_m).all(1)
    xyz, f = xyz[ok], f[ok]
    speed = np.linalg.norm(f[:, :2], axis=1)
    moving = speed > moving_threshold
    max_speed = float(np.percentile(speed[moving], 99)) if moving.any() else 1.0

    fig = _figure(8.5, 8)
    ax = fig.add_axes([0.08, 0.07, 0.78, 0.86])
    order = np.argsort(moving, kind="stable")  # movers drawn on top
    ax.scatter(xyz[order, 0], xyz[order, 1], c=flow_colors(f[order, :2], max_speed, moving_threshold),
               s=np.where(moving[order], 2.0, 0.6), linewidths=0, rasterized=True)
    idx = np.flatnonzero(moving)
    # One arrow per 1.5 m cell keeps arrows from hiding the colours of dense movers.
    cell = np.floor(xyz[idx, :2] / 1.5).astype(np.int64)
    idx = idx[np.unique(cell, axis=0, return_index=True)[1]] if len(idx) else idx
    if len(idx) > max_arrows:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_arrows, replace=False))
    if len(idx):
        # Arrows are drawn 1:1 in metres, times arrow_scale (per-frame motion is short).
        ax.quiver(xyz[idx, 0], xyz[idx, 1], f[idx, 0] * arrow_scale, f[idx, 1] * arrow_scale, angles="xy",
                  scale_units="xy", scale=1, width=0.0018, color="black", alpha=0.6)
    ax.set_aspect("equal")
    if extent_m is not None:
        ax.set_xlim(-extent_m, extent_m)
        ax.set_ylim(-extent_m, extent_m)
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.set_title(title or "Scene flow, bird's-eye view")
    ax.text(0.01, 0.01, f"{int(moving.sum())} moving points (> {moving_threshold:g} m/frame), grey = static; "
            f"arrows x{arrow_scale:g}, {len(idx)} shown; full brightness = {max_speed:.2f} m/frame",
            transform=ax.transAxes, fontsize=7, va="bottom", bbox=dict(fc="white", alpha=0.8, lw=0))
    _color_wheel(fig.add_axes([0.87, 0.75, 0.12, 0.12]))
    return _save(fig, path)


def rotated_residuals(pred, gt, moving_threshold: float = MOVING_THRESHOLD_M) -> np.ndarray:
    """BEV residuals ``pred - gt`` of moving points, rotated so each gt vector points to +y.

    Returns (K, 2): column 0 across the true motion (+ = to its right), column 1
    along it (+ = too far). Rows with non-finite values are dropped. Flows
    should be motion-compensated.
    """
    p = as_points(pred, "pred").astype(np.float64)[:, :2]
    g = as_points(gt, "gt").astype(np.float64)[:, :2]
    if p.shape != g.shape:
        raise ValueError(f"pred and gt must have the same number of rows, got {len(p)} and {len(g)}")
    speed = np.linalg.norm(g, axis=1)
    keep = (speed > moving_threshold) & np.isfinite(p).all(1) & np.isfinite(g).all(1)
    r = p[keep] - g[keep]
    u = g[keep] / speed[keep, None]  # unit gt direction: it becomes (0, 1)
    along = r[:, 0] * u[:, 0] + r[:, 1] * u[:, 1]
    across = r[:, 0] * u[:, 1] - r[:, 1] * u[:, 0]  # right of the motion direction is +x
    return np.stack([across, along], axis=1)


def residual_heatmaps_png(path, residuals, *, extent_m: float | None = None, bins: int = 121,
                          title: str | None = None) -> Path:
    """Linear and log 2D histograms of rotated residuals (see :func:`rotated_residuals`).

    ``residuals`` is (K, 2), or a ``(pred, gt)`` tuple to rotate here.
    ``extent_m`` is the half-width of the plot (None: covers 99% of the
    residuals, at least 0.25 m); residuals beyond it are clipped onto the
    border bins. Empty bins are white.
    """
    from matplotlib.colors import LogNorm

    if isinstance(residuals, tuple):
        residuals = rotated_residuals(*residuals)
    res = np.asarray(residuals, dtype=np.float64)
    if res.ndim != 2 or res.shape[1] != 2:
        raise ValueError(f"residuals must have shape (K, 2), got {describe(res)}")
    if extent_m is None:
        mags = np.abs(res[np.isfinite(res).all(1)])
        extent_m = max(0.25, 1.1 * float(np.percentile(mags, 99))) if len(mags) else 1.0
    clipped = np.clip(res, -extent_m, extent_m)
    hist, xe, ye = np.histogram2d(clipped[:, 0], clipped[:, 1], bins=bins,
                                  range=[[-extent_m, extent_m], [-extent_m, extent_m]])
    fig = _figure(13.5, 5.6)
    fig.subplots_adjust(wspace=0.55)  # room for the left colourbar's label
    for k, (scale, norm) in enumerate((("linear", None), ("log", LogNorm(vmin=1, vmax=max(hist.max(), 1))))):
        ax = fig.add_subplot(1, 2, k + 1)
        shown = np.where(hist.T > 0, hist.T, np.nan)
        im = ax.imshow(shown, origin="lower", extent=(xe[0], xe[-1], ye[0], ye[-1]), cmap="viridis", norm=norm,
                       interpolation="nearest", vmin=None if norm else 0)
        ax.axhline(0, color="grey", lw=0.6, alpha=0.7)
        ax.axvline(0, color="grey", lw=0.6, alpha=0.7)
        ax.set_xlabel("residual across the true motion (m/frame, + = right)")
        ax.set_ylabel("residual along the true motion (m/frame, + = too far)")
        ax.set_title(f"{scale} colour scale")
        fig.colorbar(im, ax=ax, label="moving points per bin", shrink=0.85)
    fig.suptitle((title or "Endpoint residuals of moving points") +
                 f"\n{len(res)} points; true motion points up; a zero-flow prediction lands at (0, -speed)",
                 fontsize=10, y=0.98)
    return _save(fig, path)


def class_bar_chart_png(path, results: Mapping, *, classes=DYNAMIC_CLASSES, title: str | None = None) -> Path:
    """Grouped bars of Dynamic Normalized EPE per meta-class, one colour per method.

    ``results`` maps a method name to a :class:`flowkit.eval.metrics.BucketedResult`
    or a :class:`flowkit.eval.evaluation.EvalReport`. Classes a method has no
    moving points of are marked "n/a" instead of drawn as zero.
    """
    if not results:
        raise ValueError("results is empty: give {method name: result}")
    per = {}
    for name, r in results.items():
        r = getattr(r, "bucketed", r)
        per[name] = [r.per_class.get(c, (math.nan, math.nan))[1] for c in classes] + [r.mean_dynamic_norm_epe]
    labels = list(classes) + ["mean"]
    n = len(per)
    width = 0.8 / n
    fig = _figure(max(7, 1.6 * len(labels) + 0.5 * n), 4.8)
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(len(labels))
    finite_max = max([v for vals in per.values() for v in vals if math.isfinite(v)] + [1.0])
    for k, (name, vals) in enumerate(per.items()):
        pos = x - 0.4 + width * (k + 0.5)
        v = np.array(vals, dtype=float)
        bars = ax.bar(pos, np.nan_to_num(v, nan=0.0), width * 0.92, label=name)
        for xi, vi in zip(pos, v):
            ax.text(xi, (vi if math.isfinite(vi) else 0) + 0.01 * finite_max, "n/a" if not math.isfinite(vi) else f"{vi:.2f}",
                    ha="center", va="bottom", fontsize=7, rotation=90 if n > 3 else 0)
        del bars
    ax.axhline(1.0, color="grey", ls="--", lw=1, label="zero flow (1.0)")
    ax.set_xticks(x)
    ax.set_xticklabels(labels)
    ax.set_ylim(0, finite_max * 1.18)
    ax.set_ylabel("Dynamic Normalized EPE (lower is better)")
    ax.set_title(title or "Dynamic Normalized EPE per class")
    ax.legend(fontsize=8, loc="lower left", bbox_to_anchor=(0, 1.08), ncol=min(n + 1, 6), frameon=False)
    return _save(fig, path)
