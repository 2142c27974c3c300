"""The teacher table: NSFP and EulerFlow, with and without the runtime's steps after the network.

    python benchmarks/teacher_table.py [--split test] [--start 1] [--sequences 4] [--frames 10]
                                       [--nsfp-every 5] [--teachers nsfp eulerflow] [--config T JSON]
                                       [--pipeline]

Each sequence of the split is labelled by each teacher with the distillation pipeline's settings
(``flowkit.train.teachers.label_frames`` with ``flowkit.train.distill.TEACHER_CONFIGS``, overridden
per teacher by ``--config nsfp '{"lr": 0.003}'``) but without the steps: EulerFlow on the whole
sequence, NSFP on every ``--nsfp-every``-th pair (a fit per pair is its cost). The same labels then
go through the steps: ``runtime_steps`` of ``flowkit.train.teachers.prior`` (slow motion set to
zero, then the static gate, the rigid refinement and the search for small movers), what a teacher
with ``steps=True`` runs, here in frame t+1's coordinates on frame t's non-ground points (the
teacher option runs it in the sequence's common frame, one rigid motion away). ``--pipeline``
adds a row labelled exactly as the pipeline labels, steps inside the teacher (its fit is run
again). Every row is scored on the same pairs (those NSFP
was fitted on), non-ground points, mean Dynamic Normalized EPE and per class; EulerFlow is also
scored on all pairs. CPU seconds per frame are the teachers' own, one torch thread.

TEST seed 2000000 set EulerFlow's epoch budget (docs/teachers.md), so ``--start 1`` skips it.
Use ``--split val`` for choosing settings.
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
    """``flows`` (AV2 convention, one per pair of ``frames``) after the gate, refinement and search:
    the teachers' own ``runtime_steps``, on frame t's non-ground points in frame t+1's coordinates."""
    from flowkit.data.frame import ego_motion
    from flowkit.runtime.geometry import transform
    from flowkit.runtime.ground import ground_mask
    from flowkit.train.teachers.prior import runtime_steps

    out = []
    for t, flow in enumerate(flows):
        f0, f1 = frames[t], frames[t + 1]
        p = f0.xyz.astype(np.float64)
        a = transform(ego_motion(f0, f1), p)
        motion = np.nan_to_num(flow - (a - p)).astype(np.float32)
        keep = ~ground_mask(p)
        motion[keep] = runtime_steps(a[keep], f1.xyz[~ground_mask(f1.xyz)].astype(np.float64), motion[keep])
        out.append((a - p + motion).astype(np.float32))
    return out


def main(argv=None) -> int:
    from teachers import baseline_flows, evaluate

    from flowkit.bench import cpu_description
    from flowkit.eval.baselines import nearest_neighbor_flow, zero_flow
    from flowkit.eval.metrics import BucketedEPE
    from flowkit.sim import CLASS_NAMES, make_sequence, split_seeds
    from flowkit.train.distill import TEACHER_CONFIGS
    from flowkit.train.teachers import NSFP, EulerFlow, label_frames

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="test", choices=("train", "val", "test"))
    ap.add_argument("--start", type=int, default=1, help="skip this many sequences of the split")
    ap.add_argument("--sequences", type=int, default=4)
    ap.add_argument("--frames", type=int, default=10, help="frames per sequence")
    ap.add_argument("--nsfp-every", type=int, default=5, help="NSFP on pairs 0, k, 2k, ... of each sequence")
    ap.add_argument("--teachers", nargs="+", default=["nsfp", "eulerflow"], choices=("nsfp", "eulerflow"))
    ap.add_argument("--config", nargs=2, action="append", default=[], metavar=("TEACHER", "JSON"),
                    help="settings over the pipeline's for one teacher (repeatable)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--pipeline", action="store_true",
                    help="also a row per teacher labelled exactly as the pipeline labels (its config, steps included)")
    args = ap.parse_args(argv)
    over = {name: json.loads(text) for name, text in args.config}
    pipeline = {t: {**TEACHER_CONFIGS[t], **over.get(t, {}), "num_threads": args.threads} for t in args.teachers}
    # The raw rows are the teachers without steps; the "+ steps" rows add them here, so both show.
    cfgs = {t: {**c, "steps": False} for t, c in pipeline.items()}

    rows = {}  # name -> BucketedEPE over the NSFP pairs
    every_pair = {}  # name -> BucketedEPE over all pairs (EulerFlow, baselines)
    cpu = {t: [0.0, 0] for t in args.teachers}
    steps_cpu = [0.0, 0]

    counts = {}

    def add(table, name, frames, flows):
        evaluate(frames, flows, table.setdefault(name, BucketedEPE(CLASS_NAMES)))
        counts[id(table), name] = counts.get((id(table), name), 0) + len(flows)

    seeds = split_seeds(args.split, args.start + args.sequences)[args.start:]
    for seed in seeds:
        frames = make_sequence(seed, frames=args.frames)
        picked = list(range(0, len(frames) - 1, args.nsfp_every))

        def on_picked(flows):  # the pairs NSFP is fitted on, as (frames, flows) of 2-frame windows
            return [([frames[t], frames[t + 1]], [flows[t]]) for t in picked]

        for name, fn in (("nearest neighbour", nearest_neighbor_flow), ("zero flow", zero_flow)):
            flows = baseline_flows(frames, fn)
            for fr, fl in on_picked(flows):
                add(rows, name, fr, fl)
            add(every_pair, name, frames, flows)
        for teacher in args.teachers:
            t0 = time.process_time()
            if teacher == "eulerflow":
                flows = [lab["flow"] for lab in label_frames(frames, EulerFlow(**cfgs[teacher]))]
                cpu[teacher][1] += len(flows)
            else:
                flows = [None] * (len(frames) - 1)
                for t in picked:
                    flows[t] = label_frames(frames[t:t + 2], NSFP(**cfgs[teacher]))[0]["flow"]
                cpu[teacher][1] += len(picked)
            cpu[teacher][0] += time.process_time() - t0
            t0 = time.process_time()
            if teacher == "eulerflow":
                stepped = after_steps(frames, flows)
                steps_cpu[1] += len(flows)
                add(every_pair, "EulerFlow", frames, flows)
                add(every_pair, "EulerFlow + steps", frames, stepped)
            else:
                stepped = [None] * len(flows)
                for t in picked:
                    stepped[t] = after_steps(frames[t:t + 2], [flows[t]])[0]
                steps_cpu[1] += len(picked)
            steps_cpu[0] += time.process_time() - t0
            label = "NSFP" if teacher == "nsfp" else "EulerFlow"
            for (fr, fl), (_, st) in zip(on_picked(flows), on_picked(stepped)):
                add(rows, label, fr, fl)
                add(rows, label + " + steps", fr, st)
            if args.pipeline:
                name = f"{label}, as the pipeline labels"
                t0 = time.process_time()
                if teacher == "eulerflow":
                    piped = [lab["flow"] for lab in label_frames(frames, EulerFlow(**pipeline[teacher]))]
                    add(every_pair, name, frames, piped)
                else:
                    piped = [None] * (len(frames) - 1)
                    for t in picked:
                        piped[t] = label_frames(frames[t:t + 2], NSFP(**pipeline[teacher]))[0]["flow"]
                cpu.setdefault(name, [0.0, 0])
                cpu[name][0] += time.process_time() - t0
                cpu[name][1] += len(picked) if teacher == "nsfp" else len(piped)
                for fr, fl in on_picked(piped):
                    add(rows, name, fr, fl)
        print(f"{args.split} seed {seed} done", flush=True)

    print(f"\nCPU: {cpu_description()}; {args.split} seeds {seeds[0]}..{seeds[-1]}, {args.frames} frames each; "
          f"configs {json.dumps(cfgs)}" + (f"; pipeline configs {json.dumps(pipeline)}" if args.pipeline else ""))
    print("CPU s per labelled frame: " + ", ".join(f"{t} {c / max(n, 1):.1f}" for t, (c, n) in cpu.items())
          + f", steps after the teacher {steps_cpu[0] / max(steps_cpu[1], 1):.2f}")
    for title, table in ((f"on the NSFP pairs (every {args.nsfp_every}th)", rows), ("on every pair", every_pair)):
        print(f"\n### {title}\n")
        print("| labels | pairs | mean Dyn. Norm. EPE | CAR | OTHER_VEHICLES | PEDESTRIAN | WHEELED_VRU | static EPE (m) |")
        print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        for name, m in table.items():
            r = m.result()
            cls = [r.per_class.get(k, (None, float("nan")))[1] for k in ("CAR", "OTHER_VEHICLES", "PEDESTRIAN",
                                                                          "WHEELED_VRU")]
            print(f"| {name} | {counts[id(table), name]} | {r.mean_dynamic_norm_epe:.3f} | "
                  + " | ".join(f"{v:.3f}" for v in cls) + f" | {r.mean_static_epe:.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
