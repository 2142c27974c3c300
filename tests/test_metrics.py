"""Metric semantics: hand-computed cells, the reference's invariants, bad input."""
from __future__ import annotations

import json

import numpy as np
import pytest

from flowkit.eval import metrics as M

pytestmark = pytest.mark.runtime

NAMES = M.AV2_CATEGORIES
CAR = NAMES.index("REGULAR_VEHICLE")
PED = NAMES.index("PEDESTRIAN")
BUS = NAMES.index("BUS")
SIGN = NAMES.index("STOP_SIGN")
DOG = NAMES.index("DOG")


def _scene(seed=0, n=4000):
    """Random points in the 35 m box with static background and moving objects."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-34, 34, size=(n, 3)).astype(np.float32)
    cls = rng.choice([-1, CAR, PED, BUS], size=n, p=[0.6, 0.2, 0.1, 0.1]).astype(np.int16)
    gt = np.zeros((n, 3), np.float32)
    obj = cls >= 0
    # Speeds from 0 to 3 m/frame so every bucket, including the open last one, is used.
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    gt[obj] = (direction[obj] * rng.uniform(0, 3, size=(obj.sum(), 1))).astype(np.float32)
    return pts, gt, cls


def _bucketed(pts, gt, pred, cls, **kw):
    m = M.BucketedEPE(NAMES, **kw)
    m.update(pts, gt, pred, cls)
    return m.result()


def test_perfect_prediction_scores_zero():
    pts, gt, cls = _scene()
    r = _bucketed(pts, gt, gt.copy(), cls)
    assert r.mean_static_epe == 0.0
    assert r.mean_dynamic_norm_epe == 0.0
    for name in ("CAR", "PEDESTRIAN", "OTHER_VEHICLES"):
        assert r.per_class[name] == (0.0, 0.0)


def test_zero_flow_scores_exactly_one_dynamic():
    pts, gt, cls = _scene()
    r = _bucketed(pts, gt, np.zeros_like(gt), cls)
    for name in ("CAR", "PEDESTRIAN", "OTHER_VEHICLES"):
        assert r.per_class[name][1] == 1.0
    # BACKGROUND has no movers (NaN) and WHEELED_VRU no points: nanmean skips both.
    assert np.isnan(r.per_class["BACKGROUND"][1]) and np.isnan(r.per_class["WHEELED_VRU"][1])
    assert r.mean_dynamic_norm_epe == 1.0
    assert r.per_class["BACKGROUND"][0] == 0.0


def test_negated_ground_truth_scores_exactly_two_dynamic():
    pts, gt, cls = _scene(1)
    r = _bucketed(pts, gt, -gt, cls)
    for name in ("CAR", "PEDESTRIAN", "OTHER_VEHICLES"):
        assert r.per_class[name][1] == 2.0
    assert r.mean_dynamic_norm_epe == 2.0


def test_hand_computed_cells():
    # Two CAR points in the static bucket, two in bucket [0.04, 0.08), one in the open last bucket.
    pts = np.zeros((5, 3), np.float32)
    gt = np.array([[0, 0, 0], [0.01, 0, 0], [0.05, 0, 0], [0.07, 0, 0], [3.0, 0, 0]], np.float64)
    pred = gt + np.array([[0.1, 0, 0], [0, 0.3, 0], [0.02, 0, 0], [0, 0, 0.04], [0, 0, 0.6]])
    cls = np.full(5, CAR)
    r = _bucketed(pts, gt, pred, cls)
    static, dynamic = r.per_class["CAR"]
    assert static == pytest.approx(0.2)                      # mean(0.1, 0.3)
    bucket1 = (0.02 + 0.04) / 2 / ((0.05 + 0.07) / 2)       # mean EPE / mean speed = 0.5
    last = 0.6 / 3.0
    assert dynamic == pytest.approx((bucket1 + last) / 2)
    assert r.counts[r.class_names.index("CAR")].sum() == 5
    assert r.counts[r.class_names.index("CAR"), 1] == 2 and r.counts[r.class_names.index("CAR"), -1] == 1


def test_bucket_edges_and_frame_rate():
    e10 = M.speed_bucket_edges(10.0)
    assert len(e10) == 52 and e10[0] == 0.0 and e10[-2] == 2.0 and np.isinf(e10[-1])
    assert e10[1] == pytest.approx(0.04)
    np.testing.assert_allclose(M.speed_bucket_edges(20.0)[:-1], e10[:-1] / 2)
    # A speed exactly on an edge belongs to the bucket above it ([lo, hi)).
    pts = np.zeros((1, 3))
    r = _bucketed(pts, np.array([[e10[1], 0, 0]]), np.zeros((1, 3)), np.array([CAR]))
    assert r.counts[r.class_names.index("CAR"), 1] == 1
    with pytest.raises(ValueError, match="frame_rate_hz"):
        M.BucketedEPE(NAMES, frame_rate_hz=0)


def test_distance_box_is_strict_linf_on_xy():
    pts = np.array([[34.99, 0, 0], [35.0, 0, 0], [0, -35.0, 0], [20, 20, 100.0], [-34.9, 34.9, 0]])
    gt = np.zeros((5, 3))
    r = _bucketed(pts, gt, gt, np.full(5, -1))
    assert r.counts.sum() == 3  # z does not matter; |x| or |y| == 35 is outside
    r = _bucketed(pts, gt, gt, np.full(5, -1), max_distance_m=np.inf)
    assert r.counts.sum() == 5


def test_ignored_and_unmapped_classes_are_not_counted():
    pts = np.zeros((3, 3))
    gt = np.array([[1.0, 0, 0]] * 3)
    r = _bucketed(pts, gt, np.zeros_like(gt), np.array([SIGN, DOG, CAR]))
    assert r.counts.sum() == 1
    assert set(r.per_class) == {"BACKGROUND", "CAR", "OTHER_VEHICLES", "PEDESTRIAN", "WHEELED_VRU"}


def test_mask_restricts_points():
    pts, gt, cls = _scene(2)
    keep = np.arange(len(pts)) % 2 == 0
    a = M.BucketedEPE(NAMES)
    a.update(pts, gt, np.zeros_like(gt), cls, mask=keep)
    b = M.BucketedEPE(NAMES)
    b.update(pts[keep], gt[keep], np.zeros_like(gt[keep]), cls[keep])
    np.testing.assert_array_equal(a.result().counts, b.result().counts)


def test_accumulation_is_count_weighted():
    # Two frames accumulate exactly like one frame holding both.
    p1, g1, c1 = _scene(3, 3000)
    p2, g2, c2 = _scene(4, 500)
    rng = np.random.default_rng(0)
    q1 = g1 + rng.normal(scale=0.1, size=g1.shape)
    q2 = g2 + rng.normal(scale=0.3, size=g2.shape)
    two = M.BucketedEPE(NAMES)
    two.update(p1, g1, q1, c1)
    two.update(p2, g2, q2, c2)
    one = _bucketed(np.concatenate([p1, p2]), np.concatenate([g1, g2]), np.concatenate([q1, q2]),
                    np.concatenate([c1, c2]))
    r = two.result()
    for name in r.per_class:
        np.testing.assert_allclose(r.per_class[name], one.per_class[name], rtol=1e-12, equal_nan=True)
    # merge() is the same as updating one accumulator.
    a, b = M.BucketedEPE(NAMES), M.BucketedEPE(NAMES)
    a.update(p1, g1, q1, c1)
    b.update(p2, g2, q2, c2)
    np.testing.assert_allclose(a.merge(b).result().mean_dynamic_norm_epe, r.mean_dynamic_norm_epe, rtol=1e-12)
    # pool() of the two frames' results is the same again, though neither frame's score is the pooled one.
    ra, rb = M.BucketedEPE(NAMES), M.BucketedEPE(NAMES)
    ra.update(p1, g1, q1, c1)
    rb.update(p2, g2, q2, c2)
    pooled = M.BucketedResult.pool([ra.result(), rb.result()])
    np.testing.assert_array_equal(pooled.counts, r.counts)
    for name in r.per_class:
        np.testing.assert_allclose(pooled.per_class[name], r.per_class[name], rtol=1e-12, equal_nan=True)
    assert abs(ra.result().mean_dynamic_norm_epe - r.mean_dynamic_norm_epe) > 1e-3
    np.testing.assert_allclose(M.BucketedResult.pool([ra.result()]).mean_dynamic_norm_epe,
                               ra.result().mean_dynamic_norm_epe, rtol=1e-12)


def test_pool_checks_its_inputs():
    with pytest.raises(ValueError, match="at least one"):
        M.BucketedResult.pool([])
    p, g, c = _scene(5, 200)
    a = _bucketed(p, g, g, c)
    other = M.BucketedEPE(NAMES, frame_rate_hz=20.0)
    other.update(p, g, g, c)
    with pytest.raises(ValueError, match="same classes and speed buckets"):
        M.BucketedResult.pool([a, other.result()])


def test_custom_meta_classes_and_size_variant():
    cls = np.array([-1, 0, 1, 2, 3])
    vol = np.array([np.nan, 2.0, 9.5, 39.9, 40.0])
    ids = M.size_class_ids(cls, vol)
    np.testing.assert_array_equal(ids, [-1, 0, 1, 1, 2])
    assert M.size_class_ids([5], [np.nan])[0] == -2  # unknown volume: not evaluated
    m = M.BucketedEPE.size_based()
    gt = np.array([[0, 0, 0], [0.5, 0, 0], [0.5, 0, 0], [0.5, 0, 0], [0.5, 0, 0]])
    m.update(np.zeros((5, 3)), gt, np.zeros_like(gt), ids)
    r = m.result()
    assert r.class_names == ("BACKGROUND", "SMALL", "MEDIUM", "LARGE")
    assert r.per_class["MEDIUM"][1] == 1.0 and r.counts[2, 1:].sum() == 2
    with pytest.raises(ValueError, match="two meta-classes"):
        M.BucketedEPE(["A"], {"X": ["A"], "Y": ["A"]})


def test_threeway_epe():
    pts = np.zeros((4, 3))
    gt = np.array([[0, 0, 0], [0.0, 0, 0], [0.04, 0, 0], [1.0, 0, 0]])
    pred = gt + np.array([[0.1, 0, 0], [0.2, 0, 0], [0, 0.3, 0], [0, 0, 0.4]])
    m = M.ThreewayEPE(NAMES)
    m.update(pts, gt, pred, np.array([-1, CAR, PED, BUS]))
    r = m.result()
    assert r.background_epe == pytest.approx(0.1)
    assert r.foreground_static_epe == pytest.approx(0.25)   # 0.04 m/frame < 0.05: static
    assert r.foreground_dynamic_epe == pytest.approx(0.4)
    assert r.threeway_epe == pytest.approx((0.1 + 0.25 + 0.4) / 3)
    assert np.isnan(r.per_class["BACKGROUND"][1])
    json.dumps(r.to_json(), allow_nan=False)
    assert "Threeway EPE" in r.to_markdown()
    with pytest.raises(ValueError, match="BACKGROUND"):
        M.ThreewayEPE(NAMES, {"A": ["CAR"], "B": ["BUS"]})


def test_report_formats_are_strict_json_and_markdown():
    pts, gt, cls = _scene(5)
    r = _bucketed(pts, gt, np.zeros_like(gt), cls)
    text = json.dumps(r.to_json(), allow_nan=False)  # NaN cells become null
    back = json.loads(text)
    assert back["mean_dynamic_norm_epe"] == 1.0
    assert back["per_class"]["WHEELED_VRU"]["dynamic_norm_epe"] is None
    md = r.to_markdown()
    assert md.splitlines()[0].startswith("| class |") and "| PEDESTRIAN |" in md and "| WHEELED_VRU | - | - |" in md


def test_plain_epe():
    assert M.epe([[3.0, 4.0, 0.0]], [[0, 0, 0]])[0] == 5.0
    assert M.average_epe(np.ones((2, 3)), np.zeros((2, 3))) == pytest.approx(np.sqrt(3))
    with pytest.raises(ValueError, match="same shape"):
        M.epe(np.zeros((2, 3)), np.zeros((3, 3)))


def test_bad_input_is_named():
    m = M.BucketedEPE(NAMES)
    pts = np.zeros((3, 3))
    with pytest.raises(ValueError, match=r"gt_flow must have shape \(3, 3\)"):
        m.update(pts, np.zeros((2, 3)), np.zeros((3, 3)), np.zeros(3, int))
    with pytest.raises(ValueError, match="class_ids must lie in"):
        m.update(pts, np.zeros((3, 3)), np.zeros((3, 3)), np.array([0, 1, 30]))
    with pytest.raises(ValueError, match="class_ids must be an integer"):
        m.update(pts, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="mask must be a bool"):
        m.update(pts, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3, int), mask=np.ones(3))
    with pytest.raises(TypeError, match="pred_flow"):
        m.update(pts, np.zeros((3, 3)), np.full((3, 3), "a"), np.zeros(3, int))
    bad = np.zeros((3, 3))
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="pred_flow has 1 non-finite rows"):
        m.update(pts, np.zeros((3, 3)), bad, np.full(3, -1))  # BACKGROUND: scored (id 0, ANIMAL, is not)
    # A masked-out NaN row is fine: it is not evaluated.
    assert m.update(pts, np.zeros((3, 3)), bad, np.zeros(3, int) - 1, mask=np.array([True, False, True])) == 2


def test_frame_rate_accepts_numpy_scalars_and_rejects_bools():
    ref = M.speed_bucket_edges(10.0)
    for rate in (np.float32(10), np.int64(10), 10):
        np.testing.assert_array_equal(M.speed_bucket_edges(rate), ref)
        assert M.BucketedEPE(NAMES, frame_rate_hz=rate).frame_rate_hz == 10.0
        M.ThreewayEPE(NAMES, frame_rate_hz=rate)
    for bad in (True, np.bool_(True), 0, -10.0, float("nan"), float("inf"), "10", None):
        with pytest.raises(ValueError, match="frame_rate_hz"):
            M.BucketedEPE(NAMES, frame_rate_hz=bad)
        with pytest.raises(ValueError, match="frame_rate_hz"):
            M.ThreewayEPE(NAMES, frame_rate_hz=bad)


def test_threeway_dynamic_threshold_must_be_positive_finite():
    assert M.ThreewayEPE(NAMES, dynamic_threshold_mps=np.float32(0.5)) is not None
    for bad in (-1.0, 0.0, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="dynamic_threshold_mps"):
            M.ThreewayEPE(NAMES, dynamic_threshold_mps=bad)


def test_dynamic_meta_classes_follow_the_meta_class_table():
    from flowkit.eval import evaluation, viz

    assert M.DYNAMIC_META_CLASSES == ("CAR", "OTHER_VEHICLES", "PEDESTRIAN", "WHEELED_VRU")
    assert evaluation.DYNAMIC_COLUMNS is M.DYNAMIC_META_CLASSES and viz.DYNAMIC_CLASSES is M.DYNAMIC_META_CLASSES
    assert viz.MOVING_THRESHOLD_M == pytest.approx(M.DYNAMIC_THRESHOLD_MPS / 10)


@pytest.mark.parametrize("metric", [M.BucketedEPE, M.ThreewayEPE])
def test_only_scored_rows_must_be_finite(metric):
    """A NaN row outside the box, of an ignored class or masked out is not scored, so it is no error."""
    m = metric(NAMES)
    # Rows: scored (BACKGROUND), outside the 35 m box, an ignored class (STOP_SIGN), masked out.
    pts = np.array([[1.0, 2.0, 0.0], [40.0, 0.0, 0.0], [3.0, 3.0, 0.0], [4.0, 4.0, 0.0]])
    cls = np.array([-1, -1, SIGN, -1])
    mask = np.array([True, True, True, False])
    zeros = np.zeros((4, 3))
    for row in (1, 2, 3):
        for name in ("gt_flow", "pred_flow"):
            a = {"gt_flow": zeros.copy(), "pred_flow": zeros.copy()}
            a[name][row] = [np.nan, np.inf, 0.0]
            assert m.update(pts, a["gt_flow"], a["pred_flow"], cls, mask=mask) == 1, (name, row)
        if row != 1:  # row 1 is out of the box by its x alone; a NaN x cannot be placed (next test)
            p = pts.copy()
            p[row] = np.nan
            assert m.update(p, zeros, zeros, cls, mask=mask) == 1, row
    p = pts.copy()
    p[1, 2] = np.nan  # x, y finite and outside the box: z is never read
    assert m.update(p, zeros, zeros, cls, mask=mask) == 1
    # The scored row still raises, naming the array.
    for name in ("points", "gt_flow", "pred_flow"):
        a = {"points": pts.copy(), "gt_flow": zeros.copy(), "pred_flow": zeros.copy()}
        a[name][0, 2] = np.nan
        with pytest.raises(ValueError, match=f"{name} has 1 non-finite rows"):
            m.update(a["points"], a["gt_flow"], a["pred_flow"], cls, mask=mask)


def test_a_point_that_cannot_be_placed_in_the_box_is_refused():
    m = M.BucketedEPE(NAMES)
    pts = np.array([[1.0, 2.0, 0.0], [np.nan, 0.0, 0.0]])
    with pytest.raises(ValueError, match="points has 1 non-finite rows"):
        m.update(pts, np.zeros((2, 3)), np.zeros((2, 3)), np.array([-1, -1]))


def test_max_distance_must_be_a_positive_number():
    for good in (35, 35.0, np.float32(35)):
        assert M.BucketedEPE(NAMES, max_distance_m=good)._cells.max_distance_m == 35.0
    assert M.BucketedEPE(NAMES, max_distance_m=np.inf)._cells.max_distance_m == np.inf  # no box
    for bad in ("35", None, True, 0, -1.0, float("nan"), -np.inf, [35]):
        for make in (lambda: M.BucketedEPE(NAMES, max_distance_m=bad), lambda: M.ThreewayEPE(NAMES, max_distance_m=bad),
                     lambda: M.BucketedEPE.size_based(max_distance_m=bad)):
            with pytest.raises(ValueError, match="max_distance_m"):
                make()
