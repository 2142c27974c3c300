"""Detection quality of TrackFlow's detector: BEV average precision on the real AV2 detection
frame and on sim TEST frames, and its time per frame beside nearest neighbour's per pair.

    python benchmarks/detection_ap.py [--detector models/detector.onnx ...] [--sequences 12] [--frames 3]
                                      [--range 50] [--min-points 5] [--repeats 7]

Detectors: the geometric one (``GeometricDetector``, always) and each ``--detector`` ONNX file, a
learned detector (``flowkit.trackflow.learned.LearnedDetector``, its default ``min_score``).

AP is by centre distance (``flowkit.eval.detection``: thresholds 0.5, 1, 2, 4 m, 101-point
interpolation, the mean over the thresholds). Ground truth:

- real: ``$FLOWKIT_REAL_CLIPS/av2_detection_frame.npz``, one AV2 sweep with its human-labelled
  boxes (ego frame). AV2 categories map to TrackFlow labels by meta-class
  (``flowkit.trackflow.boxes.label_of_class_name``); boxes of categories in no meta-class
  (signs, bollards, cones) and boxes with fewer than ``--min-points`` points inside are ignored
  (a detection on them counts neither way);
- sim: the first ``--frames`` frames of ``--sequences`` sim TEST sequences (seeds nobody tuned
  on), with the simulator's exact boxes; boxes with fewer than ``--min-points`` points of the
  frame inside are ignored.

Only boxes and detections whose centre lies within ``--range`` m (x, y) of the sensor count.
Rows: each TrackFlow label (CAR is AV2's REGULAR_VEHICLE, LARGE_VEHICLE its other vehicles,
CYCLIST its wheeled VRUs), ``vehicle`` (CAR and LARGE_VEHICLE as one class on both sides) and
``any object`` (every detection, whatever its label, against every box of the four classes).
Coverage: per box that counts, the share of the points inside it that lie inside some detection
grown as TrackFlow grows its boxes for membership (0.2 m in length and width, 0.1 m in height),
averaged per class. AP by centre distance forgives a box that is off by half a metre or too
short; TrackFlow does not, because only the points inside a box move with it.
Time: each detector on real pair a's first sweep against nearest neighbour (scipy cKDTree,
2 workers) on pair a, all timed in turns, medians of ``--repeats``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from flowkit.eval.detection import THRESHOLDS_M, Frame, class_ap
from flowkit.trackflow.boxes import CAR, CYCLIST, LABEL_NAMES, LARGE_VEHICLE, PEDESTRIAN, UNKNOWN, Boxes

ROWS = [(LABEL_NAMES[c], [c], [c]) for c in (CAR, LARGE_VEHICLE, PEDESTRIAN, CYCLIST)] + [
    ("vehicle", [CAR, LARGE_VEHICLE], [CAR, LARGE_VEHICLE]),
    ("any object", [CAR, LARGE_VEHICLE, PEDESTRIAN, CYCLIST], [CAR, LARGE_VEHICLE, PEDESTRIAN, CYCLIST, UNKNOWN]),
]


def within(boxes: Boxes, max_range: float) -> Boxes:
    return boxes[np.flatnonzero(np.abs(boxes.params[:, :2]).max(axis=1) <= max_range)] if len(boxes) else boxes


def coverage(dets: Boxes, points: np.ndarray, gt: Boxes, ignore: np.ndarray) -> list[tuple[int, float]]:
    """``(label, share)`` per counted ground-truth box: the share of its points inside a detection
    (grown as TrackFlow's membership test grows it)."""
    xyz = np.asarray(points, np.float64)[:, :3]
    owner = gt.point_box_index(xyz) if len(gt) else np.full(len(xyz), -1)
    hit = dets.point_box_index(xyz, margin=0.2, margin_z=0.1) >= 0 if len(dets) else np.zeros(len(xyz), bool)
    n = np.bincount(owner[owner >= 0], minlength=len(gt))
    k = np.bincount(owner[(owner >= 0) & hit], minlength=len(gt))
    return [(int(gt.label[b]), k[b] / n[b]) for b in range(len(gt)) if not ignore[b] and n[b] > 0]


def real_frames(detector, max_range: float, min_points: int):
    from flowkit.data.locations import real_clips_dir
    from flowkit.trackflow.boxes import label_of_class_name

    path = real_clips_dir() / "av2_detection_frame.npz"
    if not path.exists():
        return [], []
    d = np.load(path)
    labels = np.array([label_of_class_name(c) for c in d["box_category"]], np.int64)
    gt = Boxes.from_params(d["boxes"].astype(np.float64), label=labels)
    keep = np.abs(gt.params[:, :2]).max(axis=1) <= max_range
    gt = gt[np.flatnonzero(keep)]
    ignore = (gt.label == UNKNOWN) | (d["num_interior_pts"][keep] < min_points)
    dets = within(detector(d["points"][:, :3]), max_range)
    return [Frame(dets, gt, ignore)], coverage(dets, d["points"], gt, ignore)


def sim_frames(detector, sequences: int, frames: int, max_range: float, min_points: int):
    from flowkit.sim import make_sequence, split_seeds

    out, covered = [], []
    for seed in split_seeds("test", sequences):
        for f in make_sequence(seed, frames=frames):
            gt = within(Boxes.from_sim(f.boxes, f.class_names), max_range)
            inside = gt.point_box_index(f.points[:, :3]) if len(gt) else np.zeros(0, np.int64)
            count = np.bincount(inside[inside >= 0], minlength=len(gt))
            ignore = (gt.label == UNKNOWN) | (count < min_points)
            dets = within(detector(f.points[:, :3]), max_range)
            out.append(Frame(dets, gt, ignore))
            covered += coverage(dets, f.points, gt, ignore)
    return out, covered


def _fmt(x: float) -> str:
    return "-" if np.isnan(x) else f"{x:.3f}"  # no box of the class to find


def table(frames: list[Frame]) -> list[str]:
    lines = [f"| class | AP | {' | '.join(f'AP@{t:g} m' for t in THRESHOLDS_M)} | boxes | detections |",
             "| --- | ---: |" + " ---: |" * len(THRESHOLDS_M) + " ---: | ---: |"]
    for name, labels, pred_labels in ROWS:
        r = class_ap(frames, name, labels, pred_labels=pred_labels)
        per = " | ".join(_fmt(r.per_threshold[t]) for t in THRESHOLDS_M)
        lines.append(f"| {name} | {_fmt(r.ap)} | {per} | {r.num_gt} | {r.num_pred} |")
    return lines


def coverage_line(covered: list[tuple[int, float]]) -> str:
    parts = []
    for name, labels, _ in ROWS[:5]:
        v = [share for lab, share in covered if lab in labels]
        parts.append(f"{name} {np.mean(v):.2f} ({len(v)})" if v else f"{name} -")
    return "Coverage, mean share of a box's points inside a detection (boxes): " + ", ".join(parts)


def timing(detectors: dict, repeats: int) -> list[str]:
    from flowkit.bench.timing import round_robin
    from flowkit.data.locations import labelled_pair
    from flowkit.eval.methods import build

    if not labelled_pair().exists():
        return ["timing skipped: no real pair a"]
    d = np.load(labelled_pair())
    nn = build("nn")
    calls = {name: (lambda det=det: det(d["pc0"])) for name, det in detectors.items()}
    wall, _ = round_robin({**calls, "nearest neighbour": lambda: nn(d["pc0"], d["pc1"])}, repeats=repeats)
    ref = wall["nearest neighbour"].median_ms
    lines = [f"Time on real pair a ({len(d['pc0'])} points; TrackFlow detects both frames of a pair):", "",
             "| detector | ms per frame | x nearest neighbour per pair |", "| --- | ---: | ---: |"]
    lines += [f"| {name} | {wall[name].median_ms:.1f} | {wall[name].median_ms / ref:.2f} |" for name in detectors]
    lines.append(f"| (nearest neighbour, per pair) | {ref:.1f} | 1.00 |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--detector", action="append", default=[], help="a learned detector's ONNX file (repeatable)")
    ap.add_argument("--sequences", type=int, default=12)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--range", type=float, default=50.0, dest="max_range")
    ap.add_argument("--min-points", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()

    from flowkit.bench.timing import cpu_description
    from flowkit.trackflow import GeometricDetector
    from flowkit.trackflow.learned import LearnedDetector

    print(f"CPU: {cpu_description()}")
    # The real frame is a raw sweep and the sim frames keep their ground: each detector removes it.
    detectors = {"GeometricDetector": GeometricDetector()}
    detectors.update({Path(p).name: LearnedDetector(p, num_threads=2) for p in args.detector})
    for name, detector in detectors.items():
        real, real_cover = real_frames(detector, args.max_range, args.min_points)
        if real:
            print(f"\nReal AV2 detection frame (1 sweep, {len(real[0].gt)} boxes within {args.max_range:g} m, "
                  f"{int(real[0].ignore().sum())} ignored): {name}\n")
            print("\n".join(table(real)))
            print("\n" + coverage_line(real_cover))
        else:
            print("\nreal detection frame missing: set FLOWKIT_REAL_CLIPS")
        sim, sim_cover = sim_frames(detector, args.sequences, args.frames, args.max_range, args.min_points)
        print(f"\nSim TEST: {len(sim)} frames of {args.sequences} sequences: {name}\n")
        print("\n".join(table(sim)))
        print("\n" + coverage_line(sim_cover))
    print("\n" + "\n".join(timing(detectors, args.repeats)))


if __name__ == "__main__":
    main()
