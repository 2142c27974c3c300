"""Plots: residual rotation math, PNGs that decode and are not blank, bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flowkit.eval import metrics as M
from flowkit.eval import viz

pytest.importorskip("matplotlib")


def _read_png(path):
    from matplotlib.image import imread

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(path)
    assert img.shape[0] > 300 and img.shape[1] > 400
    assert img[..., :3].std() > 0.05  # not a blank canvas
    return img


def test_rotated_residuals_put_the_true_motion_up():
    gt = np.array([[1.0, 0, 0], [0, 2.0, 0], [-0.5, 0, 0], [0.01, 0, 0]])
    pred = np.array([[1.0, 1.0, 0], [0, 0, 0], [-0.5, -0.2, 0], [5, 5, 5]])
    r = viz.rotated_residuals(pred, gt)
    assert r.shape == (3, 2)  # the last point is slower than 0.05 m/frame
    np.testing.assert_allclose(r[0], [-1.0, 0.0], atol=1e-12)   # left of the motion: negative x
    np.testing.assert_allclose(r[1], [0.0, -2.0], atol=1e-12)   # zero flow: (0, -speed)
    np.testing.assert_allclose(r[2], [-0.2, 0.0], atol=1e-12)   # moving -x: a -y residual is on its left
    with pytest.raises(ValueError, match="same number of rows"):
        viz.rotated_residuals(np.zeros((2, 3)), np.zeros((3, 3)))


def test_residual_heatmaps_png(tmp_path):
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(2000, 3))
    pred = gt * 0.7 + rng.normal(scale=0.05, size=gt.shape)
    out = viz.residual_heatmaps_png(tmp_path / "res.png", (pred, gt), title="test")
    _read_png(out)
    empty = viz.residual_heatmaps_png(tmp_path / "empty.png", np.zeros((0, 2)))
    assert empty.exists()
    with pytest.raises(ValueError, match=r"\(K, 2\)"):
        viz.residual_heatmaps_png(tmp_path / "bad.png", np.zeros((3, 3)))


def test_bev_flow_png(tmp_path):
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(-30, 30, (3000, 2)), rng.uniform(0, 2, 3000)]
    flow = np.zeros_like(pts)
    flow[:300] = [1.0, 0.3, 0.0]
    flow[300:400] = [-0.2, 0.1, 0.0]
    pts[5] = np.nan  # non-finite rows are skipped, not drawn at the origin
    out = viz.bev_flow_png(tmp_path / "sub" / "bev.png", pts, flow, title="bev")
    img = _read_png(out)
    # Coloured (saturated) pixels exist: movers are drawn in colour, static points grey.
    rgb = img[..., :3]
    assert ((rgb.max(-1) - rgb.min(-1)) > 0.5).sum() > 100
    with pytest.raises(ValueError, match="flow must have shape"):
        viz.bev_flow_png(tmp_path / "x.png", pts, flow[:10])


def test_class_bar_chart_png(tmp_path):
    a = M.BucketedEPE(M.AV2_CATEGORIES)
    gt = np.array([[1.0, 0, 0], [0.5, 0, 0]])
    cls = np.array([M.AV2_CATEGORIES.index("REGULAR_VEHICLE"), M.AV2_CATEGORIES.index("PEDESTRIAN")])
    a.update(np.zeros((2, 3)), gt, np.zeros_like(gt), cls)
    b = M.BucketedEPE(M.AV2_CATEGORIES)
    b.update(np.zeros((2, 3)), gt, gt * 0.5, cls)
    res_a, res_b = a.result(), b.result()
    assert math.isnan(res_a.per_class["WHEELED_VRU"][1])  # drawn as n/a, not as a zero bar
    out = viz.class_bar_chart_png(tmp_path / "bars.png", {"zero": res_a, "half": res_b})
    _read_png(out)
    with pytest.raises(ValueError, match="empty"):
        viz.class_bar_chart_png(tmp_path / "none.png", {})


def test_png_is_written_atomically_with_the_umask_permissions(tmp_path):
    import os

    old = os.umask(0o027)
    try:
        rng = np.random.default_rng(0)
        pts = rng.uniform(-20, 20, (500, 3))
        path = viz.bev_flow_png(tmp_path / "bars.png", pts, np.c_[np.ones(500), np.zeros((500, 2))])
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o640  # not a hard-coded 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bars.png"]  # no temporary file left
    _read_png(path)
