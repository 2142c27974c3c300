"""Teachers with and without the runtime's steps after the network, on sim VAL.

    python benchmarks/teacher_refine.py nsfp|eulerflow [--val 2] [--frames 3] [--config JSON]

Each VAL sequence is labelled by the teacher as the distillation pipeline labels it
(``flowkit.train.teachers.label_frames`` with ``flowkit.train.distill.TEACHER_CONFIGS``, plus
``--config`` overrides; NSFP pair by pair, EulerFlow on the whole sequence). The same labels then
go through the static gate, the rigid refinement and the search for small movers
(``flowkit.refine.after_network``, default settings) exactly as ``predict`` runs them on a
network's output: in frame t+1's coordinates, candidates the non-ground points of frame t.
Both are scored on the non-ground points (mean Dynamic Normalized EPE, per class), with the
teacher's and the steps' CPU seconds. VAL, not TEST: this is for choosing settings.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def after_steps(frames, flows):
    """``flows`` (AV2 convention) after the gate, the refinement and the search."""
    from flowkit.frame import ego_motion
    from flowkit.gate import GateConfig
    from flowkit.geometry import transform
    from flowkit.ground import ground_mask
    from flowkit.refine import RefineConfig, after_network

    out = []
    for t, flow in enumerate(flows):
        f0, f1 = frames[t], frames[t + 1]
        p = f0.xyz.astype(np.float64)
        a = transform(ego_motion(f0, f1), p)
        motion = np.nan_to_num(flow - (a - p)).astype(np.float32)
        b = f1.xyz[~ground_mask(f1.xyz)].astype(np.float64)
        motion, _, _ = after_network(a, b, motion, ~ground_mask(p), GateConfig(), RefineConfig(), {})
        out.append((a - p + motion).astype(np.float32))
    return out


def main(argv=None) -> int:
    from teachers import evaluate

    from flowkit.bench import cpu_description
    from flowkit.metrics import BucketedEPE
    from flowkit.sim import CLASS_NAMES, make_sequence, split_seeds
    from flowkit.train.distill import TEACHER_CONFIGS
    from flowkit.train.teachers import NSFP, EulerFlow, label_frames

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("teacher", choices=("nsfp", "eulerflow"))
    ap.add_argument("--val", type=int, default=2, help="VAL sequences")
    ap.add_argument("--frames", type=int, default=3, help="frames per sequence")
    ap.add_argument("--config", type=json.loads, default={}, help="teacher settings over the pipeline's")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    cfg = {**TEACHER_CONFIGS[args.teacher], **args.config, "num_threads": args.threads}
    scores = {"teacher": BucketedEPE(CLASS_NAMES), "teacher + gate, refinement, search": BucketedEPE(CLASS_NAMES)}
    cpu = {"teacher": 0.0, "steps": 0.0}
    pairs = 0
    for seed in split_seeds("val", args.val):
        frames = make_sequence(seed, frames=args.frames)
        t0 = time.process_time()
        if args.teacher == "eulerflow":
            flows = [lab["flow"] for lab in label_frames(frames, EulerFlow(**cfg))]
        else:
            flows = [label_frames(frames[t:t + 2], NSFP(**cfg))[0]["flow"] for t in range(len(frames) - 1)]
        cpu["teacher"] += time.process_time() - t0
        t0 = time.process_time()
        refined = after_steps(frames, flows)
        cpu["steps"] += time.process_time() - t0
        evaluate(frames, flows, scores["teacher"])
        evaluate(frames, refined, scores["teacher + gate, refinement, search"])
        pairs += len(flows)
        print(f"seed {seed}: {len(flows)} pairs", flush=True)
    print(f"\nCPU: {cpu_description()}; {args.teacher} {json.dumps(cfg)}; {args.val} VAL sequences, {pairs} pairs; "
          f"CPU s per pair: teacher {cpu['teacher'] / pairs:.1f}, steps after it {cpu['steps'] / pairs:.2f}\n")
    print("| labels | mean Dyn. Norm. EPE | CAR | OTHER_VEHICLES | PEDESTRIAN | WHEELED_VRU |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, m in scores.items():
        r = m.result()
        cls = [r.per_class.get(k, (None, float("nan")))[1] for k in ("CAR", "OTHER_VEHICLES", "PEDESTRIAN", "WHEELED_VRU")]
        print(f"| {name} | {r.mean_dynamic_norm_epe:.3f} | " + " | ".join(f"{v:.3f}" for v in cls) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
