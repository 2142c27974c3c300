"""``flowkit train-detector``: train TrackFlow's learned BEV detector (:mod:`flowkit.train.detector`).

The training itself is ``flowkit.train.detector.train``; the options live here.
Needs ``pip install "flowkit[train]"`` (torch).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from flowkit.fileutil import check_output_path

NAME = "train-detector"
HELP = ("Train TrackFlow's learned BEV detector on simulated frames with their exact boxes, "
        "and export it to ONNX (resumes in its work folder).")

EPILOG = """\
examples:
  flowkit train-detector --out work/detector --export models/detector.onnx
  flowkit train-detector --out work/small --frames 40 --steps 200 --export small.onnx

The work folder holds the rendered frames, atomic checkpoints and log.txt; the
same command again resumes from the last checkpoint (the frames are rendered
once: a folder keeps the frames it was started with). The exported file runs
with flowkit.trackflow.LearnedDetector(path); models/detector.md is the card of
the shipped one. Needs torch: pip install "flowkit[train]".
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EPILOG
    p.add_argument("--out", required=True, type=Path, help="work folder (resumes when it holds a checkpoint)")
    p.add_argument("--frames", type=int, default=800, help="sim TRAIN frames to render (default: %(default)s)")
    p.add_argument("--steps", type=int, default=2000, help="optimizer steps (default: %(default)s)")
    p.add_argument("--batch", type=int, default=8, help="frames per step (default: %(default)s)")
    p.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (default: %(default)s)")
    p.add_argument("--save-every", type=int, default=100, help="steps between checkpoints (default: %(default)s)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default: %(default)s)")
    p.add_argument("--levels", type=int, choices=(2, 3), default=2,
                   help="scales of the network; 3 adds a coarser context level (default: %(default)s, as shipped)")
    p.add_argument("--export", type=Path, help="write the trained detector to this ONNX file")


def check(args) -> None:
    """Reject options that would train nothing, naming the option (before any frame is rendered)."""
    for name in ("frames", "steps", "batch", "save_every", "threads"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.batch > args.frames:
        raise ValueError(f"--batch ({args.batch}) must be at most --frames ({args.frames})")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise ValueError(f"--lr must be a finite number > 0, got {args.lr}")
    check_output_path("--out", str(args.out), directory=True)
    check_output_path("--export", None if args.export is None else str(args.export), directory=False)


def run(args) -> int:
    check(args)
    from flowkit.train.detector import train_from_args

    train_from_args(args)
    return 0
