#!/usr/bin/env python
"""Distill a scene-flow student from unlabelled sequences and export it to ONNX (ZeroFlow).

    python export/distill_and_export.py --quick
    python export/distill_and_export.py --sim 40 --teacher eulerflow --student cpu --out models/zeroflow.onnx
    python export/distill_and_export.py --data my_logs/ --out models/my_lidar.onnx --work /data/runs/my_lidar

Every stage resumes where it stopped (run the same command again). See
docs/distillation.md; the pipeline itself is the package flowkit/train/distill/. The same
options: `flowkit distill ...` and `python -m flowkit.train.distill ...`.
"""
import sys

from flowkit.train.distill import main

if __name__ == "__main__":
    sys.exit(main())
