"""Distillation pipeline: samples, augmentation, loss weights, resume, and a tiny end-to-end run."""
from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("scipy")
pytest.importorskip("tqdm")

from flowkit.runtime import preprocess as pp  # noqa: E402
from flowkit.sim import make_sequence  # noqa: E402
from flowkit.train import data as D  # noqa: E402
from flowkit.train import train_loop as L  # noqa: E402
from flowkit.train.student import CONFIGS, FastFlow3DConfig  # noqa: E402

torch.set_num_threads(1)
GRID = CONFIGS["cpu"].grid
# A 64 x 64 grid student: the same code paths as the shipped configs at a fraction of the cost.
TINY_STUDENT = FastFlow3DConfig(name="tiny", grid=pp.Grid(x_range=(-12.8, 12.8), y_range=(-12.8, 12.8),
                                                           pillar_size=(0.4, 0.4)),
                                pillar_channels=8, encoder_channels=(8, 16, 16), encoder_blocks=(1, 1, 1))
TINY_TEACHER = dict(width=32, depth=3, window=2, cycle_weight=0.01, lr=2e-3, max_epochs=4, patience=5,
                    min_delta=1e-4, sample=512, seed=0)


@pytest.fixture(scope="module")
def frames():
    return make_sequence(3, frames=3)


@pytest.fixture(scope="module")
def exact_samples(frames):
    labels = [{"flow": f.flow, "valid": np.ones(len(f.flow), bool)} for f in frames[:-1]]
    return D.samples_from_frames(frames, labels, GRID, "s")


def test_sample_target_is_object_motion_in_frame_t1(frames, exact_samples):
    """With exact labels the target is the true object motion: ~0 on static points, |v| on movers."""
    s = exact_samples[0]
    a, b = frames[0], frames[1]
    T = a.ego_motion_to(b)
    # Match sample rows back to input rows through the compensated coordinates.
    comp = pp.compensate(a.xyz, T)
    idx = {tuple(np.round(p, 4)): i for i, p in enumerate(comp)}
    rows = np.array([idx[tuple(np.round(p, 4))] for p in s.pc_t[:500]])
    R = T[:3, :3]
    want = a.flow_compensated[rows] @ R.T  # object motion rotated into frame t+1's axes
    assert np.abs(s.target[:500] - want).max() < 1e-3
    static = np.linalg.norm(a.flow_compensated, axis=1) == 0
    assert not np.any(a.is_ground[rows] & ~static[rows])
    assert len(s.pc_t1) > 1000 and np.isfinite(s.pc_t1).all()


def test_augment_moves_clouds_and_targets_together(exact_samples):
    s = exact_samples[0]
    rng = np.random.default_rng(0)
    for _ in range(4):
        a = D.augment(s, rng)
        # A linear map A applied to points and flow: A(p) + A(f) = A(p + f), and norms are kept.
        assert np.allclose(np.linalg.norm(a.target, axis=1), np.linalg.norm(s.target, axis=1), atol=1e-5)
        assert np.allclose(np.linalg.norm(a.pc_t[:, :2], axis=1), np.linalg.norm(s.pc_t[:, :2], axis=1), atol=1e-3)
        A, *_ = np.linalg.lstsq(s.pc_t[:200].astype(np.float64), a.pc_t[:200].astype(np.float64), rcond=None)
        assert np.allclose(s.target[:200] @ A, a.target[:200], atol=1e-4)
        assert np.allclose(s.pc_t1[:200] @ A, a.pc_t1[:200], atol=1e-3)
    same = D.augment(s, rng, max_yaw_deg=0.0, flip_prob=0.0)
    assert np.array_equal(same.pc_t, s.pc_t) and np.array_equal(same.target, s.target)


def test_speed_weights_follow_zeroflow_formula():
    v = np.array([[0, 0, 0], [0.05, 0, 0], [0.1, 0, 0], [1.0, 0, 0]], np.float32)  # m/frame at 10 Hz
    w = D.speed_weights(v, 10.0)
    assert np.allclose(w, [0.1, np.clip(1.8 * 0.5 - 0.8, 0.1, 1), 1.0, 1.0])


def test_static_threshold_zeroes_only_slow_label_vectors(exact_samples):
    s = exact_samples[0]
    _, target, _ = L.batch_tensors([s], GRID, True)
    _, snapped, weights = L.batch_tensors([s], GRID, True, static_threshold_mps=0.5)
    speed = torch.linalg.vector_norm(target, dim=1) * s.frame_rate_hz
    slow, fast = speed < 0.5, speed >= 0.5
    assert slow.any() and fast.any() and (target[slow] != 0).any()
    assert torch.all(snapped[slow] == 0)
    assert torch.equal(snapped[fast], target[fast])
    assert np.allclose(weights[slow].numpy(), 0.1)
    # An unlabelled (NaN) row stays unlabelled: zero target, zero weight.
    target = s.target.copy()
    target[0] = np.nan
    _, t_nan, w_nan = L.batch_tensors([D.Sample(s.pc_t, s.pc_t1, target, s.frame_rate_hz, s.name)], GRID, True,
                                      static_threshold_mps=0.5)
    row = int(np.flatnonzero(D.to_inputs(s, GRID)[0].t.point_index == 0)[0])
    assert w_nan[row] == 0 and torch.all(t_nan[row] == 0) and torch.isfinite(t_nan).all()


def test_config_hash_ignores_unset_later_fields():
    # Checkpoints made before static_threshold_mps and ema_decay existed hashed the other fields only.
    import hashlib
    from dataclasses import asdict

    base = L.TrainConfig()
    skip = ("steps", "max_minutes", "val_every", "checkpoint_every", "checkpoint_seconds", "num_threads",
            "static_threshold_mps", "ema_decay")
    # bf16 was a fixed setting then, True by default.
    old = json.dumps({"student": TINY_STUDENT.to_dict(),
                      "train": {**{k: v for k, v in asdict(base).items() if k not in skip}, "bf16": True},
                      "data": "k"}, sort_keys=True, default=str)
    assert L.config_hash(TINY_STUDENT, base, "k") == hashlib.sha256(old.encode()).hexdigest()
    for later in ({"static_threshold_mps": 0.5}, {"ema_decay": 0.99}):
        assert L.config_hash(TINY_STUDENT, base, "k") != L.config_hash(TINY_STUDENT, replace(base, **later), "k")


def test_samples_cache_round_trip_and_key(tmp_path, exact_samples):
    path = tmp_path / "s.npz"
    D.save_samples(path, exact_samples, "k1")
    back = D.load_samples(path, "k1")
    assert len(back) == len(exact_samples)
    for x, y in zip(back, exact_samples):
        assert np.array_equal(x.pc_t, y.pc_t) and np.array_equal(x.pc_t1, y.pc_t1)
        assert np.array_equal(x.target, y.target, equal_nan=True)
    assert D.load_samples(path, "other") is None  # never reused under another key
    path.write_bytes(b"broken")
    assert D.load_samples(path, "k1") is None


def test_bf16_is_chosen_by_what_the_cpu_runs_faster(tmp_path, exact_samples, monkeypatch):
    """bf16=None (the default) measures; where bfloat16 is emulated (AVX2) it stays off without timing."""
    assert L.TrainConfig().bf16 is None
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
    monkeypatch.setattr(L.time, "perf_counter", lambda: (_ for _ in ()).throw(AssertionError("timed")))
    assert L.bf16_is_faster() is False
    monkeypatch.undo()
    monkeypatch.setattr(L, "bf16_is_faster", lambda: False)
    cfg = L.TrainConfig(steps=1, batch_size=2, warmup=1, val_every=100, checkpoint_every=1, num_threads=1)
    _, summary = L.train(exact_samples, [], TINY_STUDENT, cfg, tmp_path / "a.pt", progress=False)
    assert summary["bf16_used"] is False and summary["config"]["bf16"] is None
    # A run resumes on a machine that decides otherwise: bf16 is not part of the resume key.
    assert L.config_hash(TINY_STUDENT, cfg, "d") == L.config_hash(TINY_STUDENT, replace(cfg, bf16=True), "d")


def test_training_resumes_from_checkpoint_exactly(tmp_path, exact_samples):
    cfg = L.TrainConfig(steps=3, batch_size=2, warmup=1, val_every=100, checkpoint_every=1, num_threads=1,
                        bf16=False)
    ck = tmp_path / "ck.pt"
    _, full = L.train(exact_samples, [], TINY_STUDENT, replace(cfg, steps=5), tmp_path / "full.pt", progress=False)
    L.train(exact_samples, [], TINY_STUDENT, replace(cfg, steps=5), ck, progress=False, until=3)  # "killed"
    assert torch.load(ck, weights_only=False)["state"]["step"] == 3
    _, resumed = L.train(exact_samples, [], TINY_STUDENT, replace(cfg, steps=5), ck, progress=False)
    a = torch.load(tmp_path / "full.pt", weights_only=False)
    b = torch.load(ck, weights_only=False)
    assert b["state"]["step"] == 5
    # Same data order, augmentation draws and weights as the uninterrupted run.
    assert np.allclose(a["state"]["history"], b["state"]["history"], rtol=1e-4, atol=1e-6)
    for k in a["model"]:
        assert torch.allclose(a["model"][k].float(), b["model"][k].float(), atol=1e-5), k
    with pytest.raises(ValueError, match="another"):
        L.train(exact_samples, [], TINY_STUDENT, replace(cfg, steps=5, lr=1.0), ck, progress=False)


def test_fine_tuning_starts_from_the_given_weights_and_keys_its_checkpoint(tmp_path, exact_samples):
    cfg = L.TrainConfig(steps=3, batch_size=2, warmup=1, val_every=100, checkpoint_every=1, num_threads=1, bf16=False)
    L.train(exact_samples, [], TINY_STUDENT, cfg, tmp_path / "base.pt", progress=False)
    base = torch.load(tmp_path / "base.pt", weights_only=False)["model"]
    # One step at a vanishing learning rate: the parameters stay those it started from, not random ones.
    tiny_lr = replace(cfg, steps=1, lr=1e-12)
    model, summary = L.train(exact_samples, [], TINY_STUDENT, tiny_lr, tmp_path / "ft.pt", progress=False,
                             init_weights=base, init_key="base")
    fresh, _ = L.train(exact_samples, [], TINY_STUDENT, tiny_lr, tmp_path / "fresh.pt", progress=False)
    for name, value in model.named_parameters():
        assert torch.allclose(value, base[name], atol=1e-6), name
    assert any(not torch.allclose(v, base[n], atol=1e-3) for n, v in fresh.named_parameters())
    assert summary["steps"] == 1  # the step count starts fresh
    # The starting weights are part of the checkpoint's key: another start (or none) does not resume it.
    with pytest.raises(ValueError, match="another"):
        L.train(exact_samples, [], TINY_STUDENT, tiny_lr, tmp_path / "ft.pt", progress=False)
    with pytest.raises(ValueError, match="another"):
        L.train(exact_samples, [], TINY_STUDENT, tiny_lr, tmp_path / "ft.pt", progress=False,
                init_weights=base, init_key="other")
    with pytest.raises(ValueError, match="init_key"):
        L.train(exact_samples, [], TINY_STUDENT, tiny_lr, tmp_path / "x.pt", progress=False, init_weights=base)
    assert L.config_hash(TINY_STUDENT, cfg, "d") == L.config_hash(TINY_STUDENT, cfg, "d", "")  # old keys unchanged


def test_portable_takes_this_machines_folders_out():
    from pathlib import Path

    from flowkit.train.distill import portable

    root = Path(__file__).resolve().parents[1]
    work = root / "runs" / "x"
    got = portable({"command": f"--work {work} --out {work}/m.onnx --init {root}/models/a.onnx "
                               f"--real-pair {root.parent}/shared/data/real/p.npz", "n": 3}, work)
    assert got == {"command": "--work WORK --out WORK/m.onnx --init models/a.onnx "
                              "--real-pair ../shared/data/real/p.npz", "n": 3}
    # Any other absolute path keeps its file name only; speeds and URLs are not paths.
    got = portable({"teacher": "/mnt/logs/run1/teacher.onnx", "note": "5 m/s, https://example.org/a/b"}, work)
    assert got == {"teacher": "teacher.onnx", "note": "5 m/s, https://example.org/a/b"}


def test_stored_flow_method_matches_by_cloud(frames):
    from flowkit.train.distill import StoredFlow

    m = StoredFlow("t")
    f = np.ones((len(frames[0].points), 3), np.float32)
    m.add(frames[0].points, f)
    assert m(frames[0].points.copy(), frames[1].points) is f
    with pytest.raises(KeyError):
        m(frames[1].points, frames[2].points)


def test_tiny_pipeline_end_to_end(tmp_path, real_pair_a):
    """Sim -> EulerFlow labels via the store -> student -> ONNX -> Estimator, eval and card."""
    import flowkit
    from flowkit.train.distill import DistillConfig, run

    out = tmp_path / "tiny.onnx"
    cfg = DistillConfig(
        out=out, work=tmp_path / "work", student=TINY_STUDENT, sim_train=1, sim_val=1, sim_test=1, frames=3,
        teacher_config=dict(TINY_TEACHER), eval_teachers=False, eval_icp=False, progress=False,
        train=L.TrainConfig(steps=12, batch_size=2, lr=3e-3, warmup=2, max_yaw_deg=0.0, flip_prob=0.0,
                            val_every=6, checkpoint_every=6, num_threads=1, ema_decay=0.9),
        command="test")
    res = run(cfg)
    s = res["summary"]
    assert s["training"]["loss_last"] < s["training"]["loss_first"]  # it learned something from the labels
    assert (tmp_path / "work" / "labels" / "eulerflow" / "sim-train-0000000" / "_done.json").exists()

    est = flowkit.Estimator(out, num_threads=1)
    assert est.meta.training["trained"] is True
    assert est.meta.training["teacher"]["config"]["width"] == 32
    flow = est.predict(real_pair_a["pc0"], real_pair_a["pc1"])
    assert flow.shape == real_pair_a["pc0"].shape and np.isfinite(flow).all()

    card = json.loads(out.with_suffix(".json").read_text())
    sim = {r["method"]: r for r in card["sim_test"]["reports"]}
    assert set(sim) == {"tiny (ONNX student)", "tiny (ONNX student + refine)", "zero flow", "nearest neighbour"}
    assert np.isfinite(sim["tiny (ONNX student + refine)"]["bucketed_epe"]["mean_dynamic_norm_epe"])
    real = [r["method"] for r in card["real_pair"]["reports"]]
    assert real[:2] == ["tiny (ONNX student)", "tiny (ONNX student + refine)"]
    assert sim["zero flow"]["bucketed_epe"]["mean_dynamic_norm_epe"] == pytest.approx(1.0)
    assert card["summary"]["data"]["test_sequences"] == ["sim-test-2000000"]
    # Names alone could be disjoint while the seeds overlap: check each seed lies in its split's block.
    from flowkit.sim.splits import _BLOCK, SPLITS

    for split, key in (("train", "train_sequences"), ("test", "test_sequences")):
        names = card["summary"]["data"][key]
        assert names and all(n.startswith(f"sim-{split}-") for n in names)
        seeds = [int(n.rsplit("-", 1)[1]) for n in names]
        assert all(SPLITS[split] <= s < SPLITS[split] + _BLOCK for s in seeds), (split, seeds)
    md = out.with_suffix(".md").read_text()
    assert card["sha256"][:16] in md and "Real Argoverse 2 pair" in md
    # The label-free real check: three runtime settings of the student, each with the labelled pair.
    checks = card["real_checks"]
    assert list(checks) == ["default predict", "refine=False", "network alone"]
    assert all(np.isfinite(c["pair_a"]["mean_dynamic_norm_epe"]) for c in checks.values())
    assert "## Real lidar, label-free" in md and "| network alone |" in md
    assert s["training"]["weights"] == "moving average" and "raw val EPE" in md

    # A second run resumes: labels, samples and checkpoint are reused, training does no step.
    again = run(cfg)
    assert again["summary"]["training"]["steps"] == 12
    assert again["summary"]["stage_seconds"]["pseudo-label"] < 5
    assert len(s["invocations"]) == 1 and s["invocations"][0].endswith("| test")
    assert len(again["summary"]["invocations"]) == 2  # both invocations trained (or reused) this checkpoint

    # Another run (another seed) exported together with the first run's student: one graph, their mean flow.
    from dataclasses import replace

    from flowkit.train.export import export, load_student

    first_ck = tmp_path / "work" / "checkpoints" / "tiny.pt"
    cfg2 = replace(cfg, out=tmp_path / "tiny2.onnx", train=replace(cfg.train, seed=1), ensemble_with=(first_ck,))
    both = run(cfg2)["summary"]
    assert both["ensemble"]["members"] == 2 and both["ensemble"]["others"][0]["steps"] == 12
    assert both["student"]["parameters"] == 2 * s["student"]["parameters"]
    pair = (real_pair_a["pc0"], real_pair_a["pc1"])
    alone = tmp_path / "tiny2_alone.onnx"
    export(load_student(tmp_path / "work" / "checkpoints" / "tiny2.pt"), alone)
    want = (est.predict(*pair) + flowkit.Estimator(alone, num_threads=1).predict(*pair)) / 2
    got = flowkit.Estimator(cfg2.out, num_threads=1)
    assert got.meta.members == 2
    assert np.abs(got.predict(*pair) - want).max() <= 1e-5
    md2 = cfg2.out.with_suffix(".md").read_text()
    # The card names the work directory WORK, not this machine's folder.
    assert "## Ensemble" in md2 and "`WORK/checkpoints/tiny.pt`" in md2 and "the mean of 2 `tiny` students" in md2
    assert str(tmp_path) not in md2 and str(tmp_path) not in json.dumps(got.meta.to_dict())
    # Self-training: the first run's model labels the data; EulerFlow's stored test outputs stay in the table.
    from flowkit.train.distill import gather, label

    test_seq = gather(cfg)[2]
    label(cfg, test_seq, "eulerflow", dict(TINY_TEACHER), tmp_path / "work" / "eval" / "eulerflow")
    # NSFP runs on every 2nd test pair (a tiny budget), stored one pair per entry, and every method is
    # scored again on exactly those pairs.
    from flowkit.train.distill import QUICK_TEACHER_CONFIGS

    cfg4 = replace(cfg, out=tmp_path / "tiny_self.onnx", teacher="model", teacher_config={"path": str(out)},
                   eval_teachers=True, nsfp_stride=2, nsfp_config=dict(QUICK_TEACHER_CONFIGS["nsfp"], max_iters=10),
                   real_pair=None)
    run(cfg4)
    card4 = json.loads(cfg4.out.with_suffix(".json").read_text())
    rows = {r["method"] for r in card4["sim_test"]["reports"]}
    assert {"tiny_self (ONNX student)", "model (teacher)", "eulerflow (stored)"} <= rows
    from flowkit.data.io import read_sequence

    test_name = next(iter(test_seq))
    n_pairs = len(range(0, len(read_sequence(test_seq[test_name])) - 1, 2))
    assert sorted(p.name for p in (tmp_path / "work" / "eval" / "nsfp").iterdir()) == \
        [f"{test_name}-{t:06d}" for t in range(0, 2 * n_pairs, 2)]
    subset = {r["method"]: r for r in card4["sim_test_nsfp_subset"]["reports"]}
    assert {"tiny_self (ONNX student)", "nsfp"} <= set(subset)
    assert card4["summary"]["teacher"]["config"]["path"] == out.name  # no machine path in the card
    assert "distilled from `tiny.onnx` (a flowkit model as teacher: self-training) pseudo-labels" in \
        cfg4.out.with_suffix(".md").read_text()
    assert (tmp_path / "work" / "labels" / "model" / "sim-train-0000000" / "_done.json").exists()

    # Fine-tuning: a run that starts from the first run's checkpoint records it, and says so in its card.
    cfg5 = replace(cfg, out=tmp_path / "tiny_ft.onnx", init=first_ck, train=replace(cfg.train, steps=4),
                   eval_teachers=False, nsfp_stride=0, real_pair=None)
    ft = run(cfg5)["summary"]
    assert ft["init"]["checkpoint"] == "WORK/checkpoints/tiny.pt" and ft["init"]["steps"] == 12 and ft["training"]["steps"] == 4
    assert "## Starting weights" in cfg5.out.with_suffix(".md").read_text()
    with pytest.raises(ValueError, match="--init .* this run's own checkpoint"):
        run(replace(cfg5, out=tmp_path / "tiny.onnx"))
    with pytest.raises(ValueError, match="--init: no such checkpoint"):
        run(replace(cfg5, init=tmp_path / "missing.pt"))

    # A member of another student config is refused before any work is done.
    other = replace(cfg2, out=tmp_path / "tiny3.onnx", student=replace(TINY_STUDENT, name="tiny3", head_hidden=16))
    with pytest.raises(ValueError, match="--ensemble-with: .* holds a 'tiny' student"):
        run(other)
    assert not (tmp_path / "work" / "checkpoints" / "tiny3.pt").exists()


def test_example_distills_own_unlabelled_logs(tmp_path):
    import flowkit
    from scripts import load_script

    mod = load_script("examples/distill_own_logs.py")
    out = tmp_path / "mine.onnx"
    assert mod.main(["--tiny", "--logs", str(tmp_path / "logs"), "--out", str(out)]) == 0
    est = flowkit.Estimator(out, num_threads=1)
    assert est.meta.training["data"]["validation_target"] == "pseudo-labels"
    assert len(est.meta.training["data"]["train_sequences"]) == 1  # one drive held out for validation


def test_gather_sim_rerenders_stale_cache(tmp_path):
    """A cached render from another sim version or with another frame count is rendered again."""
    from flowkit.data.io import read_manifest
    from flowkit.sim import SIM_VERSION

    path = D.gather_sim("train", 1, tmp_path, frames=2, progress=False)["sim-train-0000000"]
    manifest = read_manifest(path)
    assert manifest["meta"]["sim_version"] == SIM_VERSION and len(manifest["frames"]) == 2

    # An up-to-date cache is reused: the manifest is not rewritten.
    stamp = (path / "manifest.json").stat().st_mtime_ns
    D.gather_sim("train", 1, tmp_path, frames=2, progress=False)
    assert (path / "manifest.json").stat().st_mtime_ns == stamp

    # A manifest from an older sim version is replaced.
    manifest["meta"]["sim_version"] = SIM_VERSION - 1
    (path / "manifest.json").write_text(json.dumps(manifest))
    D.gather_sim("train", 1, tmp_path, frames=2, progress=False)
    assert read_manifest(path)["meta"]["sim_version"] == SIM_VERSION

    # A legacy manifest without meta is replaced as well.
    del manifest["meta"]
    (path / "manifest.json").write_text(json.dumps(manifest))
    D.gather_sim("train", 1, tmp_path, frames=2, progress=False)
    assert read_manifest(path)["meta"]["sim_version"] == SIM_VERSION

    # Another frame count renders again.
    D.gather_sim("train", 1, tmp_path, frames=3, progress=False)
    assert len(read_manifest(path)["frames"]) == 3


def test_gather_sim_workers_render_the_same_files(tmp_path):
    """Rendering in worker processes writes byte-identical sequences to rendering in this one,
    and renders only what is missing."""
    one = D.gather_sim("val", 2, tmp_path / "one", frames=2, progress=False)
    two = D.gather_sim("val", 2, tmp_path / "two", frames=2, progress=False, workers=2)
    assert list(one) == list(two)
    for name in one:
        files = sorted(p.name for p in one[name].iterdir())
        assert files == sorted(p.name for p in two[name].iterdir()) and len(files) == 3
        for f in files:
            assert (one[name] / f).read_bytes() == (two[name] / f).read_bytes(), (name, f)
    # a third sequence is added next to the two cached ones, which are left as they are
    stamps = {n: (p / "manifest.json").stat().st_mtime_ns for n, p in two.items()}
    three = D.gather_sim("val", 3, tmp_path / "two", frames=2, progress=False, workers=2)
    assert len(three) == 3 and all((p / "manifest.json").exists() for p in three.values())
    assert all((two[n] / "manifest.json").stat().st_mtime_ns == s for n, s in stamps.items())
    with pytest.raises(ValueError, match="workers"):
        D.gather_sim("val", 1, tmp_path / "bad", frames=2, workers=0)


def test_run_jobs_keeps_order_and_raises_what_a_worker_raised():
    import operator

    jobs = [(1, 2), (3, 4), (5, 6)]
    assert D.run_jobs(operator.add, jobs, 2) == D.run_jobs(operator.add, jobs, 1) == [3, 7, 11]
    assert D.run_jobs(operator.add, jobs, None) == [3, 7, 11]  # None: one process per core
    with pytest.raises(ZeroDivisionError):
        D.run_jobs(operator.truediv, [(1, 1), (1, 0), (2, 1)], 2)
    with pytest.raises(ValueError, match="workers"):
        D.run_jobs(operator.add, jobs, 0)


def test_preprocess_workers_give_the_same_samples(tmp_path):
    """Preprocessing in worker processes gives the samples of the one-process path, in sequence order,
    and a second call reads them from the cache."""
    from flowkit.train.distill import DistillConfig, samples_for

    seqs = D.gather_sim("val", 2, tmp_path / "seq", frames=2, progress=False)
    got = {}
    for workers in (1, 2):
        cfg = DistillConfig(work=tmp_path / f"w{workers}", workers=workers, progress=False)
        got[workers] = samples_for(cfg, seqs, None, TINY_STUDENT.grid)
    assert [s.name for s in got[1]] == [s.name for s in got[2]] and len(got[1]) == 2
    for a, b in zip(got[1], got[2]):
        assert np.array_equal(a.pc_t, b.pc_t) and np.array_equal(a.pc_t1, b.pc_t1)
        assert np.array_equal(a.target, b.target)
    files = sorted((tmp_path / "w2" / "samples" / "exact").glob("*.npz"))
    stamps = [f.stat().st_mtime_ns for f in files]
    again = samples_for(DistillConfig(work=tmp_path / "w2", workers=2, progress=False), seqs, None, TINY_STUDENT.grid)
    assert [f.stat().st_mtime_ns for f in files] == stamps and len(files) == 2
    assert all(np.array_equal(a.target, b.target) for a, b in zip(again, got[2]))


@pytest.mark.parametrize("argv, message", [
    (["--teacher-config", "[1]"], "must be a JSON object"),
    (["--teacher-config", '{"bogus": 1}'], "bogus"),
    (["--teacher", "nsfp", "--teacher-config", '{"max_epochs": 3}'], "max_epochs"),
    (["--teacher-config", '{"max_epochs": -1}'], "max_epochs"),
    (["--steps", "-5"], "--steps"), (["--steps", "0"], "--steps"), (["--batch-size", "0"], "--batch-size"),
    (["--lr", "0"], "--lr"), (["--minutes", "-1"], "--minutes"),
    (["--static-threshold", "-0.5"], "--static-threshold"), (["--max-yaw", "200"], "--max-yaw"),
    (["--max-yaw", "30", "--no-augment"], "--max-yaw"), (["--ema", "1"], "--ema"), (["--ema", "0"], "--ema"),
    (["--workers", "0"], "--workers")])
def test_distill_cli_rejects_bad_options_before_any_work(tmp_path, argv, message):
    from flowkit.train import distill

    args = distill.build_parser().parse_args(argv + ["--work", str(tmp_path / "w"), "--out", str(tmp_path / "m.onnx")])
    with pytest.raises(ValueError, match=message):
        distill.config_from_args(args)


def test_distill_main_reports_bad_input_as_exit_2(tmp_path, monkeypatch, capsys):
    from flowkit.train import distill

    base = ["--work", str(tmp_path / "w"), "--out", str(tmp_path / "m.onnx")]
    assert distill.main(["--teacher-config", "[1]", *base]) == 2
    assert "--teacher-config" in capsys.readouterr().err

    def fail(cfg):
        raise TypeError("wrong type somewhere")

    monkeypatch.setattr(distill.pipeline, "run", fail)
    assert distill.main(base) == 2
    assert "wrong type somewhere" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_distill_cli_keeps_valid_teacher_overrides(tmp_path):
    from flowkit.train import distill

    args = distill.build_parser().parse_args(["--teacher-config", '{"max_epochs": 7}', "--minutes", "2"])
    cfg = distill.config_from_args(args)
    assert cfg.teacher_config == {**distill.TEACHER_CONFIGS["eulerflow"], "max_epochs": 7}
    assert cfg.train.max_minutes == 2


@pytest.mark.parametrize("argv, out", [
    ([], "models/zeroflow.onnx"), (["--quick"], "runs/distill/quick.onnx"),
    (["--quick", "--work", "/tmp/w"], "/tmp/w/quick.onnx"), (["--quick", "--out", "m.onnx"], "m.onnx"),
    (["--out", "models/other.onnx"], "models/other.onnx")])
def test_distill_cli_quick_does_not_default_to_the_shipped_model(argv, out):
    from pathlib import Path

    from flowkit.train import distill

    cfg = distill.config_from_args(distill.build_parser().parse_args(argv))
    assert cfg.out == Path(out)


@pytest.mark.parametrize("argv, yaw, flip", [
    ([], 0.0, 0.0), (["--no-augment"], 0.0, 0.0), (["--augment"], 180.0, 0.5),
    (["--max-yaw", "30"], 30.0, 0.5), (["--augment", "--max-yaw", "15"], 15.0, 0.5)])
def test_distill_cli_augmentation_flags(argv, yaw, flip):
    from flowkit.train import distill

    cfg = distill.config_from_args(distill.build_parser().parse_args(argv))
    assert (cfg.train.max_yaw_deg, cfg.train.flip_prob) == (yaw, flip)


def test_distill_cli_offers_every_student_preset(capsys):
    from flowkit.train import distill

    for name in CONFIGS:
        cfg = distill.config_from_args(distill.build_parser().parse_args(["--student", name]))
        assert distill.student_config(cfg) == CONFIGS[name]
    assert CONFIGS["cpu-wide"].encoder_channels == tuple(2 * c for c in CONFIGS["cpu"].encoder_channels)
    assert CONFIGS["cpu-deep"].grid == CONFIGS["cpu"].grid  # the same pillar samples serve all CPU presets
    with pytest.raises(SystemExit):
        distill.build_parser().parse_args(["--student", "huge"])
    assert "invalid choice: 'huge'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--teacher model needs the model file"):
        distill.config_from_args(distill.build_parser().parse_args(["--teacher", "model"]))
    with pytest.raises(ValueError, match="no such model file"):
        distill.config_from_args(distill.build_parser().parse_args(
            ["--teacher", "model", "--teacher-config", '{"path": "/nonexistent/m.onnx"}']))
    with pytest.raises(ValueError, match="--ensemble-with: no such checkpoint"):
        distill.config_from_args(distill.build_parser().parse_args(["--ensemble-with", "/nonexistent/run.pt"]))


def test_flowkit_distill_offers_the_options_of_the_pipeline(capsys):
    from flowkit.cli import main
    from flowkit.train import distill

    with pytest.raises(SystemExit) as done:
        main(["distill", "--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: flowkit distill")
    flags = [f for a in distill.build_parser()._actions for f in a.option_strings]
    assert "--ensemble-with" in flags and [f for f in flags if f not in out] == []


def test_flowkit_distill_refuses_bad_option_values_before_any_work(tmp_path, monkeypatch, capsys):
    from flowkit.cli import main
    from flowkit.train import distill

    def train_nothing(cfg):
        raise AssertionError("the pipeline was started")

    monkeypatch.setattr(distill.pipeline, "run", train_nothing)
    base = ["distill", "--work", str(tmp_path / "w"), "--out", str(tmp_path / "m.onnx")]
    assert main([*base, "--steps", "0"]) == 2
    assert capsys.readouterr().err.strip() == "flowkit distill: error: --steps must be > 0, got 0"
    assert main([*base, "--teacher-config", '{"bogus": 1}']) == 2
    assert "flowkit distill: error: --teacher-config: unknown field(s) ['bogus']" in capsys.readouterr().err
    for bad in (["--student", "huge"], ["--steps", "many"], ["--teacher-config", "{"]):
        with pytest.raises(SystemExit) as done:
            main([*base, *bad])
        assert done.value.code == 2
        err = capsys.readouterr().err
        assert "flowkit distill: error: argument" in err and "Traceback" not in err
    assert not (tmp_path / "w").exists() and not (tmp_path / "m.onnx").exists()


def test_flowkit_distill_runs_the_config_of_the_pipeline_cli(tmp_path, monkeypatch):
    from flowkit.cli import main
    from flowkit.train import distill

    seen = []
    monkeypatch.setattr(distill.pipeline, "run", lambda cfg: seen.append(cfg) or {})
    argv = ["--work", str(tmp_path / "w"), "--out", str(tmp_path / "m.onnx"), "--steps", "3", "--augment"]
    assert main(["distill", *argv]) == 0
    (cfg,) = seen
    want = distill.config_from_args(distill.build_parser().parse_args(argv), ["flowkit", "distill", *argv])
    assert cfg == want and cfg.train.steps == 3 and cfg.command == "flowkit distill " + " ".join(argv)


def test_the_flowkit_parser_leaves_torch_unimported():
    import subprocess
    import sys

    code = "import sys, flowkit.cli as c; c.build_parser(); print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == "False", done.stdout + done.stderr


def test_python_m_flowkit_train_distill_still_works():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "flowkit.train.distill", "--steps", "0", "--work", "/nonexistent/w"],
                          capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.strip() == "distill_and_export.py: error: --steps must be > 0, got 0"


def test_latency_fallback_uses_a_test_split_scene(tmp_path, monkeypatch):
    import flowkit.sim
    from flowkit.sim import split_seeds
    from flowkit.train.distill import DistillConfig, latency

    seen = []

    def record(seed, **kw):
        seen.append(seed)
        raise RuntimeError("stop here")

    monkeypatch.setattr(flowkit.sim, "make_sequence", record)
    cfg = DistillConfig(out=tmp_path / "m.onnx", work=tmp_path / "w", real_pair=None)
    with pytest.raises(RuntimeError, match="stop here"):
        latency(cfg)
    assert seen == [split_seeds("test", 1)[0]]


def test_weight_average_follows_its_decay_and_resumes(tmp_path, exact_samples):
    # decay 0.5: the average after steps 1..3 is w1, then (w1 + w2) / 2, then its mean with w3.
    cfg = L.TrainConfig(steps=3, batch_size=2, warmup=1, val_every=100, checkpoint_every=1, num_threads=1,
                        bf16=False, ema_decay=0.5)
    ck = tmp_path / "ck.pt"
    raw, avg = [], []
    for until in (1, 2, 3):  # each invocation resumes the previous one
        model, summary = L.train(exact_samples, exact_samples[:1], TINY_STUDENT, cfg, ck, progress=False, until=until,
                                 invocation=f"call {until}")
        c = torch.load(ck, weights_only=False)
        raw.append(c["model"])
        avg.append({k[len("module."):]: v for k, v in c["ema"].items() if k.startswith("module.")})
    expected = dict(raw[0])
    for w in raw[1:]:
        expected = {k: 0.5 * expected[k] + 0.5 * w[k] if w[k].is_floating_point() else w[k] for k in w}
    for k, v in expected.items():
        if v.is_floating_point():
            assert torch.allclose(avg[-1][k], v, atol=1e-6), k
    # The returned model is the average, not the last step's weights, and it is what was validated.
    returned = model.state_dict()
    name = next(k for k, v in raw[-1].items() if v.is_floating_point() and not torch.equal(v, expected[k]))
    assert torch.allclose(returned[name], expected[name], atol=1e-6)
    assert summary["weights"] == "moving average"
    v = summary["validation"][-1]
    assert v["epe"] != v["raw_epe"] and "raw_dynamic_epe" in v
    # Turning the average on or off is another run: the checkpoint is not reused, nor listed as trained by it.
    with pytest.raises(ValueError, match="another"):
        L.train(exact_samples, [], TINY_STUDENT, replace(cfg, ema_decay=0.0), ck, progress=False, invocation="other")
    assert torch.load(ck, weights_only=False)["state"]["invocations"] == ["call 1", "call 2", "call 3"]
    # A call on the finished run trains nothing but is still recorded in the checkpoint.
    _, again = L.train(exact_samples, [], TINY_STUDENT, cfg, ck, progress=False, invocation="call 4")
    assert again["steps"] == 3 and again["invocations"][-1] == "call 4"
    assert torch.load(ck, weights_only=False)["state"]["invocations"] == ["call 1", "call 2", "call 3", "call 4"]

    # The streaming export of this checkpoint uses the average too, like the one-graph export.
    from flowkit.train.export import load_student

    streamed = load_student(ck).state_dict()
    assert torch.allclose(streamed[name], expected[name], atol=1e-6)


def test_time_budget_follows_the_speed_after_a_slow_start(tmp_path, exact_samples, monkeypatch):
    # A fake clock advanced by each step's batch: seconds per step from a schedule.
    clock = {"t": 0.0, "steps": 0, "cost": None}
    real_batch = L.batch_tensors

    def timed_batch(*args, **kwargs):
        clock["t"] += clock["cost"](clock["steps"])
        clock["steps"] += 1
        return real_batch(*args, **kwargs)

    monkeypatch.setattr(L, "batch_tensors", timed_batch)
    monkeypatch.setattr(L, "time", SimpleNamespace(perf_counter=lambda: clock["t"]))
    cfg = L.TrainConfig(steps=150, batch_size=1, warmup=1, val_every=1000, checkpoint_every=1000, num_threads=1,
                        bf16=False, max_minutes=1.0)
    # The first 10 steps take 1 s each (a busy machine), the rest 0.01 s. Judged by the first 10
    # alone, the 1-minute budget fits 54 steps; at the mean speed after 30 it fits all 150.
    clock["cost"] = lambda k: 1.0 if k < 10 else 0.01
    _, summary = L.train(exact_samples, [], TINY_STUDENT, cfg, tmp_path / "ck.pt", progress=False)
    assert summary["steps"] == 150
    # A speed that cannot meet the budget still stops the run early: 0.5 s per step throughout.
    clock.update(t=0.0, steps=0, cost=lambda k: 0.5)
    _, summary = L.train(exact_samples, [], TINY_STUDENT, cfg, tmp_path / "ck2.pt", progress=False)
    assert summary["steps"] == int(0.9 * 60 / 0.5)
    # A resumed run gets the budget for its own steps, counted from where it starts.
    clock.update(t=0.0, steps=0, cost=lambda k: 0.0)
    L.train(exact_samples, [], TINY_STUDENT, replace(cfg, steps=20, max_minutes=None), tmp_path / "ck3.pt", progress=False)
    clock.update(cost=lambda k: 0.5)
    _, summary = L.train(exact_samples, [], TINY_STUDENT, replace(cfg, steps=500), tmp_path / "ck3.pt", progress=False)
    assert summary["steps"] == 20 + int(0.9 * 60 / 0.5)
