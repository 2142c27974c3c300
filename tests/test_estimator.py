"""flowkit.Estimator: flow convention, masks, bad input, threads, large clouds.

On the committed tiny models of tests/fixtures/ (see make_fixtures.py there): no torch needed.
"""
from __future__ import annotations

import importlib.util
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest

import flowkit
from flowkit.runtime.geometry import transform, yaw_transform

pytestmark = pytest.mark.runtime

FIXTURES = Path(__file__).resolve().parent / "fixtures"
T = yaw_transform(0.05, 1.2, -0.4, 0.02)  # frame t+1 <- frame t: a car turning slightly while driving


@pytest.fixture(scope="module")
def models():
    """The folder of the committed models: random, zero, const (0.5, -0.25, 0.125), keep_ground, ..."""
    return FIXTURES


@pytest.fixture(scope="module")
def est(models):
    # The network's output as it is: these tests check the plumbing around it (the static gate,
    # which would zero a random network's motion on these clouds, is tested in test_gate.py).
    return flowkit.Estimator(models / "random.onnx", num_threads=1, static_gate=False)


def _scene(n_ground=3000, n_obj=1500, seed=0):
    """Flat ground at z = -1.8 plus boxes; all inside the +-51.2 m grid."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-45, 45, (n_ground, 2)), rng.normal(-1.8, 0.01, n_ground)]
    centres = rng.uniform(-35, 35, (6, 2))
    objs = np.concatenate([np.c_[c + rng.uniform(-1.5, 1.5, (n_obj // 6, 2)), rng.uniform(-1.2, 0.2, n_obj // 6)]
                           for c in centres])
    return np.concatenate([ground, objs]).astype(np.float32)


def test_static_scene_without_ego_motion_gives_zero_flow(models):
    pc = _scene()
    flow = flowkit.Estimator(models / "zero.onnx").predict(pc, pc)
    assert flow.shape == (len(pc), 3) and flow.dtype == np.float32
    assert np.abs(flow).max() == 0.0


def test_static_scene_with_ego_motion_lands_on_pc_t1(models):
    """pc_t + flow must be in pc_t1's coordinates: for a static scene that is T p exactly."""
    pc_t = _scene()
    pc_t1 = transform(T, pc_t.astype(np.float64)).astype(np.float32)
    est = flowkit.Estimator(models / "zero.onnx")
    flow = est.predict(pc_t, pc_t1, ego_motion=T)
    assert np.abs(pc_t + flow - pc_t1).max() < 1e-4


def test_object_motion_is_added_on_top_of_ego_motion(models):
    pc_t = _scene()
    far = np.array([[80.0, 0.0, 0.0], [0.0, -70.0, 1.0]], np.float32)  # outside the grid
    pc_t = np.concatenate([pc_t, far])
    pc_t1 = transform(T, pc_t.astype(np.float64)).astype(np.float32)
    est = flowkit.Estimator(models / "const.onnx", static_gate=False, refine=False)  # the network's output as it is
    det = est.predict_details(pc_t, pc_t1, ego_motion=T)
    ego = transform(T, pc_t.astype(np.float64)) - pc_t
    assert np.abs(det.ego_flow - ego).max() < 1e-4
    net = det.predicted
    assert net.sum() > 1000 and not det.predicted[-2:].any() and not det.in_range[-2:].any()
    assert np.abs(det.object_flow[net] - [0.5, -0.25, 0.125]).max() < 1e-5
    # Ground and out-of-range rows: ego-only flow, zero object motion.
    assert det.ground.sum() > 2500
    assert np.all(det.object_flow[~net] == 0)
    assert np.allclose(det.flow, det.ego_flow + det.object_flow)
    assert set(det.timings_ms) >= {"validate", "compensate", "ground", "voxelize", "network", "assemble", "total"}
    assert np.array_equal(det.flow, est.predict(pc_t, pc_t1, ego_motion=T))


def test_ego_motion_equals_compensating_first(est):
    """Raw frames + ego_motion == the compensated pair without it, plus T p - p."""
    pc_t = _scene(seed=1)
    pc_t1 = _scene(seed=2)
    raw = est.predict(pc_t, pc_t1, ego_motion=T)
    comp = transform(T, pc_t.astype(np.float64)).astype(np.float32)
    common = est.predict(comp, pc_t1)
    assert np.abs(raw - ((comp - pc_t) + common)).max() < 1e-4


def test_network_inputs_are_what_predict_feeds_the_network(models):
    plain = flowkit.Estimator(models / "random.onnx", num_threads=1, refine=False, static_gate=False)
    pc_t, pc_t1 = _scene(seed=3), _scene(seed=4)
    pair = plain.network_inputs(pc_t, pc_t1, ego_motion=T)
    details = plain.predict_details(pc_t, pc_t1, ego_motion=T)
    out = plain.session.run(None, pair.arrays())[0]
    assert np.array_equal(details.object_flow[pair.t.point_index], out)
    assert np.array_equal(details.ground, pair.ground_t) and pair.t.num_points == details.predicted.sum()
    with pytest.raises(ValueError, match="pc_t1"):
        plain.network_inputs(pc_t, np.zeros((4, 2)))


def test_row_order_and_dtypes(est):
    pc_t, pc_t1 = _scene(seed=3), _scene(seed=4)
    ref = est.predict(pc_t, pc_t1)
    perm = np.random.default_rng(0).permutation(len(pc_t))
    assert np.abs(est.predict(pc_t[perm], pc_t1) - ref[perm]).max() < 1e-5
    with_intensity = np.c_[pc_t, np.full(len(pc_t), 7.0, np.float32)]
    assert np.array_equal(est.predict(with_intensity, pc_t1), ref)
    assert np.array_equal(est.predict(pc_t.astype(np.float64), pc_t1.astype(np.float64)), ref)
    half = est.predict(pc_t.astype(np.float16), pc_t1.astype(np.float16))
    assert half.dtype == np.float32 and half.shape == ref.shape and np.isfinite(half).all()
    assert est.predict(pc_t.tolist(), pc_t1).shape == ref.shape  # array-likes


def test_nan_rows_come_back_as_nan_and_do_not_change_others(est):
    pc_t, pc_t1 = _scene(seed=5), _scene(seed=6)
    ref = est.predict(pc_t, pc_t1)
    bad = pc_t.copy()
    bad[[3, 10, 4000]] = [[np.nan, 0, 0], [0, np.inf, 0], [0, 0, -np.inf]]
    pc_t1_bad = np.concatenate([pc_t1, [[np.nan, np.nan, np.nan]]]).astype(np.float32)
    det = est.predict_details(bad, pc_t1_bad)
    rows = np.zeros(len(pc_t), bool)
    rows[[3, 10, 4000]] = True
    assert np.isnan(det.flow[rows]).all() and not det.valid[rows].any()
    # The other rows only change through the removed points' pillars (they leave the averages).
    # The other rows are exactly what the cloud without those rows gives (NaN rows of pc_t1 are dropped).
    assert np.array_equal(det.flow[~rows], est.predict(pc_t[~rows], pc_t1))
    assert np.abs(det.flow[~rows] - ref[~rows]).max() > 0  # the removed points did leave pillar averages


def test_rows_beyond_float32_range_are_invalid_rows(est):
    pc_t, pc_t1 = _scene(seed=5).astype(np.float64), _scene(seed=6)
    pc_t[7, 0] = 1e39  # finite in float64, inf in float32
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        det = est.predict_details(pc_t, pc_t1)
    assert not det.valid[7] and np.isnan(det.flow[7]).all() and det.valid.sum() == len(pc_t) - 1


def test_empty_clouds(est):
    pc = _scene(seed=7)
    out = est.predict(np.zeros((0, 3), np.float32), pc)
    assert out.shape == (0, 3) and out.dtype == np.float32
    assert est.predict(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0, 3)
    with pytest.raises(ValueError, match="pc_t1 is empty"):
        est.predict(pc, np.zeros((0, 3), np.float32))
    # pc_t1 entirely outside the grid: the network sees an empty t+1 canvas, output stays finite.
    far = pc + 500.0
    assert np.isfinite(est.predict(pc, far)).all()
    # pc_t entirely outside: no network call, zero flow, and a warning (clouds in a map frame?).
    with pytest.warns(UserWarning, match="inside the model's grid"):
        assert np.all(est.predict(far, pc) == 0)
    with pytest.warns(UserWarning, match="inside the model's grid"):
        est.predict(np.c_[far, np.ones(len(far))], pc)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # NaN-only or empty pc_t: nothing to warn about
        est.predict(np.full((4, 3), np.nan), pc)
        est.predict(np.zeros((0, 3)), pc)


@pytest.mark.parametrize("bad, err, words", [
    (np.zeros(10), ValueError, "pc_t must have shape"),
    (np.zeros((10, 2)), ValueError, r"shape=\(10, 2\)"),
    (np.zeros((2, 3, 3)), ValueError, "pc_t must have shape"),
    (np.array([["a", "b", "c"]]), TypeError, "pc_t must hold numbers"),
    (np.zeros((4, 3), bool), TypeError, "dtype=bool"),
    (np.zeros((4, 3), complex), TypeError, "complex"),
])
def test_bad_points_name_the_problem(est, bad, err, words):
    with pytest.raises(err, match=words):
        est.predict(bad, _scene(seed=8))


def test_bad_pc_t1_is_named(est):
    with pytest.raises(ValueError, match="pc_t1"):
        est.predict(_scene(seed=8), np.zeros((5, 2)))


@pytest.mark.parametrize("ego, err, words", [
    (np.eye(3), ValueError, "4x4"),
    (np.diag([2.0, 2.0, 2.0, 1.0]), ValueError, "not a rigid"),
    (np.full((4, 4), np.nan), ValueError, "NaN"),
    (np.array([["1"] * 4] * 4), TypeError, "numeric"),
    ("guess", ValueError, "'estimate'"),
])
def test_bad_ego_motion_names_the_problem(est, ego, err, words):
    pc = _scene(seed=9)
    with pytest.raises(err, match=words):
        est.predict(pc, pc, ego_motion=ego)


def test_bad_model_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        flowkit.Estimator(tmp_path / "missing.onnx")
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x07 this is not protobuf" * 10)
    with pytest.raises(ValueError, match="not a readable ONNX model"):
        flowkit.Estimator(corrupt)
    with pytest.raises(ValueError, match="not a file"):
        flowkit.Estimator(tmp_path)
    # A valid ONNX file that flowkit did not write (an Identity node).
    plain = FIXTURES / "plain.onnx"
    with pytest.raises(ValueError, match="not a flowkit model"):
        flowkit.Estimator(plain)
    with pytest.raises(ValueError, match="num_threads"):
        flowkit.Estimator(plain, num_threads=0)


def test_model_keeps_ground_when_metadata_says_so(models):
    pc = _scene(seed=10)
    keep = flowkit.Estimator(models / "keep_ground.onnx")
    assert keep.remove_ground is False
    det = keep.predict_details(pc, pc)
    assert not det.ground.any() and det.predicted.all()
    assert flowkit.Estimator(models / "random.onnx", remove_ground=False).remove_ground is False


@pytest.mark.parametrize("num_threads", [1, 2])
def test_predict_from_several_threads(est, models, num_threads):
    # With num_threads=2 every call also runs its own helper thread (flowkit.runtime.threads).
    if num_threads == 2:
        est = flowkit.Estimator(models / "random.onnx", num_threads=2, static_gate=False)
        est._parallel = True
    pairs = [(_scene(seed=20 + i), _scene(seed=40 + i)) for i in range(4)]
    expected = [est.predict(a, b) for a, b in pairs]
    results, errors = {}, []

    def work(k):
        try:
            for rep in range(3):
                i = (k + rep) % len(pairs)
                results[(k, rep)] = (i, est.predict(*pairs[i]))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(results) == 12
    for i, out in results.values():
        assert np.array_equal(out, expected[i])


def test_one_million_points(est):
    rng = np.random.default_rng(11)
    n = 1_000_000
    pc_t = np.c_[rng.uniform(-60, 60, (n, 2)), rng.uniform(-2.5, 2.5, n)].astype(np.float32)
    pc_t1 = pc_t[: n // 2] + 0.05
    flow = est.predict(pc_t, pc_t1)
    assert flow.shape == (n, 3) and np.isfinite(flow).all()


@pytest.mark.skipif(importlib.util.find_spec("flowkit.runtime.egomotion") is not None, reason="flowkit.runtime.egomotion exists")
def test_estimate_without_egomotion_module_is_a_clear_error(est):
    pc = _scene(seed=12)
    with pytest.raises(RuntimeError, match="flowkit.runtime.egomotion"):
        est.predict(pc, pc, ego_motion="estimate")


@pytest.mark.skipif(importlib.util.find_spec("flowkit.runtime.egomotion") is None, reason="flowkit.runtime.egomotion not written yet")
def test_estimate_recovers_a_synthetic_ego_motion(models):
    pc_t = _scene(seed=13)
    pc_t1 = transform(T, pc_t.astype(np.float64)).astype(np.float32)
    est = flowkit.Estimator(models / "zero.onnx")
    det = est.predict_details(pc_t, pc_t1, ego_motion="estimate")
    assert det.ego_motion.shape == (4, 4) and "ego_estimate" in det.timings_ms
    assert np.abs(pc_t + det.flow - pc_t1).max() < 0.05
    assert est.predict(np.zeros((0, 3)), pc_t1, ego_motion="estimate").shape == (0, 3)


def test_model_expecting_raw_frames_is_refused(models):
    """The runtime always compensates pc_t; a model trained on uncompensated pairs would get wrong input."""
    with pytest.raises(ValueError, match="ego_compensated"):
        flowkit.Estimator(models / "raw_frames.onnx")


def test_ego_flow_is_exact_far_from_origin(models):
    """T p - p from float64 input in float64: no float32 cancellation at 10 km coordinates."""
    rng = np.random.default_rng(3)
    p = np.c_[rng.uniform(-40, 40, (2000, 2)) + 1e4, rng.uniform(-2, 1, 2000)]
    truth = transform(T, p) - p
    det = flowkit.Estimator(models / "zero.onnx").predict_details(p, transform(T, p), ego_motion=T)
    assert np.abs(det.ego_flow - truth).max() < 1e-4 and np.abs(det.flow - truth).max() < 1e-4


def test_range_crop_happens_after_ego_compensation(models):
    """Points at x = 50.5 (in range raw) and x = 52 (out raw): a 2 m shift decides, not the raw position."""
    est = flowkit.Estimator(models / "const.onnx", remove_ground=False, static_gate=False)
    pc_t = np.concatenate([_scene(seed=14), [[50.5, 0.0, 0.0], [52.0, 0.0, 0.0]]]).astype(np.float32)
    for tx, want in ((-2.0, True), (2.0, False)):
        ego = yaw_transform(0.0, tx, 0.0, 0.0)
        det = est.predict_details(pc_t, _scene(seed=15), ego_motion=ego)
        assert det.in_range[-2:].tolist() == [want, want], tx
        assert det.predicted[-2:].tolist() == [want, want], tx
        assert (det.object_flow[-2:, 0] == 0.5).tolist() == [want, want], tx


def _latency_module():
    from scripts import load_script

    return load_script("benchmarks/latency.py")


def test_latency_benchmark_model_specs_and_pair(real_pair_a):
    lat = _latency_module()
    assert lat.parse_models(["a=x/m.onnx", "y/cpu.onnx"]) == {"a": "x/m.onnx", "cpu": "y/cpu.onnx"}
    for bad in (["=m.onnx"], ["a="], ["m.onnx", "other/m.onnx"]):
        with pytest.raises(ValueError, match="--model"):
            lat.parse_models(bad)
    pc_t, pc_t1 = lat.load_pair()
    assert pc_t.dtype == np.float32 and np.array_equal(pc_t, real_pair_a["pc0"].astype(np.float32))
    assert len(pc_t1) == len(real_pair_a["pc1"])


def _make_fixtures():
    from scripts import load_script

    return load_script("tests/fixtures/make_fixtures.py")


@pytest.mark.slow
def test_committed_fixtures_match_the_exporter(tmp_path):
    """Regenerated with today's exporter, every committed model predicts what the committed file does.

    On a failure: run ``python tests/fixtures/make_fixtures.py`` and commit the files it writes.
    """
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from flowkit.runtime import model_meta
    from flowkit.runtime.stream import FlowStream

    make = _make_fixtures()
    committed = {p.name for p in FIXTURES.glob("*.onnx")}
    assert committed == {f for name in make.FIXTURES for f in make.files_of(name)}, "stale or missing fixtures"
    pc_t, pc_t1 = _scene(seed=30), _scene(seed=31)
    pc_t1 = transform(T, pc_t1.astype(np.float64)).astype(np.float32)
    make.write_all(tmp_path)
    for name, kwargs in make.FIXTURES.items():
        old, new = FIXTURES / f"{name}.onnx", tmp_path / f"{name}.onnx"
        if kwargs is None:  # not a flowkit model
            assert old.read_bytes() == new.read_bytes(), name
            continue
        drop = dict(export_check=None, flowkit_version="")
        assert model_meta.read(old).replace(**drop) == model_meta.read(new).replace(**drop), name
        if not kwargs.get("ego_compensated", True):
            continue  # the Estimator refuses it (above)
        want, got = (flowkit.Estimator(p, num_threads=1, static_gate=False, refine=False).predict_details(pc_t, pc_t1)
                     for p in (old, new))
        assert np.array_equal(want.predicted, got.predicted) and np.isfinite(got.flow).all(), name
        assert np.abs(got.flow - want.flow).max() <= 1e-6, name
    name = make.STREAM_MODEL
    frames = [_scene(seed=32), _scene(seed=33), _scene(seed=34)]
    outs = []
    for folder in (FIXTURES, tmp_path):
        stream = FlowStream(folder / f"{name}.onnx", num_threads=1, static_gate=False, refine=False)
        outs.append([stream.push(f) for f in frames][1:])
    for want, got in zip(*outs):
        assert np.abs(got - want).max() <= 1e-6


def test_two_threads_give_the_flow_of_one(models):
    # With two threads predict voxelizes the clouds at the same time and builds the steps' tree
    # while the network runs; the flow must not change, and the stages are still timed.
    one = flowkit.Estimator(models / "random.onnx", num_threads=1)
    two = flowkit.Estimator(models / "random.onnx", num_threads=2)
    assert not one._parallel
    two._parallel = True  # the overlap even on a one-core machine
    for seed in (3, 4):
        pc_t, pc_t1 = _scene(seed=seed), _scene(seed=seed + 1)
        want, got = one.predict_details(pc_t, pc_t1, ego_motion=T), two.predict_details(pc_t, pc_t1, ego_motion=T)
        assert np.array_equal(got.flow, want.flow, equal_nan=True)
        assert (got.gated_clusters, got.refined_clusters) == (want.gated_clusters, want.refined_clusters)
        assert {"ground", "voxelize", "network", "gate", "refine"} <= set(got.timings_ms)
