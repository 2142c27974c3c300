"""Data scaling and recipe ablations of the distillation pipeline at one fixed step budget.

Every variant is one ``export/distill_and_export.py`` run on the same work directory, so they
share the pseudo-labels (labelled once), the sim val/test sequences and the real pair; only
the train fraction or one recipe switch differs, and all train the same number of steps:

    f25 / f50 / f100   the first 25 / 50 / 100 % of the labelled train sequences (default recipe:
                       no augmentation, speed-weighted EPE)
    f100_aug180        100 %, rotations within +-180 deg and a mirror of y (--augment)
    f100_aug30         100 %, rotations within +-30 deg and the mirror (--max-yaw 30)
    f100_aug10         100 %, rotations within +-10 deg and the mirror (--max-yaw 10)
    f100_flip          100 %, the mirror of y only (--max-yaw 0)
    f100_snap          100 %, label vectors below 0.5 m/s set to zero (--static-threshold 0.5)
    f100_nosw          100 %, no speed weighting (plain mean EPE)
    f25_aug180 / f50_aug180   data scaling with the +-180 deg augmentation

    python benchmarks/distill_ablation.py --work /data/runs/zf40 --sim 40 --steps 600 --out-dir /data/runs/abl
    python benchmarks/distill_ablation.py --out-dir /data/runs/abl --table-only   # tabulate finished runs

Variants run ``--jobs`` at a time, one torch thread each; a finished variant is only
re-evaluated (its checkpoint and evaluation are cached). The table is read from each run's
model card JSON: sim TEST scores (never trained on), the final validation point (sim VAL
split, exact flow) and the real pair.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

VARIANTS = {
    "f25": ["--train-fraction", "0.25"],
    "f50": ["--train-fraction", "0.5"],
    "f100": [],
    "f100_aug180": ["--augment"],
    "f100_aug30": ["--max-yaw", "30"],
    "f100_aug10": ["--max-yaw", "10"],
    "f100_flip": ["--max-yaw", "0"],
    "f100_snap": ["--static-threshold", "0.5"],
    "f100_nosw": ["--no-speed-weighting"],
    "f25_aug180": ["--train-fraction", "0.25", "--augment"],
    "f50_aug180": ["--train-fraction", "0.5", "--augment"],
}
CLASSES = ("CAR", "OTHER_VEHICLES", "PEDESTRIAN", "WHEELED_VRU")


def run_variant(name: str, extra: list, args) -> int:
    cmd = [sys.executable, "export/distill_and_export.py", "--sim", str(args.sim), "--work", str(args.work),
           "--steps", str(args.steps), "--threads", "1", "--no-progress", "--no-eval-teachers", "--no-icp",
           "--out", str(Path(args.out_dir) / f"{name}.onnx"), *extra]
    if args.real_pair:
        cmd += ["--real-pair", args.real_pair]
    log = Path(args.out_dir) / f"{name}.log"
    with open(log, "w") as fh:
        rc = subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=Path(__file__).resolve().parents[1])
    print(f"{name}: exit {rc} (log {log})", flush=True)
    return rc


def _student(reports):
    return next((r for r in reports if r["method"].endswith("(ONNX student)")), None)


def _cls(report, name):
    v = report["bucketed_epe"]["per_class"].get(name, {}).get("dynamic_norm_epe")
    return "-" if v is None else f"{v:.3f}"


def table(out_dir: Path, names) -> str:
    head = ("| run | train seqs (pairs) | steps | epochs | " + " | ".join(f"sim {c}" for c in CLASSES)
            + " | **sim mean Dyn. Norm. EPE** | sim Static EPE | val dyn. EPE (m) | real CAR | real OTHER_VEH. | real PED. | real mean |")
    rows = [head, "| --- |" + " ---: |" * (head.count("|") - 2)]
    for name in names:
        path = out_dir / f"{name}.json"
        if not path.exists():
            rows.append(f"| {name} | (no card) |" + " |" * (head.count("|") - 3))
            continue
        card = json.loads(path.read_text())
        s, d, tr = card["summary"], card["summary"]["data"], card["summary"]["training"]
        sim, real = _student(card["sim_test"]["reports"]), _student(card["real_pair"]["reports"])
        val = (s.get("validation") or {}).get("dynamic_epe")
        b = sim["bucketed_epe"]
        rows.append(f"| {name} | {len(d['train_sequences'])} ({d['train_pairs']}) | {tr['steps']} | {tr['epochs']:.1f} | "
                    + " | ".join(_cls(sim, c) for c in CLASSES)
                    + f" | **{b['mean_dynamic_norm_epe']:.3f}** | {b['mean_static_epe']:.4f} | "
                    + (f"{val:.4f}" if val is not None else "-") + " | "
                    + (" | ".join(_cls(real, c) for c in CLASSES[:3]) + f" | {real['bucketed_epe']['mean_dynamic_norm_epe']:.3f} |"
                       if real else "- | - | - | - |"))
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="runs/zf40", help="the pipeline's work directory (labels are shared)")
    ap.add_argument("--sim", type=int, default=40, help="sim train sequences (100 %%)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--out-dir", default="runs/ablation")
    ap.add_argument("--real-pair", default=None)
    ap.add_argument("--variants", default="f25,f50,f100,f100_aug180,f100_aug30,f100_snap", help="comma-separated subset of " + ",".join(VARIANTS))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--table-only", action="store_true")
    args = ap.parse_args(argv)
    names = [n for n in args.variants.split(",") if n]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        ap.error(f"unknown variant(s) {unknown}; known: {sorted(VARIANTS)}")
    out_dir = Path(args.out_dir)
    if not args.table_only:
        out_dir.mkdir(parents=True, exist_ok=True)
        with ThreadPoolExecutor(args.jobs) as pool:
            codes = list(pool.map(lambda n: run_variant(n, VARIANTS[n], args), names))
        if any(codes):
            print("some variants failed; see their logs", file=sys.stderr)
    print(table(out_dir, names))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
