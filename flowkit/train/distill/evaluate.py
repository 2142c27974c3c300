"""Stage 6: the exported student on held-out sim TEST sequences and the real pair, next to its teacher,
NSFP and the baselines of :mod:`flowkit.eval.methods`; the label-free real check; its latency."""
from __future__ import annotations

import hashlib
import json
import platform
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from flowkit.eval import methods
from flowkit.eval.evaluation import EvalReport
from flowkit.fileutil import atomic_write
from flowkit.train.distill.config import DistillConfig
from flowkit.train.distill.keys import digest, file_digest, stored_key
from flowkit.train.distill.labels import label
from flowkit.train.distill.replay import on_stride, stored_method, stored_pair_method, strided_pairs, teacher_method

# The registry's baselines in every table. Their keys are also their evaluation cache keys.
BASELINES = ("zero", "nn")


def cached_report(cfg: DistillConfig, tag: str, key: str, compute):
    """An EvalReport from ``work/eval/reports`` when its key matches, else computed and stored (JSON)."""
    path = Path(cfg.work) / "eval" / "reports" / f"{tag}.json"
    if path.exists():
        try:
            stored = json.loads(path.read_text())
            if stored["key"] == key:
                return EvalReport.from_json(stored["report"])
        except (ValueError, KeyError, TypeError):  # unreadable or from another version: recompute
            pass
    report = compute()
    # atomic; runs sharing a work directory may race here harmlessly
    atomic_write(path, json.dumps({"key": key, "report": report.to_json()}).encode())
    return report


def baselines(cfg: DistillConfig, *, ground_removed: bool) -> list:
    """``(row name, method, cache key)`` of the registry's baselines (ICP unless ``cfg.eval_icp`` is off)."""
    keys = BASELINES + (("icp",) if cfg.eval_icp else ())
    return [(methods.label(k), methods.build(k, threads=2, ground_removed=ground_removed), k) for k in keys]


def evaluate_all(cfg: DistillConfig, test_seq: dict) -> dict:
    """Stage 6: ``{"sim_test": [EvalReport...], "real": [EvalReport...]}`` for the model and its comparisons."""
    import flowkit
    from flowkit.data.io import read_sequence
    from flowkit.eval.evaluation import pairs_from_frames, pairs_from_real
    from flowkit.train.pseudolabel import DONE

    student_key = file_digest(cfg.out)
    # The student with the static gate alone (what it learned), and as predict runs it, with the
    # rigid refinement, so the card says what the refinement adds on the same pairs. The keys hold the
    # runtime settings, so a change of them is measured again.
    gate = asdict(flowkit.GateConfig())
    students = [(f"{cfg.run_name} (ONNX student)", methods.model(cfg.out, threads=2, refine=False),
                 digest([student_key, "gate", gate])),
                (f"{cfg.run_name} (ONNX student + refine)", methods.model(cfg.out, threads=2),
                 digest([student_key, "gate", gate, "refine", asdict(flowkit.RefineConfig())]))]
    results = {"sim_test": [], "sim_test_subset": [], "real": []}

    if test_seq:
        pairs, seq_frames = [], {}
        for name, path in test_seq.items():
            seq_frames[name] = read_sequence(path)
            pairs += list(pairs_from_frames(seq_frames[name], name=name))
        data_key = digest(sorted(digest(json.loads((Path(p) / "manifest.json").read_text())) for p in test_seq.values()))
        compared = list(students)
        if cfg.eval_teachers:
            # The teacher labels each whole test sequence (it is a sequence method) through the store.
            store = Path(cfg.work) / "eval" / cfg.teacher
            label(cfg, test_seq, cfg.teacher, cfg.teacher_config, store)
            compared.append(stored_method(f"{cfg.teacher} (teacher)", store, seq_frames))
            ref_store = Path(cfg.work) / "eval" / "eulerflow"
            if cfg.teacher == "model" and all((ref_store / n / DONE).exists() for n in test_seq):
                # Self-training: the model that labelled was itself distilled, so EulerFlow's outputs on
                # the same test data, where the work directory has them, stay the reference the student
                # is judged against. Nothing new is fitted for them.
                compared.append(stored_method("eulerflow (stored)", ref_store, seq_frames))
        compared += baselines(cfg, ground_removed=False)
        results["sim_test"] = _eval_set(cfg, "sim", pairs, compared, data_key)

        if cfg.eval_teachers and cfg.teacher != "nsfp" and cfg.nsfp_stride > 0:
            # NSFP fits every pair from scratch (minutes per pair on a shared 2-core CPU), so it runs on
            # every ``nsfp_stride``-th pair only, and all methods are scored again on that subset.
            sub = strided_pairs(seq_frames, cfg.nsfp_stride)
            store = Path(cfg.work) / "eval" / "nsfp"
            label(cfg, sub, "nsfp", cfg.nsfp_config, store)
            nsfp = stored_pair_method("nsfp", store, sub)
            sub_pairs = [p for p in pairs if on_stride(p, cfg.nsfp_stride)]
            sub_compared = compared + [("nsfp", nsfp, digest([stored_key(store / n) for n in sub]))]
            results["sim_test_subset"] = _eval_set(cfg, f"simsub{cfg.nsfp_stride}", sub_pairs, sub_compared,
                                                   digest([data_key, cfg.nsfp_stride]))

    if cfg.real_pair is not None and Path(cfg.real_pair).exists():
        real = list(pairs_from_real(cfg.real_pair))
        data_key = file_digest(cfg.real_pair)
        compared = list(students)
        if cfg.eval_teachers:
            compared.append((f"{cfg.teacher} (teacher, 2 frames)", teacher_method(cfg.teacher, cfg.teacher_config),
                             digest([cfg.teacher, cfg.teacher_config])))
            if cfg.teacher != "nsfp":
                compared.append(("nsfp", teacher_method("nsfp", cfg.nsfp_config), digest(["nsfp", cfg.nsfp_config])))
        # The real pair holds no ground: the baselines are built without their ground filter (evaluate
        # skipped it on these pairs already, so the rows and their cache keys stay what they were).
        compared += baselines(cfg, ground_removed=True)
        results["real"] = _eval_set(cfg, "real", real, compared, data_key)
    results["real_checks"] = _real_checks(cfg)
    return results


def _real_checks(cfg: DistillConfig) -> dict:
    """The label-free real-lidar check (:mod:`flowkit.eval.real_checks`) of the student, with and without
    the refinement, on the real raw pairs present, plus vehicle speeds on the labelled pair."""
    from flowkit.eval import real_checks as rc
    from flowkit.eval.evaluation import pairs_from_real

    raw = [rc.with_ego_motion(p) for p in rc.raw_pairs()]
    labelled = list(pairs_from_real(cfg.real_pair)) if cfg.real_pair is not None and Path(cfg.real_pair).exists() else None
    if not raw and not labelled:
        return {}
    out = {}
    for name, kw in (("default predict", {}), ("refine=False", {"refine": False}), ("network alone", {"refine": False, "static_gate": False})):
        out[name] = rc.check_method(lambda ground_removed, kw=kw: methods.model(
            cfg.out, threads=2, ground_removed=ground_removed, **kw), raw, labelled)
    return out


def _eval_set(cfg: DistillConfig, tag: str, pairs, compared, data_key: str) -> list:
    from flowkit.eval.evaluation import evaluate

    out = []
    for mname, fn, key in compared:
        name = f"{tag}-" + hashlib.sha1(mname.encode()).hexdigest()[:8]
        out.append(cached_report(cfg, name, digest([key, data_key]),
                                 lambda fn=fn, mname=mname: evaluate(fn, pairs, name=mname, progress=cfg.progress)))
    return out


def latency(cfg: DistillConfig, runs: int = 7) -> dict:
    """Median ``predict`` time on the real pair (or a sim pair) with 2 threads, and the NN baseline's in the same run."""
    import flowkit

    if cfg.real_pair is not None and Path(cfg.real_pair).exists():
        with np.load(cfg.real_pair) as d:
            a, b, label_ = d["pc0"], d["pc1"], Path(cfg.real_pair).name
    else:
        from flowkit.sim import make_sequence, split_seeds

        fr = make_sequence(split_seeds("test", 1)[0], frames=2)  # a test-split scene, never a training one
        a, b, label_ = fr[0].points, fr[1].points, "sim test pair"
    est = flowkit.Estimator(cfg.out, num_threads=2)
    nearest_neighbour = methods.build("nn", threads=2)
    est.predict(a, b)  # warm-up: session allocations
    times, nn_times, stages = [], [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        det = est.predict_details(a, b)
        times.append(time.perf_counter() - t0)
        stages.append(det.timings_ms)
        t0 = time.perf_counter()
        nearest_neighbour(a, b)
        nn_times.append(time.perf_counter() - t0)
    med = float(np.median(times) * 1e3)
    nn = float(np.median(nn_times) * 1e3)
    per_stage = {k: float(np.median([s[k] for s in stages])) for k in stages[0]}
    return {"data": label_, "points": int(len(a)), "threads": 2, "runs": runs, "median_ms": med,
            "nearest_neighbour_median_ms": nn, "ratio_vs_nearest_neighbour": med / nn,
            "median_ms_per_stage": per_stage,
            "machine": f"{platform.processor() or platform.machine()}, shared by other jobs while measured"}
