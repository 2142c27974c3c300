"""All stages of one distillation run, in order (each resumes where it stopped)."""
from __future__ import annotations

import time
from pathlib import Path

from flowkit.train.distill.config import DistillConfig, log, student_config
from flowkit.train.distill.evaluate import evaluate_all, latency
from flowkit.train.distill.keys import digest, stored_key
from flowkit.train.distill.labels import gather, label, samples_for
from flowkit.train.distill.summary import portable, training_summary
from flowkit.train.distill.training import ensemble_members, export_model, load_finished, train_student


def run(cfg: DistillConfig) -> dict:
    """All stages; returns the summary that the model card is written from."""
    t_start = time.perf_counter()
    times = {}
    student_cfg = student_config(cfg)
    grid = student_cfg.grid

    def lap(name, t0):
        times[name] = round(time.perf_counter() - t0, 1)
        log(f"{name} done in {times[name]:.1f} s")

    others, members = ensemble_members(cfg.ensemble_with, student_cfg)
    init = None
    if cfg.init is not None:  # refused before any work
        if Path(cfg.init).resolve() == (Path(cfg.work) / "checkpoints" / f"{cfg.run_name}.pt").resolve():
            raise ValueError(f"--init {cfg.init} is this run's own checkpoint (it is rewritten as the run trains); "
                             "give this run another --out name")
        init = load_finished(cfg.init, student_cfg, "--init")
    t0 = time.perf_counter()
    train_seq, val_seq, test_seq = gather(cfg)
    overlap = set(train_seq) & (set(val_seq) | set(test_seq))
    if overlap:
        raise ValueError(f"sequences used for training and evaluation: {sorted(overlap)}")
    lap("gather", t0)

    t0 = time.perf_counter()
    label_root = Path(cfg.work) / "labels" / cfg.teacher
    label(cfg, train_seq, cfg.teacher, cfg.teacher_config, label_root)
    if cfg.data is not None:
        label(cfg, val_seq, cfg.teacher, cfg.teacher_config, label_root)
    lap("pseudo-label", t0)

    t0 = time.perf_counter()
    train_samples = samples_for(cfg, train_seq, label_root, grid)
    val_samples = samples_for(cfg, val_seq, label_root if cfg.data is not None else None, grid)
    lap("preprocess", t0)
    data_key = digest([stored_key(label_root / n) for n in train_seq])

    t0 = time.perf_counter()
    model, train_summary = train_student(cfg, train_samples, val_samples, data_key, init)
    lap("train", t0)
    if others:
        from flowkit.train.student import StudentEnsemble

        model = StudentEnsemble([model, *others])

    summary = training_summary(cfg, model, (train_seq, val_seq, test_seq), (train_samples, val_samples),
                               train_summary, init, members)
    t0 = time.perf_counter()
    summary = portable(summary, cfg.work)
    meta = export_model(cfg, model, summary, test_seq)
    lap("export", t0)

    t0 = time.perf_counter()
    results = evaluate_all(cfg, test_seq)
    lap("evaluate", t0)
    t0 = time.perf_counter()
    lat = latency(cfg)
    lap("latency", t0)
    times["total"] = round(time.perf_counter() - t_start, 1)
    summary.update({"export_check": meta.export_check, "latency": lat, "stage_seconds": times,
                    "validation_curve": train_summary["validation"]})
    if cfg.card:
        from flowkit.train.model_card import write_card

        write_card(cfg, summary, results)
    log(f"model {cfg.out} ({Path(cfg.out).stat().st_size / 1e6:.2f} MB), total {times['total']:.0f} s")
    return {"summary": summary, "results": results}
