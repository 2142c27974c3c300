"""Stages 4-5: the student trained on the pseudo-labels (or started from a finished run) and its ONNX export."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from flowkit.train.distill.config import DistillConfig, log, student_config
from flowkit.train.distill.keys import file_digest
from flowkit.train.train_loop import load_checkpoint


def train_student(cfg: DistillConfig, train_samples, val_samples, data_key: str, init=None):
    """Stage 4. ``init``: ``(FastFlow3D, info)`` of :func:`load_finished` to start from, or None."""
    from flowkit.train.train_loop import train

    student = student_config(cfg)
    ckpt = Path(cfg.work) / "checkpoints" / f"{cfg.run_name}.pt"
    log_path = Path(cfg.work) / "checkpoints" / f"{cfg.run_name}.val.jsonl"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    if not ckpt.exists():
        log_path.unlink(missing_ok=True)  # a fresh run: lines left by an earlier run under this name are not its own

    def log_validation(v):
        log("validation " + ", ".join(f"{k}={v[k]:.4g}" if isinstance(v[k], float) else f"{k}={v[k]}" for k in v))
        with open(log_path, "a") as fh:
            fh.write(json.dumps({k: float(x) if isinstance(x, (np.floating, float)) else x for k, x in v.items()}) + "\n")

    # The checkpoint keeps every invocation that trained it (a run may be resumed or extended).
    invocation = f"{time.strftime('%Y-%m-%d %H:%M:%S')} | {cfg.command}"
    start = {} if init is None else {"init_weights": init[0].state_dict(), "init_key": init[1]["sha256"]}
    return train(train_samples, val_samples, student, cfg.train, ckpt, data_key=data_key,
                 progress=cfg.progress, log=log_validation, invocation=invocation, **start)


def load_finished(path, student_cfg, flag: str) -> tuple:
    """The student of a finished training checkpoint and a summary of it: ``(FastFlow3D, info)``.

    A checkpoint of another student config than ``student_cfg`` is refused
    (``flag`` names the option in the error). A checkpoint trained with a
    moving average gives the average, as its own export would.
    """
    from flowkit.train.export.stream import student_from_checkpoint

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{flag}: no such checkpoint file: {path}")
    try:
        ck = load_checkpoint(path)
        student = student_from_checkpoint(ck, path)
    except ValueError as exc:
        raise ValueError(f"{flag}: {exc}") from None
    if student.cfg != student_cfg:
        raise ValueError(f"{flag}: {path} holds a {student.cfg.name!r} student "
                         f"({student.cfg.to_dict()}), not this run's {student_cfg.name!r} ({student_cfg.to_dict()})")
    state = ck.get("state") or {}  # exported-weights files carry no training state
    info = {"checkpoint": str(path), "sha256": file_digest(path)[:16], "steps": state.get("step"),
            "weights": "moving average" if ck.get("ema") else "last step",
            "train_config": ck.get("train"), "invocations": state.get("invocations", [])}
    return student, info


def ensemble_members(checkpoints, student_cfg) -> tuple:
    """The students of ``checkpoints`` and a summary of each: ``([FastFlow3D], [info])``.

    Loaded before any work, so a member of another config than ``student_cfg`` is refused up front.
    """
    loaded = [load_finished(p, student_cfg, "--ensemble-with") for p in checkpoints]
    return [m for m, _ in loaded], [i for _, i in loaded]


def export_model(cfg: DistillConfig, model, summary: dict, test_seq: dict) -> dict:
    """Stage 5: ``model`` to ``cfg.out`` with ``summary`` in its metadata, parity checked on the real pair
    (or the first test pair); returns the model's metadata."""
    from flowkit.train.export.onnx import export

    verify = cfg.real_pair if cfg.real_pair is not None and Path(cfg.real_pair).exists() else None
    if verify is None and test_seq:
        from flowkit.data.io import read_sequence

        frames = read_sequence(next(iter(test_seq.values())))
        verify = (frames[0].points[:, :3], frames[1].points[:, :3])
    meta = export(model, cfg.out, name=cfg.run_name, training_summary=summary, verify_with=verify)
    os.chmod(cfg.out, 0o644)
    return meta
