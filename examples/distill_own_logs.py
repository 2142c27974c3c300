"""Distill a student for YOUR lidar from unlabelled logs.

What you need per sweep: the points (N, 3+) in the sensor/ego frame, the pose
(4x4, world <- ego, e.g. from your localization or odometry) and a timestamp.
No labels, no ground masks, no maps.

1. Write each drive as a sequence directory (``flowkit.data.io.write_sequence``).
2. Run the pipeline on the parent directory with ``--data``.

This example fakes "your logs" with unlabelled sweeps from the simulator so
that it runs anywhere; replace ``my_sweeps()`` with your own reader.

    python examples/distill_own_logs.py --logs /tmp/my_logs --out /tmp/my_lidar.onnx
    python examples/distill_own_logs.py --tiny ...   # a one-minute smoke run
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from flowkit.data.frame import Frame
from flowkit.data.io import write_sequence


def my_sweeps(drive: int, frames: int):
    """Yield (points, pose, timestamp) per sweep. Stand-in for your own log reader."""
    from flowkit.sim import make_sequence

    for f in make_sequence(900_000 + drive, frames=frames):  # seeds outside the sim test split
        yield f.points, f.pose, f.timestamp


def write_logs(root: Path, drives: int, frames: int) -> Path:
    for d in range(drives):
        frames_ = [Frame(points=np.asarray(p, np.float32), pose=T, timestamp=t) for p, T, t in my_sweeps(d, frames)]
        write_sequence(root / f"drive_{d:03d}", frames_)  # no labels: only points, poses, timestamps
    return root


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--logs", type=Path, default=Path("runs/my_logs"))
    p.add_argument("--out", type=Path, default=Path("runs/my_lidar.onnx"))
    p.add_argument("--work", type=Path, default=None)
    p.add_argument("--drives", type=int, default=4)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--tiny", action="store_true", help="tiny data, teacher and training (smoke run)")
    args = p.parse_args(argv)

    drives, frames = (2, 3) if args.tiny else (args.drives, args.frames)
    write_logs(args.logs, drives, frames)

    from flowkit.train.distill import main as distill

    cmd = ["--data", str(args.logs), "--out", str(args.out),
           "--work", str(args.work or args.out.with_suffix("").as_posix() + "_work"), "--no-icp"]
    if args.tiny:
        cmd += ["--quick", "--steps", "6", "--batch-size", "2", "--sim-test", "1", "--frames", "3",
                "--no-eval-teachers", "--no-progress",
                "--teacher-config", '{"width": 32, "depth": 3, "max_epochs": 3, "sample": 512}']
    return distill(cmd)


if __name__ == "__main__":
    sys.exit(main())
