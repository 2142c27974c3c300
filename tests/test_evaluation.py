"""Evaluation harness: conventions, masks, NaN accounting, tables, data sources."""
from __future__ import annotations

import json

import numpy as np
import pytest

from flowkit.data.frame import Frame
from flowkit.eval import baselines as B
from flowkit.eval import evaluation as E
from flowkit.eval import metrics as M
from flowkit.runtime.geometry import invert_rigid, rigid_flow, transform, yaw_transform

CAR = M.AV2_CATEGORIES.index("REGULAR_VEHICLE")
PED = M.AV2_CATEGORIES.index("PEDESTRIAN")


def _frames(seed=0, n=2000):
    """Two frames of a tiny world: static background, ground, a car and a pedestrian that move."""
    rng = np.random.default_rng(seed)
    world = np.c_[rng.uniform(-30, 30, (n, 2)), rng.uniform(0, 3, n)]
    classes = np.full(n, -1, np.int16)
    classes[:200], classes[200:260] = CAR, PED
    instance = np.zeros(n, np.int32)
    instance[:200], instance[200:260] = 1, 2
    is_ground = np.zeros(n, bool)
    is_ground[-500:] = True
    world[-500:, 2] = 0.0
    # Object motion in the world frame (m/frame).
    motion = np.zeros((n, 3))
    motion[:200] = [1.2, 0.1, 0.0]
    motion[200:260] = [0.0, 0.15, 0.0]
    pose0 = yaw_transform(0.3, 10.0, 5.0)
    pose1 = yaw_transform(0.32, 11.0, 5.3)
    pts0 = transform(invert_rigid(pose0), world)
    pts1 = transform(invert_rigid(pose1), world + motion)  # same points, moved, in frame 1
    flow = pts1 - pts0  # AV2 convention: next position in the next frame minus the point
    boxes = np.array([[0, 0, 0, 4.5, 1.9, 1.6, 0, CAR, 1], [0, 0, 0, 0.6, 0.6, 1.8, 0, PED, 2.0]])
    f0 = Frame(points=pts0.astype(np.float32), pose=pose0, timestamp=0.0, classes=classes,
               class_names=M.AV2_CATEGORIES, instance=instance, boxes=boxes, is_ground=is_ground,
               flow=flow.astype(np.float32))
    f1 = Frame(points=pts1.astype(np.float32), pose=pose1, timestamp=0.1, classes=classes,
               class_names=M.AV2_CATEGORIES, instance=instance, boxes=boxes, is_ground=is_ground)
    return [f0, f1]


def _pairs():
    return list(E.pairs_from_frames(_frames(), name="toy"))


def _gt_method(pair, scale=1.0, nan_rows=()):
    """A method that returns (scaled) true object motion plus the ego part."""
    def method(pc_t, pc_t1, ego_motion):
        obj = pair.compensated_gt() * scale
        out = (obj + rigid_flow(ego_motion, pc_t[:, :3].astype(np.float64))).astype(np.float32)
        out[list(nan_rows)] = np.nan
        return out
    return method


def test_pairs_from_frames_conventions():
    (pair,) = _pairs()
    assert pair.name == "toy/000000" and pair.dt_s == pytest.approx(0.1)
    f0, f1 = _frames()
    np.testing.assert_allclose(pair.ego_motion, np.linalg.inv(f1.pose) @ f0.pose, atol=1e-12)
    comp = pair.compensated_gt()
    np.testing.assert_allclose(np.linalg.norm(comp[:200], axis=1), np.hypot(1.2, 0.1), atol=1e-4)
    np.testing.assert_allclose(comp[260:], 0, atol=1e-4)  # static points: no object motion
    np.testing.assert_allclose(pair.box_volume_m3[:2], 4.5 * 1.9 * 1.6)
    assert np.isnan(pair.box_volume_m3[-1])


def test_zero_perfect_and_negated_through_the_harness():
    (pair,) = _pairs()
    zero = E.evaluate(B.zero_flow, [pair])
    assert zero.bucketed.per_class["CAR"][1] == pytest.approx(1.0, abs=1e-5)
    assert zero.bucketed.mean_dynamic_norm_epe == pytest.approx(1.0, abs=1e-5)
    perfect = E.evaluate(_gt_method(pair), [pair], name="perfect")
    assert perfect.bucketed.mean_dynamic_norm_epe == pytest.approx(0.0, abs=1e-5)
    negated = E.evaluate(_gt_method(pair, -1.0), [pair], name="negated")
    assert negated.bucketed.mean_dynamic_norm_epe == pytest.approx(2.0, abs=1e-5)
    # Ground rows are not scored; everything else of the toy world is inside the 35 m box.
    assert zero.scored_points == int((~pair.is_ground & (np.abs(transform(pair.ego_motion, pair.pc_t[:, :3])[:, :2]).max(1) < 35)).sum())
    assert zero.size is not None and zero.size.per_class["MEDIUM"][1] == pytest.approx(1.0, abs=1e-5)
    assert zero.size.per_class["SMALL"][1] == pytest.approx(1.0, abs=1e-5)


def test_nan_predictions_are_counted_and_scored_as_zero_motion():
    (pair,) = _pairs()
    rows = list(range(0, 200, 2))  # half of the car
    rep = E.evaluate(_gt_method(pair, nan_rows=rows + [pair.pc_t.shape[0] - 1]), [pair], name="holes")
    assert rep.nan_rows == 100          # the car rows; the last row is ground, not scored
    assert rep.nan_rows_total == 101
    # Half the car scores like zero flow (1.0 normalized), half perfect (0): about 0.5.
    assert rep.bucketed.per_class["CAR"][1] == pytest.approx(0.5, abs=1e-3)
    assert "100 NaN prediction rows" in rep.to_markdown()


def test_wrong_prediction_shape_raises():
    (pair,) = _pairs()
    with pytest.raises(ValueError, match=r"bad returned flow shape=\(3, 3\)"):
        E.evaluate(lambda a, b, ego_motion: np.zeros((3, 3)), [pair], name="bad")
    with pytest.raises(ValueError, match="no pairs"):
        E.evaluate(B.zero_flow, [])


def test_distance_box_is_measured_in_the_next_frame():
    # One moving car point at x = 35.5 in frame t; the ego moves 1 m forward, so it is
    # at 34.5 in frame t+1 and counts (the reference measures in frame t+1).
    T = np.eye(4)
    T[0, 3] = -1.0
    pc = np.array([[35.5, 0.0, 1.0], [36.5, 0.0, 1.0]])
    gt = rigid_flow(T, pc) + [0.5, 0, 0]
    pair = E.Pair(pc_t=pc, pc_t1=pc, ego_motion=T, gt_flow=gt, classes=[CAR, CAR],
                  class_names=M.AV2_CATEGORIES)
    rep = E.evaluate(B.zero_flow, [pair])
    assert rep.scored_points == 1


def test_pair_validation_names_the_field():
    with pytest.raises(ValueError, match="gt_flow must have shape"):
        E.Pair(pc_t=np.zeros((3, 3)), pc_t1=np.zeros((3, 3)), ego_motion=np.eye(4), gt_flow=np.zeros((2, 3)),
               classes=np.zeros(3, int), class_names=M.AV2_CATEGORIES)
    with pytest.raises(ValueError, match="mask must be a bool"):
        E.Pair(pc_t=np.zeros((3, 3)), pc_t1=np.zeros((3, 3)), ego_motion=np.eye(4), gt_flow=np.zeros((3, 3)),
               classes=np.zeros(3, int), class_names=M.AV2_CATEGORIES, mask=np.ones(3))


def test_comparison_table_and_json():
    pairs = _pairs()
    reps = E.evaluate_many({"zero": B.zero_flow, "perfect": _gt_method(pairs[0])}, pairs)
    table = E.comparison_table(reps, sort=True)
    lines = table.splitlines()
    assert lines[0].startswith("| method | CAR | OTHER_VEHICLES | PEDESTRIAN | WHEELED_VRU | mean Dyn. Norm. EPE")
    assert lines[2].startswith("| perfect | 0.000 |") and lines[3].startswith("| zero | 1.000 |")
    assert "| - |" in lines[3]  # no OTHER_VEHICLES in the toy world
    doc = json.loads(json.dumps(reps[0].to_json(), allow_nan=False))
    assert doc["method"] == "zero" and doc["pairs"] == 1 and len(doc["seconds_per_pair"]) == 1
    assert doc["bucketed_epe"]["per_class"]["CAR"]["dynamic_norm_epe"] == pytest.approx(1.0, abs=1e-5)


def test_real_pair_source(real_pair_a):
    from conftest import REAL_DIR

    (pair,) = E.pairs_from_real(REAL_DIR / "av2_pair_a.npz")
    assert pair.is_ground is None and np.array_equal(pair.ego_motion, np.eye(4))
    assert pair.mask.sum() == real_pair_a["flow_valid"].sum()
    rep = E.evaluate(B.zero_flow, [pair])
    assert rep.bucketed.mean_dynamic_norm_epe == 1.0  # zero ego motion: exact
    assert rep.bucketed.per_class["CAR"][1] == 1.0 and rep.size is None
    with pytest.raises(FileNotFoundError):
        list(E.pairs_from_real(REAL_DIR / "missing.npz"))


def test_sim_split_source():
    from flowkit.sim import make_sequence

    pairs = list(E.pairs_from_sim("test", sequences=1, frames=2))
    assert len(pairs) == 1 and pairs[0].is_ground is not None and pairs[0].box_volume_m3 is not None
    # The harness's compensation agrees with the simulator's own object-motion labels.
    frame = make_sequence(2_000_000, frames=2)[0]
    np.testing.assert_allclose(np.linalg.norm(pairs[0].compensated_gt(), axis=1),
                               np.linalg.norm(frame.flow_compensated, axis=1), atol=1e-4)
    rep = E.evaluate(B.zero_flow, pairs)
    assert rep.bucketed.mean_dynamic_norm_epe == pytest.approx(1.0, abs=1e-4)
    assert rep.bucketed.mean_static_epe < 1e-4


# ----------------------------------------------------------------------------- flowkit eval

def _cli(argv):
    from flowkit.cli import main

    return main(["eval", *argv])


def test_cli_sequence_dir_baselines_and_saved_flows(tmp_path, capsys):
    from flowkit.data.io import write_sequence

    seq = write_sequence(tmp_path / "seq", _frames())
    (pair,) = E.pairs_from_frames(_frames())
    preds = tmp_path / "preds"
    preds.mkdir()
    np.save(preds / "000000.npy", pair.gt_flow)  # the ground truth itself, as saved flows
    out = tmp_path / "out" / "report.json"
    assert _cli(["--method", "zero,nn", "--pred-dir", str(preds), "--data", str(seq), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| zero | 1.000 |" in text and "| pred:preds | 0.000 |" in text and "| nn |" in text
    doc = json.loads(out.read_text())
    assert [r["method"] for r in doc["reports"]] == ["zero", "nn", "pred:preds"]
    assert doc["pairs"] == ["seq/000000"]
    # A directory of sequence directories works too.
    assert _cli(["--method", "zero", "--data", str(tmp_path), "--list-pairs"]) == 0
    assert "000000  seq/000000" in capsys.readouterr().out


def test_cli_real_pair(capsys):
    if not E.DEFAULT_REAL_PAIR.exists():
        pytest.skip("real data not found")
    assert _cli(["--method", "zero", "--data", "real"]) == 0
    assert "| zero | 1.000 | 1.000 | 1.000 | - | **1.000** |" in capsys.readouterr().out


def test_cli_bad_input_exits_2(tmp_path, capsys):
    assert _cli(["--method", "magic", "--data", "real:" + str(tmp_path / "x.npz")]) == 2
    assert _cli(["--method", "zero", "--data", "nowhere"]) == 2
    assert _cli(["--method", "zero", "--data", "sim:test:two"]) == 2
    assert _cli(["--data", str(tmp_path)]) == 2
    from flowkit.data.io import write_sequence

    seq = write_sequence(tmp_path / "seq", _frames())
    assert _cli(["--method", "magic", "--data", str(seq)]) == 2
    assert _cli(["--pred-dir", str(tmp_path / "none"), "--data", str(seq)]) == 2
    (tmp_path / "empty").mkdir()
    assert _cli(["--pred-dir", str(tmp_path / "empty"), "--data", str(seq)]) == 2
    unlabelled = [Frame(points=f.points, pose=f.pose, timestamp=f.timestamp) for f in _frames()]
    assert _cli(["--method", "zero", "--data", str(write_sequence(tmp_path / "raw", unlabelled))]) == 2
    err = capsys.readouterr().err
    assert "magic" in err and "nowhere" in err and "missing" in err and "no labelled frame pairs" in err


def test_cli_plots(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from flowkit.data.io import write_sequence

    seq = write_sequence(tmp_path / "seq", _frames())
    assert _cli(["--method", "zero", "--data", str(seq), "--plots", str(tmp_path / "plots")]) == 0
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["bev_zero.png", "dynamic_norm_epe.png", "residuals_zero.png"]
    assert "plots:" in capsys.readouterr().out


def test_cli_model(tmp_path, capsys):
    """An ONNX model whose network outputs zero object motion must score like zero flow."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from model_fixtures import export_tiny

    from flowkit.data.io import write_sequence

    model = tmp_path / "still.onnx"
    export_tiny(model, constant_flow=(0.0, 0.0, 0.0))
    seq = write_sequence(tmp_path / "seq", _frames())
    out = tmp_path / "r.json"
    assert _cli(["--model", str(model), "--model", str(model), "--data", str(seq), "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [r["method"] for r in doc["reports"]] == ["still", "still-2"]
    car = doc["reports"][0]["bucketed_epe"]["per_class"]["CAR"]["dynamic_norm_epe"]
    assert car == pytest.approx(1.0, abs=1e-4)
    # --no-refine adds a row per model without the refinement; --no-gate one without the static gate for
    # each of them. A still network has nothing to gate.
    assert _cli(["--model", str(model), "--no-refine", "--no-gate", "--data", str(seq), "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [r["method"] for r in doc["reports"]] == ["still", "still no gate", "still no refine",
                                                     "still no refine no gate"]
    assert doc["reports"][1]["bucketed_epe"] == doc["reports"][0]["bucketed_epe"]
    assert doc["reports"][3]["bucketed_epe"] == doc["reports"][2]["bucketed_epe"]
    assert doc["reports"][2]["bucketed_epe"]["per_class"]["CAR"]["dynamic_norm_epe"] == pytest.approx(1.0, abs=1e-4)
    assert _cli(["--model", str(tmp_path / "missing.onnx"), "--data", str(seq)]) == 2


def test_methods_get_read_only_inputs():
    (pair,) = _pairs()
    before = pair.pc_t.copy()

    def vandal(pc_t, pc_t1, ego_motion):
        pc_t[:] = 0.0
        return np.zeros((len(pc_t), 3), np.float32)

    with pytest.raises(ValueError, match="read-only"):
        E.evaluate(vandal, [pair])
    np.testing.assert_array_equal(pair.pc_t, before)


def test_without_ego_motion_methods_must_find_it():
    (pair,) = _pairs()
    seen = []

    def spy(pc_t, pc_t1, ego_motion):
        seen.append(ego_motion)
        return B.zero_flow(pc_t, pc_t1, ego_motion=ego_motion)

    rep = E.evaluate(spy, [pair], give_ego_motion=False)
    assert seen == [None]
    # Zero flow without the ego part is wrong on static points by the ego flow itself.
    ego = np.linalg.norm(rigid_flow(pair.ego_motion, pair.pc_t[:, :3].astype(np.float64)), axis=1)
    bg = (pair.classes == -1) & ~pair.is_ground
    assert rep.bucketed.per_class["BACKGROUND"][0] > 0.5 * np.median(ego[bg])


def test_report_json_round_trip_and_cli_resume(tmp_path, capsys):
    from flowkit.data.io import write_sequence

    (pair,) = _pairs()
    rep = E.evaluate(B.nearest_neighbor_flow, [pair], name="nn")
    doc = json.loads(json.dumps(rep.to_json()))
    assert E.EvalReport.from_json(doc).to_json() == rep.to_json()

    seq = write_sequence(tmp_path / "seq", _frames())
    out = tmp_path / "r.json"
    assert _cli(["--method", "zero", "--data", str(seq), "--json", str(out)]) == 0
    first = json.loads(out.read_text())["reports"][0]
    capsys.readouterr()
    # An interrupted run kept 'zero'; resuming reuses it and adds 'nn'.
    assert _cli(["--method", "zero,nn", "--data", str(seq), "--json", str(out), "--resume"]) == 0
    text = capsys.readouterr().out
    assert "zero: reusing" in text and "| nn |" in text
    reports = json.loads(out.read_text())["reports"]
    assert [r["method"] for r in reports] == ["zero", "nn"] and reports[0] == first
    # Other data in the file: refuse rather than mix results.
    assert _cli(["--method", "zero", "--data", str(seq), "--json", str(out), "--resume", "--no-ego-motion"]) == 2
    assert _cli(["--method", "zero", "--data", str(seq), "--resume"]) == 2


# ----------------------------------------------------------------------------- ground-removed data

def _spy(seen):
    def method(pc_t, pc_t1, *, ego_motion=None, remove_ground=True):
        seen.append(remove_ground)
        return np.zeros((len(pc_t), 3), np.float32)
    return method


def test_ground_removed_pairs_call_methods_without_ground_filter():
    (pair,) = _pairs()
    seen = []
    E.evaluate(_spy(seen), [pair])
    pair.ground_removed = True
    E.evaluate(_spy(seen), [pair])
    E.evaluate(lambda a, b, ego_motion=None: np.zeros((len(a), 3), np.float32), [pair])  # no keyword: not passed
    assert seen == [True, False]


def test_real_pair_is_ground_removed_and_baselines_skip_ground(real_pair_a):
    from conftest import REAL_DIR

    (pair,) = E.pairs_from_real(REAL_DIR / "av2_pair_a.npz")
    assert pair.ground_removed
    got = E.evaluate(B.nearest_neighbor_flow, [pair])
    want = E.evaluate(lambda a, b, ego_motion=None: B.nearest_neighbor_flow(a, b, ego_motion=ego_motion,
                                                                            remove_ground=False), [pair])
    assert got.bucketed.mean_dynamic_norm_epe == want.bucketed.mean_dynamic_norm_epe
    assert got.bucketed.mean_static_epe == want.bucketed.mean_static_epe


def test_cli_builds_trackflow_and_model_without_ground_filter_on_ground_removed_data():
    import argparse

    from flowkit.commands.eval import build_methods

    args = argparse.Namespace(model=[], method="trackflow,nn", pred_dir=[], threads=None)
    on = build_methods(args, ground_removed=True)["trackflow"].__self__
    off = build_methods(args)["trackflow"].__self__
    assert on.detector.config.remove_ground is False and off.detector.config.remove_ground is True


def test_unlabelled_or_corrupt_real_pair_is_a_value_error(tmp_path):
    raw = tmp_path / "raw.npz"
    np.savez(raw, pc0=np.zeros((5, 3), np.float32), pc1=np.zeros((5, 3), np.float32))
    with pytest.raises(ValueError, match=r"raw\.npz.*not a labelled pair"):
        list(E.pairs_from_real(raw))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match=r"bad\.npz"):
        list(E.pairs_from_real(bad))
    assert _cli(["--method", "zero", "--data", f"real:{raw}"]) == 2


def test_cli_json_directory_fails_before_any_work(tmp_path, capsys, monkeypatch):
    from flowkit.data.io import write_sequence

    seq = write_sequence(tmp_path / "seq", _frames())
    monkeypatch.setattr(E, "evaluate", lambda *a, **k: pytest.fail("evaluated before checking --json"))
    assert _cli(["--method", "zero", "--data", str(seq), "--json", str(tmp_path)]) == 2
    assert "--json" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert _cli(["--method", "zero", "--data", str(seq), "--plots", str(tmp_path / "file")]) == 2


def test_float_class_ids_must_be_whole_numbers():
    kw = dict(pc_t=np.zeros((3, 3)), pc_t1=np.zeros((3, 3)), ego_motion=np.eye(4), gt_flow=np.zeros((3, 3)),
              class_names=M.AV2_CATEGORIES)
    assert E.Pair(classes=np.array([-1.0, 2.0, 18.0]), **kw).classes.tolist() == [-1, 2, 18]
    for bad in (np.array([-1.0, 2.7, 18.0]), np.array([0.0, np.nan, 1.0]), np.array([True, False, True])):
        with pytest.raises(ValueError, match="classes must be integer"):
            E.Pair(classes=bad, **kw)


def test_non_increasing_timestamps_warn():
    frames = _frames()
    frames[1].timestamp = frames[0].timestamp
    with pytest.warns(UserWarning, match="assuming 0.1 s"):
        (pair,) = E.pairs_from_frames(frames, name="still")
    assert pair.dt_s == 0.1
