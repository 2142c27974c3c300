"""Teachers: KD-tree Chamfer, NSFP, EulerFlow (fit, Euler stepping, tracking), frame conversion."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("scipy")

from flowkit.runtime.geometry import invert_rigid, rigid_flow, transform, yaw_transform  # noqa: E402
from flowkit.train.teachers import NSFP, EulerFlow, label_frames  # noqa: E402
from flowkit.train.teachers.chamfer import Target, focus_probabilities, truncated_chamfer  # noqa: E402
from flowkit.train.teachers.prior import BestKeeper, mlp  # noqa: E402

torch.set_num_threads(1)
SMALL = dict(width=32, depth=3, num_threads=1)
BOX_V = np.array([0.5, 0.2, 0.0])


def box_scene(n_frames, seed=0, n_bg=900, n_box=220):
    """Static walls and poles plus one box moving at BOX_V per frame (world frame, no ground)."""
    rng = np.random.default_rng(seed)
    wall = np.c_[rng.uniform(-12, 12, n_bg // 2), np.full(n_bg // 2, 8.0), rng.uniform(0.2, 3, n_bg // 2)]
    poles = np.c_[rng.uniform(-12, 12, n_bg // 2), rng.uniform(-8, 6, n_bg // 2), rng.uniform(0.2, 3, n_bg // 2)]
    poles[:, :2] = np.round(poles[:, :2] / 3) * 3 + rng.normal(0, 0.15, (n_bg // 2, 2))
    bg = np.r_[wall, poles]
    box = rng.uniform(-1, 1, (n_box, 3)) * [1.5, 0.8, 0.6] + [-4, -2, 1.0]
    clouds, gts = [], []
    for t in range(n_frames):
        b = bg[rng.random(len(bg)) < 0.9]
        x = box[rng.random(len(box)) < 0.9] + BOX_V * t
        clouds.append(np.r_[b, x].astype(np.float32))
        gts.append(np.r_[np.zeros_like(b), np.tile(BOX_V, (len(x), 1))].astype(np.float32))
    return clouds, gts


def dynamic_epe(flow, gt):
    moving = np.linalg.norm(gt, axis=1) > 0.05
    return float(np.linalg.norm(flow - gt, axis=1)[moving].mean())


# -- Chamfer ----------------------------------------------------------------------
def test_kdtree_chamfer_matches_all_pairs_value_and_gradient():
    rng = np.random.default_rng(1)
    a = torch.tensor(rng.normal(size=(300, 3)), dtype=torch.float32, requires_grad=True)
    b_np = (rng.normal(size=(280, 3)) * 1.2).astype(np.float32)
    b = torch.from_numpy(b_np)
    loss = truncated_chamfer(a, Target(b_np), truncate=1.0)
    loss.backward()
    grad = a.grad.clone()

    a2 = a.detach().clone().requires_grad_(True)
    d2 = torch.cdist(a2, b) ** 2
    fwd, bwd = d2.min(dim=1).values, d2.min(dim=0).values
    ref = torch.where(fwd > 1.0, 0 * fwd, fwd).mean() + torch.where(bwd > 1.0, 0 * bwd, bwd).mean()
    ref.backward()
    assert float(loss.detach()) == pytest.approx(float(ref.detach()), rel=1e-4)
    assert torch.allclose(grad, a2.grad, atol=1e-5)


def test_chamfer_truncates_far_points():
    a = torch.tensor([[0.0, 0, 0], [10.0, 0, 0]], requires_grad=True)
    tgt = Target(np.array([[0.5, 0, 0]], dtype=np.float32))
    loss = truncated_chamfer(a, tgt)  # forward: 0.25 and (9.5^2 -> 0); reverse: 0.25
    assert float(loss.detach()) == pytest.approx(0.25 / 2 + 0.25)


# -- NSFP ---------------------------------------------------------------------------
def test_nsfp_recovers_rigid_translation():
    clouds, gts = box_scene(2)
    flow = NSFP(**SMALL, max_iters=250, sample=1024, lr=8e-3).fit(clouds[0], clouds[1])
    assert flow.shape == clouds[0].shape and flow.dtype == np.float32
    moving = np.linalg.norm(gts[0], axis=1) > 0
    assert dynamic_epe(flow, gts[0]) < 0.15  # the box moves 0.54 m
    assert np.median(np.linalg.norm(flow[~moving], axis=1)) < 0.05
    assert np.linalg.norm(np.median(flow[moving], axis=0) - BOX_V) < 0.1


def test_nsfp_nan_rows_and_bad_input():
    clouds, _ = box_scene(2, n_bg=200, n_box=50)
    pc0 = clouds[0].copy()
    pc0[3] = np.nan
    flow = NSFP(**SMALL, max_iters=5, sample=256).fit(pc0, clouds[1])
    assert np.isnan(flow[3]).all() and np.isfinite(np.delete(flow, 3, axis=0)).all()
    with pytest.raises(ValueError, match=r"pc_t1.*\(5, 2\)"):
        NSFP(**SMALL).fit(pc0, np.zeros((5, 2)))
    with pytest.raises(TypeError, match="pc_t"):
        NSFP(**SMALL).fit(np.array([["a", "b", "c"]]), clouds[1])
    with pytest.raises(ValueError, match="no finite points"):
        NSFP(**SMALL).fit(pc0, np.full((4, 3), np.nan))


def test_nsfp_paper_settings_use_every_point():
    from flowkit.train.teachers.nsfp import PAPER_DENSE

    clouds, gts = box_scene(2, n_bg=300, n_box=80)
    cfg = {**PAPER_DENSE, **SMALL, "max_iters": 3}
    m = NSFP(**cfg)
    flow = m.fit(clouds[0], clouds[1])
    assert np.isfinite(flow).all() and m.stats_["iterations"] == 3
    assert m.config.sample is None and m.config.lr == 3e-3 and m.config.max_iters == 3
    with pytest.raises(ValueError, match=r"\.sample must be"):
        NSFP(**{**cfg, "sample": 0})


def test_focus_probabilities_lean_towards_points_far_from_the_other_cloud():
    gx, gy = np.meshgrid(np.arange(20) * 0.5, np.arange(20) * 0.5)
    other = np.c_[gx.ravel(), gy.ravel(), np.zeros(400)].astype(np.float32)  # a 0.5 m grid at z = 0
    near = other[:300]  # on the other cloud
    far = other[:10] + [0.0, 0.0, 1.5]  # 1.5 m above it: inside the 2 m truncation
    beyond = other[:5] + [0.0, 0.0, 5.0]  # no counterpart within the truncation
    xyz = np.r_[near, far, beyond].astype(np.float32)
    tgt = Target(other)
    n = len(xyz)
    uniform = focus_probabilities(xyz, tgt, 0.0)
    assert np.allclose(uniform, 1 / n) and uniform.sum() == pytest.approx(1.0)
    p = focus_probabilities(xyz, tgt, 0.5)
    assert p.sum() == pytest.approx(1.0) and (p > 0).all()  # the uniform half keeps every point drawable
    assert p[300:310].sum() == pytest.approx(0.5 + 0.5 * 10 / n)  # all of the focused half, and their uniform share
    assert np.allclose(p[310:], 0.5 / n)  # beyond the truncation: the uniform share only
    assert np.allclose(focus_probabilities(other, tgt, 0.5), 1 / len(other))  # identical clouds: uniform
    # focus=1: only the points away from the other cloud (and within the truncation) are drawn, with replacement.
    draws = Target(xyz).sample(200, np.random.default_rng(1), p=focus_probabilities(xyz, tgt, 1.0))
    assert draws.shape == (200, 3) and np.allclose(draws[:, 2], 1.5)
    assert Target(far).sample(200, np.random.default_rng(1), p=np.full(10, 0.1)).shape == (10, 3)  # small: all of it


def test_nsfp_focus_is_checked_and_kept_out_of_the_label_config_while_off():
    assert "focus" not in NSFP().config_dict()  # earlier NSFP label stores keep their keys
    assert NSFP(focus=0.5).config_dict()["focus"] == 0.5
    for bad in (-0.1, 1.5, True, "x"):
        with pytest.raises(ValueError, match=r"\.focus must be"):
            NSFP(focus=bad)
    with pytest.raises(ValueError, match="focus needs a loss sample"):
        NSFP(focus=0.5, sample=None)
    clouds, gts = box_scene(2)
    flow = NSFP(**SMALL, max_iters=250, sample=1024, lr=8e-3, focus=0.5).fit(clouds[0], clouds[1])
    assert dynamic_epe(flow, gts[0]) < 0.15  # a fit with the option still finds the box (it moves 0.54 m)


@pytest.mark.parametrize("teacher", [NSFP, EulerFlow])
def test_steps_off_keep_the_label_config_and_on_add_their_settings(teacher):
    from dataclasses import asdict

    off = teacher().config_dict()
    assert "steps" not in off and "refine_settings" not in off  # earlier label stores keep their keys
    assert off == {k: v for k, v in asdict(teacher().config).items() if k not in ("steps", "min_steps", "focus")}
    on = teacher(steps=True).config_dict()
    assert on["steps"] is True and "refine_settings" in on and "gate_settings" in on
    assert teacher(**on).config_dict() == on  # a stored config builds the same teacher
    with pytest.raises(ValueError, match=r"\.steps must be"):
        teacher(steps="yes")


def test_nsfp_with_steps_runs_the_runtime_steps_on_its_output(monkeypatch):
    from flowkit.train.teachers import nsfp

    calls = []

    def spy(a, b, motion):
        calls.append((len(a), len(b)))
        return np.zeros_like(motion)

    monkeypatch.setattr(nsfp, "runtime_steps", spy)
    clouds, _ = box_scene(2, n_bg=200, n_box=50)
    pc0 = clouds[0].copy()
    pc0[3] = np.nan
    flow = NSFP(**SMALL, max_iters=3, sample=256, steps=True).fit(pc0, clouds[1])
    assert calls == [(len(pc0) - 1, len(clouds[1]))]  # finite rows of both clouds
    assert np.isnan(flow[3]).all() and np.array_equal(np.delete(flow, 3, axis=0), np.zeros((len(pc0) - 1, 3)))


def test_runtime_steps_leave_motion_below_the_floor_to_the_gate_and_search(monkeypatch):
    import flowkit.runtime.steps
    from flowkit.train.teachers.prior import STEPS_MIN_MOTION_M, runtime_steps

    seen = []
    monkeypatch.setattr(flowkit.runtime.steps, "after_network", lambda a, b, m, *rest: (seen.append(m.copy()) or m, 0, 0))
    pts = np.zeros((3, 3))
    motion = np.array([[0.9 * STEPS_MIN_MOTION_M, 0, 0], [0, 1.1 * STEPS_MIN_MOTION_M, 0], [0.5, 0.5, 0]], np.float32)
    out = runtime_steps(pts, pts, motion)
    assert np.array_equal(seen[0], [[0, 0, 0], motion[1], motion[2]]) and np.array_equal(out, seen[0])
    assert motion[0, 0] > 0  # the caller's array is not modified
    assert EulerFlow(steps=True).config_dict()["steps_min_motion_m"] == STEPS_MIN_MOTION_M


def test_best_keeper_restores_best_weights_and_stops():
    net = mlp(3, 4, 1)
    keeper = BestKeeper(net, patience=2, min_delta=0.0)
    assert not keeper.update(1.0)
    best = {k: v.clone() for k, v in net.state_dict().items()}
    for p in net.parameters():
        p.data += 1.0
    assert not keeper.update(2.0)
    assert keeper.update(3.0)  # two updates without improvement
    keeper.restore()
    assert all(torch.equal(best[k], v) for k, v in net.state_dict().items())


# -- EulerFlow ---------------------------------------------------------------------
def test_euler_steps_advance_time():
    ef = EulerFlow(**SMALL)
    ef.times_ = np.linspace(-1, 1, 5, dtype=np.float32)
    seen = []

    def field(inp):
        seen.append((float(inp[0, 3]), float(inp[0, 4])))
        return torch.ones(len(inp), 3)

    ef.net_ = field
    tr = ef.track(np.zeros((2, 3), np.float32), 1, 4)
    assert tr.shape == (4, 2, 3) and np.allclose(tr[-1], 3.0)
    assert seen == [(pytest.approx(-0.5), 1.0), (pytest.approx(0.0), 1.0), (pytest.approx(0.5), 1.0)]
    seen.clear()
    ef.track(np.zeros((2, 3), np.float32), 2, 0)
    assert seen == [(pytest.approx(0.0), -1.0), (pytest.approx(-0.5), -1.0)]


@pytest.fixture(scope="module")
def fitted_eulerflow():
    clouds, gts = box_scene(6, seed=2)
    ef = EulerFlow(**SMALL, max_epochs=40, patience=40, sample=512, lr=3e-3, seed=0)
    flows = ef.fit(clouds)
    return ef, clouds, gts, flows


def test_eulerflow_fits_moving_box(fitted_eulerflow):
    ef, clouds, gts, flows = fitted_eulerflow
    assert len(flows) == len(clouds) - 1
    assert all(f.shape == c.shape and f.dtype == np.float32 for f, c in zip(flows, clouds))
    epe = np.mean([dynamic_epe(f, g) for f, g in zip(flows, gts)])
    assert epe < 0.2, epe  # zero flow scores 0.54
    static = np.concatenate([np.linalg.norm(f, axis=1)[np.linalg.norm(g, axis=1) == 0] for f, g in zip(flows, gts)])
    assert np.median(static) < 0.1
    assert ef.stats_["epochs"] == len(ef.history_) and ef.history_[-1] < ef.history_[0]


def test_eulerflow_tracks_box_over_sequence(fitted_eulerflow):
    ef, clouds, gts, _ = fitted_eulerflow
    moving = np.linalg.norm(gts[0], axis=1) > 0
    start = clouds[0][moving][:40]
    tr = ef.track(start, 0, 5)
    drift = np.linalg.norm(tr[-1] - (start + 5 * BOX_V), axis=1)
    assert np.median(drift) < 0.6, drift  # the box travels 2.7 m
    back = ef.track(tr[-1], 5, 0)[-1]
    assert np.median(np.linalg.norm(back - start, axis=1)) < 0.6


def test_eulerflow_deterministic_and_validates():
    clouds, _ = box_scene(3, n_bg=200, n_box=50)
    cfg = dict(**SMALL, max_epochs=3, sample=128)
    a, b = EulerFlow(**cfg).fit(clouds), EulerFlow(**cfg).fit(clouds)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    with pytest.raises(ValueError, match="at least two"):
        EulerFlow(**cfg).fit(clouds[:1])
    with pytest.raises(ValueError, match="timestamps"):
        EulerFlow(**cfg).fit(clouds, timestamps=[0.0, 0.1])
    with pytest.raises(ValueError, match="strictly increasing"):
        EulerFlow(**cfg).fit(clouds, timestamps=[0.0, 0.2, 0.1])
    with pytest.raises(ValueError, match=r"clouds\[1\]"):
        EulerFlow(**cfg).fit([clouds[0], np.zeros((4, 2))])
    with pytest.raises(RuntimeError, match="fit"):
        EulerFlow(**cfg).track(clouds[0], 0, 1)


# -- frames in, AV2-convention labels out ------------------------------------------
class ConstantTeacher:
    """Stands in for a pair teacher: every kept point moves by ``motion`` (common frame)."""

    name = "nsfp"

    def __init__(self, motion):
        self.motion = np.asarray(motion, dtype=np.float32)

    def config_dict(self):
        return {"motion": self.motion.tolist()}

    def fit(self, pc_t, pc_t1):
        return np.tile(self.motion, (len(pc_t), 1))


def ego_frames(n=3, seed=0):
    """Frames in ego coordinates with a ground plane, a driving and turning ego."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-15, 15, (3000, 2)), rng.normal(0, 0.02, 3000)]
    objects = np.c_[rng.uniform(-10, 10, (200, 2)), rng.uniform(0.8, 2.0, 200)]
    world = np.r_[ground, objects].astype(np.float32)
    frames = []
    for t in range(n):
        pose = yaw_transform(0.05 * t, tx=1.0 * t, ty=0.2 * t)
        frames.append(SimpleNamespace(points=transform(invert_rigid(pose), world).astype(np.float32), pose=pose))
    return frames, len(ground)


def test_label_frames_converts_to_next_ego_frame():
    frames, n_ground = ego_frames()
    frames[0].points[5] = np.nan
    motion = np.array([0.3, -0.1, 0.0])
    labels = label_frames(frames, ConstantTeacher(motion))
    assert len(labels) == 2
    for t, lab in enumerate(labels):
        p = frames[t].points
        step = invert_rigid(frames[t + 1].pose) @ frames[t].pose
        ego_only = rigid_flow(step, p.astype(np.float64))
        g = lab["ground"]
        assert g[:n_ground].mean() > 0.9 and g[n_ground:].mean() < 0.1  # estimated, not given
        ok = lab["valid"]
        assert np.allclose(lab["flow"][g & ok], ego_only[g & ok], atol=1e-4)
        # Non-ground points: the common-frame motion, seen from frame t+1's ego axes.
        anchor = invert_rigid(frames[1].pose)
        R_t = (anchor @ frames[t].pose)[:3, :3]
        expected = transform(step, p + motion @ R_t) - p
        moving = ~g & ok
        assert np.allclose(lab["flow"][moving], expected[moving], atol=1e-4)
    assert not labels[0]["valid"][5] and np.isnan(labels[0]["flow"][5]).all()


@pytest.mark.parametrize("teacher", [NSFP, EulerFlow])
@pytest.mark.parametrize("field, value", [
    ("width", "x"), ("width", 0), ("depth", 2.5), ("sample", -3), ("patience", 0), ("lr", 0.0), ("lr", -1e-3),
    ("lr", float("nan")), ("min_delta", -1.0), ("ema", 1.0), ("truncate", 0), ("seed", -1), ("num_threads", 0),
    ("progress", "yes"), ("width", True)])
def test_invalid_config_is_rejected_naming_the_field(teacher, field, value):
    with pytest.raises(ValueError, match=rf"\.{field} must be"):
        teacher(**{field: value})


@pytest.mark.parametrize("teacher, field", [(NSFP, "max_iters"), (EulerFlow, "max_epochs"), (EulerFlow, "window"),
                                            (EulerFlow, "cycle_weight")])
def test_invalid_teacher_specific_config_is_rejected(teacher, field):
    with pytest.raises(ValueError, match=rf"\.{field} must be"):
        teacher(**{field: -1})


def test_valid_configs_are_kept_as_given():
    """Validation converts nothing, so the stored config (and its hash) of a valid config is unchanged."""
    from dataclasses import asdict

    from flowkit.train.teachers import EulerFlowConfig, NSFPConfig

    def stored(config):  # "steps" and the later "min_steps" and "focus" are left out while off (see the test above)
        return {k: v for k, v in asdict(config).items() if k not in ("steps", "min_steps", "focus")}

    assert NSFP(lr=1, num_threads=None).config_dict() == {**stored(NSFPConfig()), "lr": 1, "num_threads": None}
    assert EulerFlow(cycle_weight=0, ema=0).config_dict() == {**stored(EulerFlowConfig()), "cycle_weight": 0, "ema": 0}


def test_model_teacher_labels_match_the_model_on_each_pair(tmp_path):
    """A flowkit model as teacher: each pair is labelled in frame t+1, as Estimator.predict would run it."""
    pytest.importorskip("onnx")
    from random_models import cpu_model

    import flowkit
    from flowkit.train.teachers import ModelTeacher

    model = cpu_model()
    frames, _ = ego_frames()
    labels = label_frames(frames, ModelTeacher(path=str(model)))
    est = flowkit.Estimator(model, num_threads=1, static_gate=False)  # the teacher's default
    moved = 0
    for t, lab in enumerate(labels):
        step = invert_rigid(frames[t + 1].pose) @ frames[t].pose
        want = est.predict_details(frames[t].points, frames[t + 1].points, ego_motion=step)
        # Points both sides treat as non-ground (the two ground masks are computed on the same frame).
        keep = ~lab["ground"] & want.predicted & lab["valid"]
        assert keep.sum() > 100
        np.testing.assert_allclose(lab["flow"][keep], want.flow[keep], atol=1e-4)
        moved += int((np.linalg.norm(want.object_flow[keep], axis=1) > 1e-3).sum())
    assert moved > 0  # the random network moves points, so the rotation back into each frame is exercised


def test_model_teacher_config_is_checked(tmp_path):
    from flowkit.train.teachers import ModelTeacher

    with pytest.raises(ValueError, match="'path' must name"):
        ModelTeacher()
    with pytest.raises(ValueError, match="no such model file"):
        ModelTeacher(path=str(tmp_path / "missing.onnx"))
    f = tmp_path / "m.onnx"
    f.write_bytes(b"x")
    with pytest.raises(ValueError, match="not the configured"):
        ModelTeacher(path=str(f), sha256="0" * 64)
    assert ModelTeacher(path=str(f)).config_dict()["sha256"] == __import__("hashlib").sha256(b"x").hexdigest()


def test_model_teacher_with_refine_labels_as_the_refining_runtime(tmp_path):
    """``refine: true`` labels with the teachers' refinement (``LABEL_REFINE``); it is part of the label config."""
    pytest.importorskip("scipy")
    pytest.importorskip("onnx")
    from random_models import cpu_model

    import flowkit
    from flowkit.train.teachers import ModelTeacher

    model = cpu_model()
    frames, _ = ego_frames()
    src, dst = frames[0].points[:, :3], frames[1].points[:, :3]
    teacher = ModelTeacher(path=str(model), refine=True)
    from flowkit.runtime.refine import LABEL_REFINE

    want = flowkit.Estimator(model, num_threads=1, remove_ground=False, refine=LABEL_REFINE,
                             static_gate=False).predict(src, dst)
    np.testing.assert_allclose(teacher.fit(src, dst), want, atol=1e-6)
    assert teacher.config_dict()["refine"] is True
    assert ModelTeacher(path=str(model)).config_dict()["refine"] is False
    # The steps' settings are part of the label config when they run (not otherwise: older stores stay valid).
    from dataclasses import asdict

    from flowkit.runtime.refine import SEARCH_SCAN_POINTS

    settings = teacher.config_dict()["refine_settings"]
    assert {k: v for k, v in settings.items() if k != "fixed"} == {
        k: v for k, v in asdict(LABEL_REFINE).items() if k not in ("search_offset_ratio", "start_cost_ratio")}  # at inf
    assert settings["fixed"]["search_scan_points"] == SEARCH_SCAN_POINTS  # fixed settings count too
    assert "refine_settings" not in ModelTeacher(path=str(model)).config_dict()
    assert "gate_settings" not in teacher.config_dict()
    assert ModelTeacher(path=str(model), static_gate=True).config_dict()["gate_settings"] == asdict(flowkit.GateConfig())
    rebuilt = ModelTeacher(**teacher.config_dict())  # as a labelling worker rebuilds it
    assert rebuilt.config_dict() == teacher.config_dict()
    with pytest.raises(ValueError, match="refine"):
        ModelTeacher(path=str(model), refine="yes")
    # The static gate is a label setting too, off unless asked for.
    gated = ModelTeacher(path=str(model), static_gate=True)
    want = flowkit.Estimator(model, num_threads=1, remove_ground=False, refine=False).predict(src, dst)
    np.testing.assert_allclose(gated.fit(src, dst), want, atol=1e-6)
    assert gated.config_dict()["static_gate"] is True and teacher.config_dict()["static_gate"] is False
    with pytest.raises(ValueError, match="static_gate"):
        ModelTeacher(path=str(model), static_gate=1)


def test_eulerflow_min_steps_stretches_short_sequences_only():
    clouds, _ = box_scene(2, n_bg=200, n_box=50)
    cfg = dict(SMALL, sample=128, max_epochs=2, patience=100, min_delta=0.0)
    short = EulerFlow(**cfg, min_steps=20)
    short.fit(clouds)
    assert short.stats_["steps"] == 20 and short.stats_["epochs"] == 10  # 2 frames x 10 epochs
    long_clouds, _ = box_scene(12, n_bg=200, n_box=50)
    fit = EulerFlow(**cfg, min_steps=20)
    fit.fit(long_clouds)
    assert fit.stats_["epochs"] == 2  # 12 frames x 2 epochs already pass the floor
    assert "min_steps" not in EulerFlow(**cfg).config_dict()  # unset: earlier label keys stay
    assert EulerFlow(**cfg, min_steps=20).config_dict()["min_steps"] == 20
