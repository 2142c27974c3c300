"""Average the weights of several trained students into one and export it, to score with heldout.py.

    python benchmarks/weight_average.py A.pt B.pt --out soup.onnx
    python benchmarks/heldout.py --work WORK --models A.onnx soup.onnx A.onnx+B.onnx

The counterpart of an ensemble (the mean of the students' outputs) at a single
student's cost. It only works when the students sit in one basin of the loss,
which students trained from scratch on different data do not: for the 40- and
80-sequence students of docs/results/distillation_log.md the averaged weights score about
zero flow. BatchNorm statistics are averaged like the weights.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+", type=Path, help="training checkpoints of one student config")
    ap.add_argument("--out", required=True, type=Path, help="the .onnx file to write")
    args = ap.parse_args(argv)
    if len(args.checkpoints) < 2:
        ap.error("give at least two checkpoints")
    missing = [str(p) for p in args.checkpoints if not p.is_file()]
    if missing:
        ap.error(f"no such checkpoint file(s): {missing}")

    from flowkit.train.export import export, load_student

    students = [load_student(p) for p in args.checkpoints]
    if any(s.cfg != students[0].cfg for s in students[1:]):
        ap.error("the checkpoints hold students of different configs")
    states = [s.state_dict() for s in students]
    # Integer buffers (BatchNorm's batch counters) are not weights; the first student's are kept.
    mean = {k: sum(st[k] for st in states) / len(states) if v.is_floating_point() else v
            for k, v in states[0].items()}
    students[0].load_state_dict(mean)
    export(students[0], args.out, name=args.out.stem)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
