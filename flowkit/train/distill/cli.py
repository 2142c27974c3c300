"""The pipeline's command line: its options (one definition, shared with ``flowkit distill``), the
config they give, and ``main`` of ``python -m flowkit.train.distill`` and export/distill_and_export.py."""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import replace
from pathlib import Path

from flowkit.eval.evaluation import DEFAULT_REAL_PAIR
from flowkit.train import data as D
from flowkit.train.distill import pipeline
from flowkit.train.distill.config import QUICK_TEACHER_CONFIGS, TEACHER_CONFIGS, DistillConfig, log
from flowkit.train.train_loop import TrainConfig

DESCRIPTION = "Train a FastFlow3D student on teacher pseudo-labels and export it to ONNX (ZeroFlow)."


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Every option of the pipeline's command lines (``python -m flowkit.train.distill``,
    export/distill_and_export.py and ``flowkit distill``), added to ``p``."""
    from flowkit.train.student import CONFIGS

    src = p.add_mutually_exclusive_group()
    src.add_argument("--data", type=Path, help="directory of sequences (sequence format) or Argoverse 2 logs")
    src.add_argument("--sim", type=int, metavar="N", help="use N sequences of the sim train split (default 8)")
    src.add_argument("--sim-seeds", metavar="I,J,...", help="use these positions of the sim train split")
    p.add_argument("--sim-val", type=int, default=None, help="sim val sequences for validation (default 2)")
    p.add_argument("--sim-test", type=int, default=None, help="sim test sequences for evaluation (default 3)")
    p.add_argument("--frames", type=int, default=None, help=f"frames per sim sequence (default {D.SIM_FRAMES})")
    p.add_argument("--sim-style", choices=("boxes", "mesh"), default=None,
                   help="sim world for train, val and test: primitives or procedural meshes (default boxes)")
    p.add_argument("--train-fraction", type=float, default=1.0, help="use the first fraction of the train sequences")
    p.add_argument("--teacher", choices=sorted(TEACHER_CONFIGS), default="eulerflow")
    p.add_argument("--teacher-config", type=json.loads, default=None, help="JSON overrides of the teacher config")
    p.add_argument("--student", choices=sorted(CONFIGS), default="cpu",
                   help="student size (flowkit.train.student.CONFIGS; default cpu)")
    p.add_argument("--ensemble-with", type=Path, nargs="+", metavar="CHECKPOINT", default=None,
                   help="finished training checkpoints (same --student) whose students join this run's: the "
                        "exported graph outputs their mean flow (one U-Net per member)")
    p.add_argument("--init", type=Path, default=None, metavar="CHECKPOINT",
                   help="start the student from the weights of a finished training checkpoint (same --student; "
                        "WORK/checkpoints/NAME.pt of an earlier run) instead of random ones: fine-tuning on new "
                        "data or labels. The optimizer, the schedule and the step count start fresh")
    p.add_argument("--out", type=Path, default=None,
                   help="the ONNX model to write, its card beside it (default models/zeroflow.onnx; "
                        "with --quick, WORK/quick.onnx so that a smoke run leaves the shipped model alone)")
    p.add_argument("--work", type=Path, default=Path("runs/distill"), help="labels, samples, checkpoints (not the repo)")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--minutes", type=float, default=None,
                   help="training time budget: the step count is cut to what fits at the measured speed "
                        "(re-estimated every 10 steps)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--no-speed-weighting", action="store_true")
    p.add_argument("--static-threshold", type=float, metavar="MPS",
                   help="set pseudo-label vectors slower than MPS m/s to zero before the loss (default 0: off)")
    p.add_argument("--ema", type=float, metavar="DECAY",
                   help="keep a moving average of the weights with this decay per step and validate and export it; "
                        "1/(1-DECAY) should be well below the step count, e.g. 0.999 for several thousand steps "
                        "(default: off, the last step's weights)")
    aug = p.add_mutually_exclusive_group()
    aug.add_argument("--augment", action="store_true",
                     help="random rotation about z (+-180 deg, see --max-yaw) and a mirror of y with p=0.5")
    aug.add_argument("--no-augment", action="store_true", help="no rotation / mirror augmentation (the default)")
    p.add_argument("--max-yaw", type=float, metavar="DEG",
                   help="rotation range of the augmentation, +-DEG degrees (implies --augment)")
    p.add_argument("--threads", type=int, default=2, help="torch threads for training")
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="pseudo-labelling backend")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="processes rendering sim sequences and preprocessing pairs (default: one per CPU core)")
    p.add_argument("--ray-address", default=None)
    p.add_argument("--real-pair", type=Path, default=DEFAULT_REAL_PAIR)
    p.add_argument("--no-eval-teachers", action="store_true", help="skip the teacher/NSFP rows of the evaluation")
    p.add_argument("--no-icp", action="store_true")
    p.add_argument("--nsfp-stride", type=int, default=5, help="run NSFP on every k-th sim test pair (0: never)")
    p.add_argument("--no-card", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--quick", action="store_true", help="tiny data, small teacher, few steps (smoke test, <10 min)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="distill_and_export.py", description=DESCRIPTION)
    add_arguments(p)
    return p


def config_from_args(args, argv=None) -> DistillConfig:
    train = TrainConfig(num_threads=args.threads)
    out = args.out
    if out is None:
        out = Path(args.work) / "quick.onnx" if args.quick else Path("models/zeroflow.onnx")
    cfg = DistillConfig(out=out, work=args.work, data=args.data, teacher=args.teacher,
                        teacher_config=dict(TEACHER_CONFIGS[args.teacher]), student=args.student,
                        backend=args.backend, ray_address=args.ray_address, real_pair=args.real_pair,
                        eval_teachers=not args.no_eval_teachers, eval_icp=not args.no_icp, nsfp_stride=args.nsfp_stride, card=not args.no_card,
                        progress=not args.no_progress, train_fraction=args.train_fraction,
                        command=" ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv)))
    if args.quick:
        cfg = replace(cfg, sim_train=2, sim_val=1, sim_test=1, frames=4,
                      teacher_config=dict(QUICK_TEACHER_CONFIGS[args.teacher]),
                      nsfp_config=dict(QUICK_TEACHER_CONFIGS["nsfp"]), eval_icp=False)
        train = replace(train, steps=40, warmup=5, val_every=20, checkpoint_every=20)
    if args.sim is not None:
        cfg.sim_train = args.sim
    if args.sim_seeds:
        try:
            cfg.sim_train_indices = tuple(sorted({int(x) for x in args.sim_seeds.split(",")}))
        except ValueError:
            raise ValueError(f"--sim-seeds must be comma-separated integers, got {args.sim_seeds!r}") from None
        if min(cfg.sim_train_indices) < 0:
            raise ValueError(f"--sim-seeds must be >= 0, got {args.sim_seeds!r}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    for name, value in (("sim_val", args.sim_val), ("sim_test", args.sim_test), ("frames", args.frames),
                        ("workers", args.workers), ("sim_style", args.sim_style)):
        if value is not None:
            setattr(cfg, name, value)
    if args.teacher_config is not None:
        cfg.teacher_config.update(_teacher_overrides(args.teacher, args.teacher_config))
    elif args.teacher == "model":
        raise ValueError("--teacher model needs the model file: --teacher-config '{\"path\": \"M.onnx\"}'")
    overrides = {k: v for k, v in (("steps", args.steps), ("batch_size", args.batch_size), ("lr", args.lr),
                                              ("max_minutes", args.minutes)) if v is not None}
    if args.no_speed_weighting:
        overrides["speed_weighting"] = False
    if args.static_threshold is not None:
        if not args.static_threshold >= 0:
            raise ValueError(f"--static-threshold must be >= 0 m/s, got {args.static_threshold}")
        overrides["static_threshold_mps"] = args.static_threshold
    if args.ema is not None:
        if not 0 < args.ema < 1:
            raise ValueError(f"--ema must be in (0, 1), got {args.ema}")
        overrides["ema_decay"] = args.ema
    if args.max_yaw is not None:
        if args.no_augment:
            raise ValueError("--max-yaw sets the augmentation's rotation range; it cannot go with --no-augment")
        if not 0 <= args.max_yaw <= 180:
            raise ValueError(f"--max-yaw must be in [0, 180] degrees, got {args.max_yaw}")
    if args.augment or args.max_yaw is not None:
        overrides.update(max_yaw_deg=180.0 if args.max_yaw is None else args.max_yaw, flip_prob=0.5)
    elif args.no_augment:
        overrides.update(max_yaw_deg=0.0, flip_prob=0.0)
    # Checked before any data is gathered: a zero or negative value here would
    # either fail deep inside training or (--minutes) silently train nothing useful.
    for flag, key in (("--steps", "steps"), ("--batch-size", "batch_size"), ("--lr", "lr"), ("--minutes", "max_minutes")):
        if key in overrides and not overrides[key] > 0:
            raise ValueError(f"{flag} must be > 0, got {overrides[key]}")
    cfg.train = replace(train, **overrides)
    cfg.init = args.init
    if args.ensemble_with:
        missing = [str(p) for p in args.ensemble_with if not Path(p).is_file()]
        if missing:
            raise ValueError(f"--ensemble-with: no such checkpoint file(s): {missing}")
        cfg.ensemble_with = tuple(Path(p) for p in args.ensemble_with)
    if cfg.frames < 2:
        raise ValueError(f"--frames must be >= 2, got {cfg.frames}")
    if not 0 < cfg.train_fraction <= 1:
        raise ValueError(f"--train-fraction must be in (0, 1], got {cfg.train_fraction}")
    return cfg


def _teacher_overrides(teacher: str, overrides) -> dict:
    """``--teacher-config`` as given, after checking it names only fields of the teacher's config with valid values."""
    from dataclasses import fields

    from flowkit.train.teachers import EulerFlowConfig, ModelTeacherConfig, NSFPConfig

    config_class = {"eulerflow": EulerFlowConfig, "nsfp": NSFPConfig, "model": ModelTeacherConfig}[teacher]
    if not isinstance(overrides, dict):
        raise ValueError(f"--teacher-config must be a JSON object, got {type(overrides).__name__} {overrides!r}")
    known = {f.name for f in fields(config_class)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"--teacher-config: unknown field(s) {unknown} for teacher {teacher!r}; "
                         f"known: {sorted(known)}")
    try:
        config_class(**{**TEACHER_CONFIGS[teacher], **overrides})  # raises ValueError naming a bad value
    except ValueError as exc:
        raise ValueError(f"--teacher-config: {exc}") from None
    return overrides


def run_from_args(args, argv) -> dict:
    """The run that parsed ``args`` ask for; ``argv``: the command line, recorded in the model's summary."""
    cfg = config_from_args(args, argv)
    if args.quick and args.out is None:
        log(f"--quick without --out: writing the model and its card to {cfg.out}")
    return pipeline.run(cfg)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        run_from_args(args, ["python", "export/distill_and_export.py", *argv])
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"distill_and_export.py: error: {exc}", file=sys.stderr)
        return 2
    return 0
