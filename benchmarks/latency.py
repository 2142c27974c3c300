"""Median ``Estimator.predict`` latency per model config on a real pair, with per-stage medians.

    python benchmarks/latency.py                       # both configs, random weights, real pair a
    python benchmarks/latency.py --runs 9 --threads 2
    python benchmarks/latency.py --model zeroflow=models/zeroflow.onnx --baseline zeroflow

Without ``--model`` the script exports the named student configs ("paper"
and "cpu") with random weights (needs torch; latency does not depend on the
weights). Ratios are against the baseline model measured in the same run, so
they stay meaningful on a busy machine. A second pass with one onnxruntime
thread reports process CPU time per call ("cpu ms, 1 thread"): on a shared
machine that is close to what an idle core would take, while wall time with
2 threads depends on what else runs. The functions are reusable:
``measure`` (the models in turn), ``cpu_time`` and ``format_table``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from flowkit.data.locations import real_data_dir

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PAIR = real_data_dir() / "av2_pair_a.npz"
STAGES = ("validate", "compensate", "ground", "voxelize", "network", "assemble", "total")


def load_pair(path=DEFAULT_PAIR):
    """(pc_t, pc_t1) float32 from an .npz with pc0 / pc1 (read by :func:`flowkit.data.io.load_real_pair`)."""
    from flowkit.data.io import load_real_pair

    d = load_real_pair(path)
    return d["pc0"], d["pc1"]


def parse_models(specs) -> dict:
    """{name: path} from ``--model NAME=PATH`` values; a bare PATH is named after its file stem."""
    models = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep:
            name, path = Path(spec).stem, spec
        if not name or not path:
            raise ValueError(f"--model expects NAME=PATH or PATH, got {spec!r}")
        if name in models:
            raise ValueError(f"--model name {name!r} given twice; use NAME=PATH to tell them apart")
        models[name] = path
    return models


def export_configs(names, directory, seed: int = 0) -> dict:
    """Export random-weight students of the named configs (:func:`flowkit.train.export.export_random`); returns {name: path}."""
    from flowkit.train.export import export_random

    return {name: export_random(name, Path(directory) / f"{name}.onnx", seed=seed) for name in names}


def measure(models: dict, pc_t, pc_t1, *, threads: int = 2, runs: int = 5, warmup: int = 1) -> dict:
    """Median wall ms of ``predict_details`` and median ms per stage, for each {name: onnx path}.

    Models are timed round-robin to share machine noise, and each timed call
    follows an untimed call of the same model, so it never competes with
    another model's onnxruntime threads still spinning down.
    """
    import flowkit
    from flowkit.bench import time_calls

    ests = {name: flowkit.Estimator(path, num_threads=threads) for name, path in models.items()}
    for est in ests.values():
        for _ in range(warmup):
            est.predict(pc_t, pc_t1)
    walls = {name: [] for name in ests}
    points = {}
    stages = {name: {s: [] for s in STAGES} for name in ests}
    for _ in range(runs):
        for name, est in ests.items():
            timing, det = time_calls(lambda: est.predict_details(pc_t, pc_t1), repeats=1, warmup=1)
            walls[name].extend(timing.runs_ms)
            points[name] = int(det.predicted.sum())
            for s in STAGES:
                stages[name][s].append(det.timings_ms.get(s, 0.0))
    return {name: {"stages": {s: float(np.median(v)) for s, v in stages[name].items()},
                   "wall_ms": float(np.median(walls[name])),
                   "runs_ms": [round(x, 2) for x in walls[name]],
                   "network_points": points[name],
                   "grid": f"{ests[name].grid.nx}x{ests[name].grid.ny}"}
            for name in ests}


def cpu_time(models: dict, pc_t, pc_t1, *, runs: int = 5) -> dict:
    """Median process CPU milliseconds per ``predict`` with one onnxruntime thread, per model."""
    import flowkit

    out = {}
    for name, path in models.items():
        est = flowkit.Estimator(path, num_threads=1)
        est.predict(pc_t, pc_t1)
        times = []
        for _ in range(runs):
            t0 = time.process_time()
            est.predict(pc_t, pc_t1)
            times.append(1e3 * (time.process_time() - t0))
        out[name] = float(np.median(times))
    return out


def format_table(results: dict, baseline: str, cpu_ms: dict | None = None) -> str:
    base = results[baseline]["wall_ms"]
    head = ["model", "grid", *STAGES[:-1], "total", f"vs {baseline}"]
    if cpu_ms:
        head.append("cpu ms, 1 thread")
    rows = [head]
    for name, r in results.items():
        st = r["stages"]
        rows.append([name, r["grid"], *[f"{st[s]:.1f}" for s in STAGES[:-1]], f"{r['wall_ms']:.1f}",
                     f"{base / r['wall_ms']:.1f}x faster" if name != baseline else "1.0x"])
        if cpu_ms:
            rows[-1].append(f"{cpu_ms[name]:.1f}")
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = [" | ".join(c.rjust(w) for c, w in zip(row, widths)) for row in rows]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pair", default=str(DEFAULT_PAIR), help="npz with pc0/pc1 (default: real AV2 pair a)")
    ap.add_argument("--model", action="append", default=[], metavar="NAME=PATH",
                    help="time this ONNX file (a bare PATH is named after its file stem)")
    ap.add_argument("--configs", default="paper,cpu", help="student configs to export when no --model is given")
    ap.add_argument("--baseline", default=None, help="model the ratios refer to (default: the first)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--no-cpu-time", action="store_true", help="skip the one-thread CPU-time pass")
    args = ap.parse_args(argv)
    try:
        parse_models(args.model)
    except ValueError as exc:
        ap.error(str(exc))
    if args.runs < 5:
        print("note: fewer than 5 runs; medians are noisy", file=sys.stderr)
    pc_t, pc_t1 = load_pair(args.pair)
    with tempfile.TemporaryDirectory() as tmp:
        if args.model:
            models = parse_models(args.model)
        else:
            models = export_configs(args.configs.split(","), tmp)
        results = measure(models, pc_t, pc_t1, threads=args.threads, runs=args.runs)
        cpu_ms = None if args.no_cpu_time else cpu_time(models, pc_t, pc_t1, runs=args.runs)
    baseline = args.baseline or next(iter(results))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"pair {Path(args.pair).name}: {len(pc_t)} -> {len(pc_t1)} points; {args.threads} onnxruntime threads; "
          f"median of {args.runs} runs, ms; load average at the end {load:.1f} on {os.cpu_count()} CPUs")
    print(format_table(results, baseline, cpu_ms))
    print("stage columns: median ms per stage with the same threads; total: median wall ms of predict_details")
    if args.json:
        from flowkit.fileutil import atomic_write

        doc = {"pair": str(args.pair), "threads": args.threads, "runs": args.runs,
               "results": results, "cpu_ms_1_thread": cpu_ms}
        atomic_write(args.json, json.dumps(doc, indent=2).encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
