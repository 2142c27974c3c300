"""How good a teacher's pseudo-labels are on the sim sequences of a distillation work directory.

    python benchmarks/label_quality.py --work WORK [--teacher eulerflow] [--worst 10]

Sim sequences carry their exact flow, so the labels the student trains on can
be scored against it (this is a diagnostic only: training never sees the exact
flow of the train split). Per sequence: the mean end-point error of the labels
over all labelled points and over moving points (exact flow minus the ego
motion faster than 0.5 m/s), and one figure that needs no exact flow: the
median speed of the labels once the ego motion is taken out. Most points of
a street are static, so a median far above zero flags a sequence whose
labels move the static world (a teacher failure a label-free filter could
drop). Prints the summary over all sequences and the worst ones.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def sequence_errors(seq_dir: Path, label_dir: Path) -> dict:
    from flowkit.data.frame import ego_motion
    from flowkit.data.io import read_sequence
    from flowkit.runtime.geometry import rigid_flow
    from flowkit.train.pseudolabel import read_labels

    frames = read_sequence(seq_dir)
    labels = read_labels(label_dir)
    err_all, err_dyn, label_speed = [], [], []
    for f0, f1, lab in zip(frames[:-1], frames[1:], labels):
        rate = 1.0 / (f1.timestamp - f0.timestamp)
        ok = np.isfinite(lab["flow"]).all(axis=1) & np.isfinite(f0.flow).all(axis=1)
        err = np.linalg.norm(lab["flow"][ok] - f0.flow[ok], axis=1)
        # Object motion: the exact flow minus the flow the ego motion alone gives (frame t+1 <- frame t).
        ego = rigid_flow(ego_motion(f0, f1), f0.points[ok, :3].astype(np.float64))
        moving = np.linalg.norm(f0.flow[ok] - ego, axis=1) * rate > 0.5
        err_all.append(err)
        err_dyn.append(err[moving])
        label_speed.append(np.median(np.linalg.norm(lab["flow"][ok] - ego, axis=1)) * rate)
    all_, dyn = np.concatenate(err_all), np.concatenate(err_dyn)
    return {"pairs": len(labels), "epe": float(all_.mean()),
            "dynamic_epe": float(dyn.mean()) if len(dyn) else float("nan"),
            "median_label_speed_mps": float(np.median(label_speed))}


def _spearman(a, b) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True, type=Path, help="the distillation work directory (--work)")
    ap.add_argument("--teacher", default="eulerflow")
    ap.add_argument("--split", default="train", help="sim split whose sequences to score (default: %(default)s)")
    ap.add_argument("--worst", type=int, default=10, help="how many of the worst sequences to list")
    args = ap.parse_args(argv)
    label_root = args.work / "labels" / args.teacher
    names = sorted(p.parent.name for p in label_root.glob(f"sim-{args.split}-*/_done.json"))
    if not names:
        raise SystemExit(f"no finished {args.teacher} labels of sim-{args.split}-* under {label_root}")
    rows = {n: sequence_errors(args.work / "sequences" / n, label_root / n) for n in names}
    epe = np.array([r["epe"] for r in rows.values()])
    print(f"{len(names)} sequences labelled by {args.teacher}: label EPE against the exact flow (m), "
          f"median {np.median(epe):.3f}, mean {epe.mean():.3f}, above 0.2 m: {(epe > 0.2).sum()}")
    speed = np.array([r["median_label_speed_mps"] for r in rows.values()])
    print(f"median label speed without the ego motion (label-free): median {np.median(speed):.2f} m/s; "
          f"its rank correlation with the label EPE: {_spearman(speed, epe):.2f}")
    print("\n| sequence | pairs | label EPE (m) | label dynamic EPE (m) | median label speed, ego removed (m/s) |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for n in sorted(rows, key=lambda n: -rows[n]["epe"])[:args.worst]:
        r = rows[n]
        print(f"| {n} | {r['pairs']} | {r['epe']:.3f} | {r['dynamic_epe']:.3f} | {r['median_label_speed_mps']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
