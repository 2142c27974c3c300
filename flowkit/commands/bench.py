"""``flowkit bench``: latency, stages and memory of a model against the baselines."""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

NAME = "bench"
HELP = "Time predict per stage and end to end, peak memory, and baselines on real and synthetic clouds."

EPILOG = """\
examples:
  flowkit bench                                  # shipped model, real pairs + sim 10k..1M, baselines
  flowkit bench --paper --out bench_out          # also the paper-size FastFlow3D (random weights; needs torch)
  flowkit bench --sizes 50k --no-real --baselines nn --repeats 3 --no-memory   # a quick look

Figures are medians of --repeats runs after --warmup runs, on --threads
onnxruntime threads; on each cloud all methods are timed round-robin.
On a busy machine compare methods by the "x GEMM" column (median time
over that of 4 GFLOP of float32 GEMM on the same threads, timed in turns
with the methods), by "x NN" (the nearest neighbour baseline, timed in
the same run) and by "CPU ms, 1 thread" (process CPU time with one
thread: close to what an idle core takes). "MODEL network alone" rows
time the network on the prepared inputs: in flowkit's onnxruntime session,
in one with onnxruntime's default settings (on every core, whatever
--threads says), and (with torch installed) the same weights in PyTorch
eager. "MODEL no refine" and "MODEL no gate or refine" are predict without
the refinement, and without it and the static gate: the cost of each step
end to end.
Peak RSS is measured in a fresh process per model and cloud.
Writes bench.md, bench.json and scaling.png into --out.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from flowkit.bench import BASELINES
    from flowkit.eval.methods import NSFP_ITERATIONS
    from flowkit.runtime.paths import MODEL_ENV, MODEL_NAME

    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EPILOG
    p.add_argument("--model", action="append", metavar="PATH",
                   help=f"ONNX model to time (repeatable; default ${MODEL_ENV}, else {MODEL_NAME} here, else the shipped model)")
    p.add_argument("--paper", action="store_true",
                   help="also time the paper configuration (6.8M parameters), exported with random weights")
    p.add_argument("--sizes", default="10k,50k,100k,300k,1M", metavar="LIST",
                   help="synthetic cloud sizes, comma separated (default: %(default)s; empty for none)")
    p.add_argument("--no-real", action="store_true", help="skip the real Argoverse 2 pairs")
    p.add_argument("--baselines", default=",".join(BASELINES), metavar="LIST",
                   help="baselines to time: nn, nsfp, trackflow (default: %(default)s; empty for none)")
    p.add_argument("--nsfp-iterations", type=int, default=NSFP_ITERATIONS, metavar="N",
                   help="NSFP optimizer steps per pair (default: %(default)s; the published method runs up to 1000+)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime / torch threads (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=7, help="timed runs per figure (default: %(default)s)")
    p.add_argument("--warmup", type=int, default=1, help="untimed runs first (default: %(default)s)")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-RSS subprocesses")
    p.add_argument("--no-networks", action="store_true",
                   help='skip the "network alone" rows (flowkit session, onnxruntime defaults, PyTorch eager)')
    p.add_argument("--no-steps", action="store_true",
                   help='skip the rows without the steps after the network ("MODEL no refine": static gate only; '
                        '"MODEL no gate or refine": refine=False, static_gate=False)')
    p.add_argument("--settle", type=float, default=0.3, metavar="S",
                   help="untimed seconds between calls, so that threads a call leaves spinning do not slow "
                        "the next (default: %(default)s)")
    p.add_argument("--no-yardstick", action="store_true", help="skip the 4-GFLOP GEMM yardstick (x GEMM column)")
    p.add_argument("--stream-frames", type=int, default=8, metavar="N",
                   help="time FlowStream against pairwise predict on N sim frames, for models with a "
                        "streaming pair (default: %(default)s; 0 to skip)")
    p.add_argument("--out", default="bench_out", metavar="DIR", help="output folder (default: %(default)s)")


def _torch_network(threads: int) -> dict:
    """{"PyTorch eager": factory(model path) -> callable(arrays)}, or {} without torch and onnx."""
    try:
        import onnx  # noqa: F401  (student_from_onnx reads the file with it)
        import torch
    except ImportError:
        print("note: torch or onnx is not installed: no PyTorch eager row")
        return {}
    from flowkit.train.export.weights import student_from_onnx
    from flowkit.train.student import to_tensors

    torch.set_num_threads(threads)

    def factory(path):
        from flowkit.runtime import model_meta

        if model_meta.read(path).quantization is not None:
            raise ValueError(f"{path} is quantized; PyTorch eager runs float weights only")
        model = student_from_onnx(path)

        def call(arrays):
            with torch.inference_mode():
                return model(**to_tensors(arrays)).numpy()
        return call
    return {"PyTorch eager": factory}


def run(args) -> int:
    from flowkit import bench
    from flowkit.data.locations import real_data_dir
    from flowkit.runtime.paths import default_model

    if args.repeats < 1 or args.threads < 1 or args.warmup < 0:
        raise ValueError("--repeats and --threads must be >= 1 and --warmup >= 0")
    baselines = tuple(b for b in args.baselines.split(",") if b)
    for b in baselines:
        if b not in bench.BASELINES:
            raise ValueError(f"unknown baseline {b!r}; choose from {', '.join(bench.BASELINES)}")
    sizes = [bench.parse_size(s) for s in args.sizes.split(",") if s.strip()]
    paths = [Path(m) for m in args.model] if args.model else [default_model()]
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"model file not found: {p}")
    models = {p.stem: p for p in paths}
    clouds = [] if args.no_real else bench.real_clouds()
    if not args.no_real and not clouds:
        print(f"note: real pairs not found under {real_data_dir()}; timing synthetic clouds only")
    clouds += [bench.sim_pair(n) for n in sizes]
    if not clouds:
        raise ValueError("nothing to time: give --sizes or drop --no-real")
    with tempfile.TemporaryDirectory() as tmp:
        if args.paper:
            from flowkit.train.export import export_random

            print("exporting the paper configuration with random weights ...", flush=True)
            models["paper"] = export_random("paper", Path(tmp) / "paper.onnx")
        cfg = bench.BenchConfig(models=models, clouds=clouds, baselines=baselines, threads=args.threads,
                                repeats=args.repeats, warmup=args.warmup, memory=not args.no_memory,
                                nsfp_iterations=args.nsfp_iterations, stream_frames=args.stream_frames,
                                yardstick=not args.no_yardstick, network_rows=not args.no_networks,
                                step_variants=not args.no_steps, settle_s=args.settle,
                                networks={} if args.no_networks else _torch_network(args.threads))
        result = bench.run(cfg)
    print(bench.format_table(result))
    written = bench.write_outputs(result, args.out)
    print("wrote " + ", ".join(str(p) for p in written.values()))
    return 0
