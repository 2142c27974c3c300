"""The full speed benchmark: shipped model, paper config, int8 and streaming, 10k..1M points, baselines.

    python benchmarks/scaling.py                        # everything, results in bench_out/
    python benchmarks/scaling.py --quick                # 3 runs, 10k and 100k only, no paper config
    python benchmarks/scaling.py --model my.onnx --out /tmp/b

What runs (all through :mod:`flowkit.bench`, the library behind ``flowkit bench``):

- the shipped model (``models/zeroflow.onnx``; with ``--model`` another file),
  its int8 copy (``flowkit quantize``, made in a temporary folder) and the
  paper configuration with random weights (latency does not depend on them; ``--paper-int8``
  adds its int8 copy);
- on the real Argoverse 2 pairs and on sim clouds of 10k, 50k, 100k, 300k and
  1M points; median of ``--repeats`` runs after a warm-up, 2 threads,
  methods timed round-robin per cloud, one-thread CPU time alongside;
- peak RSS per model and cloud, each in a fresh subprocess;
- nearest neighbour, NSFP (fixed small budget) and TrackFlow in the same run;
- streaming (``flowkit.runtime.stream.FlowStream``) against pairwise ``predict``, for
  the shipped model and the paper config (stream pairs made in the temporary folder).

Writes bench.md, bench.json and scaling.png into ``--out``.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from flowkit import bench
from flowkit.runtime.paths import default_model


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=str(default_model()), help="shipped model (default: %(default)s)")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper configuration")
    ap.add_argument("--no-int8", action="store_true", help="skip the int8 copy of the shipped model")
    ap.add_argument("--paper-int8", action="store_true", help="also time an int8 copy of the paper config")
    ap.add_argument("--no-stream", action="store_true", help="skip the stream timing")
    ap.add_argument("--sizes", default="10k,50k,100k,300k,1M")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--baselines", default=",".join(bench.BASELINES))
    ap.add_argument("--no-shipped", action="store_true", help="skip the shipped model (e.g. to time the paper config alone)")
    ap.add_argument("--stream-frames", type=int, default=8)
    ap.add_argument("--stream-repeats", type=int, default=None, help="repeats of the stream timing (default: --repeats)")
    ap.add_argument("--spin-variants", action="store_true",
                    help="also time each model with onnxruntime's worker-thread spinning on (the runtime default is off)")
    ap.add_argument("--step-variants", action="store_true",
                    help="also time each model without the refinement (refine=False) and as the network alone "
                         "(refine=False, static_gate=False)")
    ap.add_argument("--quick", action="store_true", help="3 runs, 10k and 100k, no paper config, no NSFP")
    ap.add_argument("--out", default="bench_out")
    args = ap.parse_args(argv)
    if args.quick:
        args.repeats, args.sizes, args.no_paper = 3, "10k,100k", True
        args.baselines = "nn,trackflow"

    shipped = Path(args.model)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        models = {}
        if args.no_shipped:
            pass
        elif shipped.exists():
            models[shipped.stem] = tmp / shipped.name
            shutil.copy(shipped, models[shipped.stem])
        else:
            print(f"NOTE: {shipped} not found; timing a random-weight 'cpu' config export in its place",
                  file=sys.stderr)
            from flowkit.train.export import export_random
            models["cpu-random"] = export_random("cpu", tmp / "cpu-random.onnx")
        main_label = next(iter(models), None)
        if main_label and not args.no_stream:
            from flowkit.train.export import export_from_onnx
            export_from_onnx(models[main_label])
        if main_label and not args.no_int8:
            from flowkit.quantize import quantize
            print("quantizing to int8 ...", file=sys.stderr, flush=True)
            models[f"{main_label}.int8"] = tmp / f"{main_label}.int8.onnx"
            quantize(models[main_label], models[f"{main_label}.int8"])
        if not args.no_paper:
            from flowkit.train.export import export_random
            print("exporting the paper configuration (random weights) ...", file=sys.stderr, flush=True)
            models["paper"] = export_random("paper", tmp / "paper.onnx", stream=not args.no_stream)
            if args.paper_int8:
                from flowkit.quantize import quantize
                models["paper.int8"] = tmp / "paper.int8.onnx"
                quantize(models["paper"], models["paper.int8"], sequences=2)
        clouds = bench.real_clouds() + [bench.sim_pair(bench.parse_size(s)) for s in args.sizes.split(",") if s]
        cfg = bench.BenchConfig(models=models, clouds=clouds,
                                baselines=tuple(b for b in args.baselines.split(",") if b),
                                threads=args.threads, repeats=args.repeats,
                                stream_frames=0 if args.no_stream else args.stream_frames,
                                stream_repeats=args.stream_repeats, spin_variants=args.spin_variants,
                                step_variants=args.step_variants)
        result = bench.run(cfg)
    result["env"]["command"] = "python benchmarks/scaling.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(bench.format_table(result))
    for p in bench.write_outputs(result, args.out).values():
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
