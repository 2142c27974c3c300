"""The benchmark's tables, its scaling picture and its output files."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flowkit.bench.run import STAGES
from flowkit.fileutil import atomic_write


def _fmt(x, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def format_table(result: dict) -> str:
    """Markdown tables: latency per method and cloud, stage breakdown, stream speedup."""
    rows = result["rows"]
    lines = ["| method | cloud | points | median ms | min ms | x GEMM | x NN | CPU ms, 1 thread | peak RSS MB |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['cloud']} | {r['points']} | {_fmt(r['median_ms'])} | {_fmt(r['min_ms'])} "
                     f"| {_fmt(r.get('x_gemm'), 2)} | {_fmt(r.get('x_nn'), 2)} | {_fmt(r.get('cpu_ms_1t'))} "
                     f"| {_fmt(r.get('peak_rss_mb'), 0)} |")
    models = [r for r in rows if r["kind"] == "model"]
    if models:
        lines += ["", f"Per-stage medians (ms, {result.get('env', {}).get('threads')} threads) from predict_details:", "",
                  "| method | cloud | " + " | ".join(STAGES) + " |",
                  "| --- | --- | " + " | ".join("---:" for _ in STAGES) + " |"]
        for r in models:
            lines.append(f"| {r['method']} | {r['cloud']} | " + " | ".join(_fmt(r["stages_ms"][s]) for s in STAGES) + " |")
    if result.get("stream"):
        lines += ["", "Streaming (FlowStream.push) against pairwise predict, common-frame sim frames:", "",
                  "| model | frames | points/frame | pairwise ms/pair | stream ms/pair (spinning on) "
                  "| speedup | stream ms/pair (default: no spinning) | speedup | "
                  "pairwise CPU ms, 1 thread | stream CPU ms, 1 thread | speedup (CPU) | max abs diff m |",
                  "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for s in result["stream"]:
            lines.append(f"| {s['method']} | {s['frames']} | {s['points_per_frame']} | {_fmt(s['pairwise_ms_per_pair'])} | "
                         f"{_fmt(s['stream_spin_ms_per_pair'])} | {_fmt(s['speedup_spin'], 2)} | "
                         f"{_fmt(s['stream_ms_per_pair'])} | {_fmt(s['speedup'], 2)} | {_fmt(s['pairwise_cpu_ms_1t'])} | "
                         f"{_fmt(s['stream_cpu_ms_1t'])} | {_fmt(s['speedup_cpu_1t'], 2)} | {s['max_abs_diff_m']:.2g} |")
    env = result.get("env", {})
    if env:
        lines += ["", f"CPU: {env.get('cpu', '?')}; {env.get('threads')} threads, median of {env.get('repeats')} runs after {env.get('warmup')} "
                  f"warm-up; load average at start {env.get('load_avg')}; NSFP budget {env.get('nsfp_iterations')} "
                  f"iterations; {env.get('time_utc')} - {env.get('time_utc_end', '?')} UTC"]
        if env.get("gemm_gflop"):
            lines.append(f"x GEMM: median time over that of {env['gemm_gflop']:.2f} GFLOP of float32 GEMM (onnxruntime "
                         f"MatMul, same threads, timed in turns with the methods; {env['gemm_gflops_per_s']:.0f} "
                         "GFLOP/s at its median): stays comparable on a busy machine. "
                         "\"network alone\" rows time the network on the prepared inputs; \"ORT defaults\" uses every core.")
    return "\n".join(lines)


def plot_scaling(result: dict, path) -> Path:
    """Scaling curves on the sim clouds, one line per method (log-log): wall ms with the benchmark's
    threads, and one-thread CPU ms; then the stage breakdown of each model. Needs matplotlib."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in result["rows"] if r["cloud"].startswith("sim_")]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    models = [m for m in methods if any(r["kind"] == "model" and r["method"] == m for r in rows)]
    panels = 2 + len(models)
    ncols = min(3, panels)
    nrows = -(-panels // ncols)
    fig, grid = plt.subplots(nrows, ncols, figsize=(5.4 * ncols, 4.3 * nrows), squeeze=False)
    axes = grid.ravel()
    for ax in axes[panels:]:
        ax.axis("off")
    for ax, key, ylabel, title in (
            (axes[0], "median_ms", "median wall ms per pair", f"wall time, {result['env'].get('threads')} threads"),
            (axes[1], "cpu_ms_1t", "median CPU ms per pair", "CPU time, 1 thread (load-independent)")):
        for m in methods:
            pts = sorted((r["points"], r[key]) for r in rows if r["method"] == m and r.get(key))
            ax.plot([p for p, _ in pts], [t for _, t in pts], marker="o", label=m)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("points per cloud")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    for ax, m in zip(axes[2:panels], models):
        mr = sorted((r for r in rows if r["method"] == m), key=lambda r: r["points"])
        x = np.arange(len(mr))
        bottom = np.zeros(len(mr))
        for s in STAGES:
            v = np.array([r["stages_ms"][s] for r in mr])
            ax.bar(x, v, bottom=bottom, label=s)
            bottom += v
        ax.set_xticks(x, [r["cloud"].replace("sim_", "") for r in mr])
        ax.set_ylabel(f"wall ms, median per stage, {result['env'].get('threads')} threads")
        ax.set_title(f"{m}: where the time goes")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def write_outputs(result: dict, out_dir) -> dict:
    """bench.md, bench.json and scaling.png under ``out_dir`` (each written atomically)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, text in (("bench.md", format_table(result)), ("bench.json", json.dumps(result, indent=1))):
        paths[name] = atomic_write(out / name, (text + "\n").encode())
    if any(r["cloud"].startswith("sim_") for r in result["rows"]):
        try:
            paths["scaling.png"] = plot_scaling(result, out / "scaling.png")
        except ImportError:
            pass
    return paths
