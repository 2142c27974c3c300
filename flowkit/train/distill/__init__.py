"""ZeroFlow distillation: unlabelled sequences -> teacher pseudo-labels -> FastFlow3D student -> ONNX.

Stages (each resumes where it stopped; every long loop shows a tqdm bar):

1. gather    sequences into the sequence format under ``work/sequences``
             (sim train split, a user directory, or Argoverse 2 logs)
2. samples   the runtime's preprocessing (ego compensation, ground removal,
             crop) per labelled pair, cached under ``work/samples``
3. labels    teacher pseudo-labels through the store of
             :mod:`flowkit.train.pseudolabel` (``work/labels/<teacher>``),
             locally or on Ray
4. train     the student on the pseudo-labels (:mod:`flowkit.train.train_loop`),
             checkpoint ``work/checkpoints/<run>.pt``
5. export    ONNX with metadata and training summary, torch/onnxruntime parity checked
6. evaluate  the ONNX file on held-out sim TEST sequences and the real pair,
             next to its teacher, NSFP and the baselines (teacher outputs on
             the test data are cached in ``work/eval``)
7. card      ``<out>.md`` + ``<out>.json`` next to the model

Stage 2 runs after stage 3 for each sequence (it needs the labels); the list
above is the order of the data, not of the code.

Validation: on sim data the held-out validation sequences come from the sim
VAL split and are scored against its exact flow (a small labelled validation
set, as ZeroFlow uses AV2 val); it is only logged, never used to pick the
weights, so the shipped model is the last step's weights (or their moving
average with ``--ema``). For user data the last
sequence(s) are held out and scored against their pseudo-labels.

Modules: ``config`` (DistillConfig, the pinned teacher configs), ``labels`` (stages 1-3),
``training`` (stages 4-5), ``replay`` and ``evaluate`` (stage 6), ``summary`` (the model's
training summary), ``pipeline`` (:func:`run`, all stages), ``keys`` (the cache and resume keys)
and ``cli`` (the command line; ``python -m flowkit.train.distill``, ``flowkit distill``).
"""
from __future__ import annotations

from flowkit.train.distill.cli import add_arguments, build_parser, config_from_args, main, run_from_args
from flowkit.train.distill.config import QUICK_TEACHER_CONFIGS, TEACHER_CONFIGS, DistillConfig, student_config
from flowkit.train.distill.evaluate import cached_report, evaluate_all, latency
from flowkit.train.distill.labels import gather, label, samples_for, teacher_ground_config
from flowkit.train.distill.pipeline import run
from flowkit.train.distill.replay import (
                                          StoredFlow,
                                          on_stride,
                                          stored_method,
                                          stored_pair_method,
                                          strided_pairs,
                                          teacher_method,
)
from flowkit.train.distill.summary import code_version, portable, training_summary
from flowkit.train.distill.training import ensemble_members, export_model, load_finished, train_student

__all__ = [
    "DistillConfig", "TEACHER_CONFIGS", "QUICK_TEACHER_CONFIGS", "student_config",
    "gather", "label", "samples_for", "teacher_ground_config",
    "train_student", "load_finished", "ensemble_members", "export_model",
    "StoredFlow", "teacher_method", "stored_method", "strided_pairs", "on_stride", "stored_pair_method",
    "cached_report", "evaluate_all", "latency", "training_summary", "code_version", "portable", "run",
    "add_arguments", "build_parser", "config_from_args", "run_from_args", "main",
]
