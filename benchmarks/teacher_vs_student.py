"""Score a distilled student next to its EulerFlow teacher on freshly rendered sim TEST sequences.

The distillation run scores the student on the test sequences it rendered and cached when it
ran; this script renders them again with the current simulator, fits the teacher with the
pipeline's own config (``flowkit.train.distill.TEACHER_CONFIGS``), and prints one Bucket
Normalized EPE table for teacher, student, nearest neighbour and zero flow.

    python benchmarks/teacher_vs_student.py [--model models/zeroflow.onnx] [--sequences 3] [--frames 10]

Teacher fits run one per process (one torch thread each), ``--jobs`` at a time.
"""
from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor


def fit_teacher(seed: int, frames: int) -> tuple:
    import torch

    from flowkit.sim import make_sequence
    from flowkit.train.distill import TEACHER_CONFIGS
    from flowkit.train.teachers import EulerFlow, label_frames

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    labels = label_frames(make_sequence(seed, frames=frames), EulerFlow(**TEACHER_CONFIGS["eulerflow"]))
    return [lab["flow"] for lab in labels], time.perf_counter() - t0


def main(argv=None) -> int:
    from flowkit.runtime.paths import default_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(default_model()))
    ap.add_argument("--sequences", type=int, default=3)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)

    import flowkit
    from flowkit.eval import baselines as B
    from flowkit.eval import evaluation as E
    from flowkit.sim import SIM_VERSION, make_sequence, split_seeds

    seeds = split_seeds("test", args.sequences)
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        fits = list(pool.map(fit_teacher, seeds, [args.frames] * len(seeds)))
    pairs, teacher_flows = [], []
    for seed, (flows, seconds) in zip(seeds, fits):
        print(f"teacher fit on sim-test-{seed}: {seconds:.0f} s wall")
        pairs += list(E.pairs_from_frames(make_sequence(seed, frames=args.frames), name=f"sim-test-{seed}"))
        teacher_flows += flows
    if len(pairs) != len(teacher_flows):
        raise RuntimeError(f"{len(pairs)} pairs but {len(teacher_flows)} teacher flows")
    replay = iter(teacher_flows)

    def teacher(pc_t, pc_t1, ego_motion=None):
        flow = next(replay)  # evaluate() visits the pairs in order
        if len(flow) != len(pc_t):
            raise RuntimeError("teacher flow does not match the pair it is scored on")
        return flow

    est = flowkit.Estimator(args.model, num_threads=2)
    methods = {"eulerflow (teacher)": teacher, "student": est.predict,
               "nearest neighbour": B.nearest_neighbor_flow, "zero flow": B.zero_flow}
    reports = E.evaluate_many(methods, pairs)
    print(f"\nsim TEST seeds {seeds[0]}..{seeds[-1]}, {args.frames} frames each, SIM_VERSION {SIM_VERSION}, "
          f"{len(pairs)} pairs; model {args.model}\n")
    print(E.comparison_table(reports))
    by = {r.method: r.bucketed.mean_dynamic_norm_epe for r in reports}
    print(f"\nstudent / teacher = {by['student'] / by['eulerflow (teacher)']:.2f}x; "
          f"student / nearest neighbour = {by['student'] / by['nearest neighbour']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
