"""The training summary: what the exported model's metadata and its card say about how it was made."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from flowkit.train import data as D
from flowkit.train.distill.config import DistillConfig, student_config


def training_summary(cfg: DistillConfig, model, sequences: tuple, samples: tuple, trained: dict,
                     init=None, members=()) -> dict:
    """The summary of a trained ``model``: ``sequences`` are ``(train, val, test)`` of the gather stage,
    ``samples`` ``(train, val)``, ``trained`` the training loop's summary; ``init`` and ``members``
    the starting checkpoint and the other ensemble members, where there are any."""
    from flowkit.train.student import count_macs, count_parameters, to_tensors

    train_seq, val_seq, test_seq = sequences
    train_samples, val_samples = samples
    student_cfg = student_config(cfg)
    pair0 = D.to_inputs(val_samples[0] if val_samples else train_samples[0], student_cfg.grid)[0]
    data_summary = {
        "source": str(cfg.data) if cfg.data is not None else "flowkit.sim train split",
        "train_sequences": sorted(train_seq), "val_sequences": sorted(val_seq), "test_sequences": sorted(test_seq),
        "frames_per_sequence": cfg.frames if cfg.data is None else None,
        "train_pairs": len(train_samples), "val_pairs": len(val_samples),
        "train_points_per_pair_mean": float(np.mean([len(s.pc_t) for s in train_samples])),
        "train_fraction": cfg.train_fraction,
        "validation_target": "pseudo-labels" if cfg.data is not None else "exact sim flow (sim val split)",
    }
    summary = {
        "trained": True, "method": "ZeroFlow distillation (FastFlow3D student on teacher pseudo-labels)",
        "data": data_summary, "teacher": {"name": cfg.teacher, "config": cfg.teacher_config},
        "student": {"config": student_cfg.name, "parameters": count_parameters(model),
                    "macs_per_pair_on_val_pair": count_macs(model, to_tensors(pair0.arrays()))["total"]},
        "training": {k: v for k, v in trained.items() if k not in ("validation", "invocations")},
        "validation": trained["validation"][-1] if trained["validation"] else None,
        "command": cfg.command, "invocations": trained["invocations"], "code": code_version(),
    }
    if init is not None:
        summary["init"] = init[1]
    if members:
        summary["ensemble"] = {"members": 1 + len(members), "others": members}
    return summary


def code_version() -> dict:
    """flowkit version and the git commit of the code that ran (when it is a checkout or a snapshot)."""
    import subprocess

    import flowkit

    root = Path(flowkit.__file__).resolve().parents[1]
    commit = None
    if (root / "SNAPSHOT_COMMIT").exists():  # a copy of a commit (git archive) with this pipeline's files
        commit = (root / "SNAPSHOT_COMMIT").read_text().strip()
    else:
        try:
            commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                    timeout=10).stdout.strip() or None
        except (OSError, subprocess.SubprocessError):
            pass
    return {"flowkit_version": flowkit.__version__, "commit": commit}


def _jsonable(obj):
    """Plain JSON types (numpy scalars become floats/ints)."""
    return json.loads(json.dumps(obj, default=lambda x: x.item() if hasattr(x, "item") else str(x)))


def portable(obj, work) -> dict:
    """``obj`` (JSON-able) with this machine's folders taken out of every string, for the model's
    metadata and card: the work directory becomes ``WORK``, paths under the checkout become
    relative to it and paths beside it start with ``../``. Any other absolute path (a teacher
    model under /tmp, ``--data /mnt/logs``) is cut to its last component."""
    import flowkit

    root = Path(flowkit.__file__).resolve().parents[1]  # the checkout (flowkit/ is its package folder)
    prefixes = [(str(Path(work).resolve()), "WORK"), (str(root) + "/", ""), (str(root.parent) + "/", "../")]
    text = json.dumps(_jsonable(obj))
    for old, new in prefixes:  # longest first: the work directory may sit inside the checkout
        text = text.replace(json.dumps(old)[1:-1], json.dumps(new)[1:-1])
    # Not after a word character, a dot, a colon or a slash: "m/s", "../x" and URLs stay as they are.
    text = _ABSOLUTE.sub(lambda m: m.group(1), text)
    return json.loads(text)


_ABSOLUTE = re.compile(r"(?<![\w.:/\\])/(?:[\w.+-]+/)+([\w.+-]+)")
