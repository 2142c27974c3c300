"""TrackFlow quality and latency.

    python benchmarks/trackflow.py quality [--split test] [--sequences 4 --frames 10 --out results.json]
                                           [--detector models/detector.onnx]
    python benchmarks/trackflow.py quality --split val --variants --sim-only
    python benchmarks/trackflow.py latency [--runs 7]

quality: per-class Bucket Normalized EPE of TrackFlow against the baselines
(zero flow, nearest neighbour, rigid ICP), on sim sequences of ``--split``
(default *test*; the parameters were tuned on *val*) with the geometric detector and with
the ground-truth boxes (the oracle upper bound), and on the real Argoverse 2
pair a with the geometric detector. TrackFlow runs pair by pair (``predict``,
a fresh tracker per pair) and as a stream (``predict_sequence``: the Kalman
filter carries velocity across frames; the flow of frame t is emitted when
frame t+1 arrives, so it is causal). ``--variants`` adds pairwise rows with
one design choice switched back through public options (GIoU association,
no far-fragment join, the old UNKNOWN speed limit, ICP refinement on the
ground-truth boxes): the ablations the TrackFlow docs quote on the val split.

latency: median per-frame time of TrackFlow's stages (detector, tracker,
flow) and of the nearest-neighbour baseline, measured in the same run, on the
real pair a and on a sim frame, then of a stream (``predict_sequence``) over a
6-frame sim sequence. Thread pools are capped at 2 (the target CPU).
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "2")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from flowkit.bench import time_calls  # noqa: E402
from flowkit.data.io import load_real_pair  # noqa: E402
from flowkit.eval import baselines  # noqa: E402
from flowkit.eval.evaluation import DEFAULT_REAL_PAIR, comparison_table, evaluate, pairs_from_frames, pairs_from_real  # noqa: E402
from flowkit.fileutil import atomic_write  # noqa: E402
from flowkit.sim import make_split  # noqa: E402
from flowkit.trackflow import GeometricDetector, PrecomputedDetector, TrackFlow  # noqa: E402
from flowkit.trackflow.boxes import UNKNOWN  # noqa: E402
from flowkit.trackflow.detection import fingerprint  # noqa: E402


class StreamFlows:
    """A method that replays the flows of ``TrackFlow.predict_sequence`` per pair."""

    def __init__(self, make_trackflow, sequences):
        self.flows, self.seconds = {}, []
        for frames in sequences:
            tf = make_trackflow(frames)
            t0 = time.perf_counter()
            flows = tf.predict_sequence([f.points for f in frames], poses=[f.pose for f in frames])
            self.seconds.append((time.perf_counter() - t0) / max(1, len(flows)))
            for f, flow in zip(frames[:-1], flows):
                self.flows[fingerprint(f.points)] = flow

    def __call__(self, pc_t, pc_t1, *, ego_motion=None):
        return self.flows[fingerprint(pc_t)]


def _oracle(frames):
    return TrackFlow(PrecomputedDetector.from_frames(frames))


def _geometric(frames=None):
    return TrackFlow()


def quality(args) -> dict:
    out = {}
    t0 = time.time()
    if args.real_only:
        return {**out, **_real_quality(args)}
    split = args.split
    seeded = list(make_split(split, args.sequences, frames=args.frames))
    sequences = [frames for _, frames in seeded]
    pairs = [p for i, frames in enumerate(sequences) for p in pairs_from_frames(frames, name=f"{split}{i}")]
    import flowkit.sim

    version = getattr(flowkit.sim, "SIM_VERSION", "?")
    seeds = [seed for seed, _ in seeded]
    print(f"sim {split} (SIM_VERSION {version}, seeds {seeds[0]}-{seeds[-1]}): {len(sequences)} sequences x "
          f"{args.frames} frames = {len(pairs)} pairs (generated in {time.time() - t0:.0f} s)", flush=True)
    out["sim_version"] = version

    # The oracle needs each sequence's boxes; one detector holds them all.
    oracle_boxes = PrecomputedDetector.from_frames([f for frames in sequences for f in frames])
    methods = {
        "zero flow": baselines.zero_flow,
        "nearest neighbour": baselines.nearest_neighbor_flow,
        "rigid ICP": baselines.icp_flow,
        "TrackFlow geometric, pairwise": TrackFlow().predict,
        "TrackFlow geometric, pairwise, cluster_members=False": TrackFlow(cluster_members=False).predict,
        "TrackFlow geometric, stream": StreamFlows(_geometric, sequences),
        "TrackFlow GT boxes, pairwise": TrackFlow(oracle_boxes).predict,
        "TrackFlow GT boxes, stream": StreamFlows(_oracle, sequences),
    }
    for path in args.detector:
        methods.update(_learned_rows(path))
    if args.variants:
        methods.update({
            "TrackFlow geometric, pairwise, metric=giou": TrackFlow(metric="giou").predict,
            "TrackFlow geometric, pairwise, far_gap=0": TrackFlow(GeometricDetector(far_gap=0)).predict,
            "TrackFlow geometric, pairwise, UNKNOWN max_speed 1.0": TrackFlow(max_speed={UNKNOWN: 1.0}).predict,
            "TrackFlow GT boxes, pairwise, refine=True": TrackFlow(oracle_boxes, refine=True).predict,
        })
    reports = []
    for name, fn in methods.items():
        r = evaluate(fn, pairs, name=name, progress=args.progress)
        if isinstance(fn, StreamFlows):  # its work happened up front
            r.seconds = list(fn.seconds)
        reports.append(r)
        print(f"  {name}: mean dynamic {r.bucketed.mean_dynamic_norm_epe:.3f}", flush=True)
    print(f"\n## sim {split} split: per-class Dynamic Normalized EPE\n")
    print(comparison_table(reports))
    for r in reports:
        if r.method.startswith("TrackFlow"):
            print(f"\n### {r.method}\n\n{r.bucketed.to_markdown()}")
            if r.size is not None:
                print(f"\nby box volume\n\n{r.size.to_markdown()}")
    out[f"sim_{split}"] = {"sequences": args.sequences, "frames": args.frames, "seeds": seeds,
                           "reports": [r.to_json() for r in reports]}
    return out if args.sim_only else {**out, **_real_quality(args)}


def _learned_rows(path) -> dict:
    """TrackFlow with a learned detector's ONNX file: its defaults for the learned detector (ICP
    refinement of box motions, cluster membership), and each of the two switched off."""
    from flowkit.trackflow.learned import LearnedDetector

    det = LearnedDetector(path, num_threads=2)
    name = Path(path).name
    return {f"TrackFlow {name}, pairwise": TrackFlow(det).predict,
            f"TrackFlow {name}, pairwise, cluster_members=False": TrackFlow(det, cluster_members=False).predict,
            f"TrackFlow {name}, pairwise, refine=False": TrackFlow(det, refine=False).predict}


def _real_quality(args) -> dict:
    out = {}
    real = Path(args.real)
    if real.exists():
        pairs = list(pairs_from_real(real))
        # Pair a is already ground-removed (see the data README): methods that
        # remove ground are run without it, and TrackFlow is shown both ways.
        methods = {
            "zero flow": baselines.zero_flow,
            "nearest neighbour": lambda a, b, ego_motion=None: baselines.nearest_neighbor_flow(
                a, b, ego_motion=ego_motion, remove_ground=False),
            "rigid ICP": lambda a, b, ego_motion=None: baselines.icp_flow(a, b, ego_motion=ego_motion, remove_ground=False),
            "TrackFlow geometric (remove_ground=False)": TrackFlow(GeometricDetector(remove_ground=False)).predict,
            "TrackFlow geometric (remove_ground=False, cluster_members=False)": TrackFlow(
                GeometricDetector(remove_ground=False), cluster_members=False).predict,
            "TrackFlow geometric (remove_ground=False, far_gap=0)": TrackFlow(
                GeometricDetector(remove_ground=False, far_gap=0)).predict,
            "TrackFlow geometric (default)": TrackFlow().predict,
        }
        for path in args.detector:
            methods.update(_learned_rows(path))
        reports = [evaluate(fn, pairs, name=name) for name, fn in methods.items()]
        print(f"\n## real pair {real.name}: per-class Dynamic Normalized EPE\n")
        print(comparison_table(reports))
        for r in reports:
            if r.method.startswith("TrackFlow"):
                print(f"\n### {r.method}\n\n{r.bucketed.to_markdown()}")
        out["real_pair_a"] = [r.to_json() for r in reports]
    else:
        print(f"real pair not found at {real}; skipped")
    return out


def _median_ms(fn, runs: int) -> float:
    timing, _ = time_calls(fn, repeats=runs, warmup=1)
    return timing.median_ms


def latency(args) -> dict:
    cases = []
    real = Path(args.real)
    if real.exists():
        d = load_real_pair(real)
        cases.append((f"real {real.stem} ({len(d['pc0'])} pts, ground-removed)", d["pc0"], d["pc1"], None,
                      dict(remove_ground=False)))
    _, frames = next(make_split("test", 1, frames=2))
    a, b = frames
    cases.append((f"sim test frame ({len(a.points)} pts, with ground)", a.points, b.points, a.ego_motion_to(b), {}))
    from flowkit.trackflow.learned import LearnedDetector

    detectors = [("geometric", lambda opts: GeometricDetector(**opts))]
    detectors += [(Path(p).name, lambda opts, p=p: LearnedDetector(p, num_threads=2)) for p in args.detector]
    out = []
    print(f"median of {args.runs} runs after a warm-up, ms per frame\n")
    print("| cloud | detector | detect | tracker | flow | TrackFlow total | nearest neighbour | ratio |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for (name, p0, p1, E, det_opts), (det_name, make) in ((c, d) for c in cases for d in detectors):
        tf = TrackFlow(make(det_opts))
        stages = {"detect": [], "track": [], "flow": []}

        def run_tf():
            tf.predict(p0, p1, ego_motion=E)
            for k in stages:
                stages[k].append(tf.last_info["timings_ms"][k])

        total = _median_ms(run_tf, args.runs)
        nn = _median_ms(lambda: baselines.nearest_neighbor_flow(p0, p1, ego_motion=E, **det_opts), args.runs)
        # predict() runs the detector and tracker on both frames; a stream pays them once per
        # frame, so the per-frame cost is one detect + one track + one flow.
        med = {k: float(np.median(v[1:])) for k, v in stages.items()}
        per_frame = sum(med.values())
        print(f"| {name} | {det_name} | {med['detect']:.0f} | {med['track']:.0f} | {med['flow']:.0f} | {per_frame:.0f} "
              f"(pair predict {total:.0f}) | {nn:.0f} | {per_frame / nn:.1f}x |")
        out.append({"case": name, "detector": det_name, "stage_ms": med, "per_frame_ms": per_frame, "predict_pair_ms": total,
                    "nearest_neighbour_ms": nn, "ratio_vs_nn": per_frame / nn, "runs": args.runs})
    return {"latency": out, "stream": _stream_latency(args, detectors)}


def _stream_latency(args, detectors, frames: int = 6) -> list:
    """Per-frame time of ``predict_sequence`` over one sim TEST sequence: what a stream pays, each
    sweep detected and clustered once (the table above times a pair's flow, which clusters both)."""
    _, seq = next(make_split("test", 1, frames=frames))
    clouds, poses = [f.points for f in seq], [f.pose for f in seq]
    pairs = list(zip(seq[:-1], seq[1:]))
    print(f"\nstream of {frames} sim TEST frames: median of {args.runs} runs after a warm-up, ms per frame\n")
    print("| detector | TrackFlow stream, per frame | nearest neighbour, per pair | ratio |")
    print("| --- | ---: | ---: | ---: |")
    nn = _median_ms(lambda: [baselines.nearest_neighbor_flow(a.points, b.points, ego_motion=a.ego_motion_to(b))
                             for a, b in pairs], args.runs) / len(pairs)
    rows = []
    for (det_name, make), members in ((d, m) for d in detectors for m in (True, False)):
        tf = TrackFlow(make({}), cluster_members=members)
        per_frame = _median_ms(lambda: tf.predict_sequence(clouds, poses=poses), args.runs) / len(pairs)
        label = det_name if members else f"{det_name}, cluster_members=False"
        print(f"| {label} | {per_frame:.0f} | {nn:.0f} | {per_frame / nn:.1f}x |")
        rows.append({"detector": det_name, "cluster_members": members, "frames": frames, "per_frame_ms": per_frame,
                     "nearest_neighbour_ms": nn, "ratio_vs_nn": per_frame / nn, "runs": args.runs})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["quality", "latency", "all"])
    ap.add_argument("--split", choices=["val", "test"], default="test",
                    help="quality: sim split (val = the one the parameters were tuned on)")
    ap.add_argument("--variants", action="store_true", help="quality: add the ablation rows (pairwise)")
    ap.add_argument("--sim-only", action="store_true", help="quality: skip the real pair")
    ap.add_argument("--sequences", type=int, default=4, help="sim sequences")
    ap.add_argument("--frames", type=int, default=10, help="frames per sim sequence")
    ap.add_argument("--runs", type=int, default=7, help="timed runs per latency case")
    ap.add_argument("--real", default=str(DEFAULT_REAL_PAIR), help="labelled real pair (.npz)")
    ap.add_argument("--out", help="write the numbers as JSON here (atomically)")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--detector", action="append", default=[],
                    help="quality and latency: add TrackFlow rows with this learned detector's ONNX file (repeatable)")
    ap.add_argument("--real-only", action="store_true", help="quality: only the real pair")
    args = ap.parse_args(argv)
    if args.out and Path(args.out).is_dir():
        ap.error(f"--out {args.out}: is a directory; give a file name")
    if args.real_only and args.sim_only:
        ap.error("--real-only and --sim-only exclude each other")
    result = {"argv": sys.argv[1:]}
    if args.what in ("quality", "all"):
        result.update(quality(args))
    if args.what in ("latency", "all"):
        result.update(latency(args))
    if args.out:
        atomic_write(args.out, json.dumps(result, indent=1).encode())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
