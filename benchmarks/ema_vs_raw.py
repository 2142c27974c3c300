"""Moving-average weights against the last step's weights of one training checkpoint, on held-out data.

    python benchmarks/ema_vs_raw.py --checkpoint WORK/checkpoints/zeroflow.pt [--sim-test 3 --frames 10]

A run trained with ``--ema`` keeps both sets of weights in its checkpoint. Both
are exported to ONNX in a temporary folder and scored through
``flowkit.Estimator`` like the pipeline's own evaluation: on the sim TEST
split (the pipeline's defaults: 3 sequences of 10 frames) and on the real pair
a. The "average" row reproduces the model card's numbers, which checks that
the comparison uses the same data.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path


def main(argv=None) -> int:
    import torch

    import flowkit
    from flowkit.eval import evaluation as E
    from flowkit.train.export import export
    from flowkit.train.student import FastFlow3D, FastFlow3DConfig
    from flowkit.train.train_loop import averaged_weights

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--sim-test", type=int, default=3, help="sim TEST sequences (default: %(default)s)")
    ap.add_argument("--frames", type=int, default=10, help="frames per sim sequence (default: %(default)s)")
    ap.add_argument("--real-pair", type=Path, default=E.DEFAULT_REAL_PAIR)
    args = ap.parse_args(argv)

    ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    average = averaged_weights(ck)
    if average is None:
        print(f"{args.checkpoint}: trained without a moving average; nothing to compare", file=sys.stderr)
        return 2
    cfg = FastFlow3DConfig.from_dict(ck["student"])
    weights = {"average": average, "last step": ck["model"]}
    torch.set_num_threads(2)
    print(f"checkpoint step {ck['state']['step']} of {ck['state']['total']}")
    with tempfile.TemporaryDirectory() as tmp:
        methods = {}
        for label, state in weights.items():
            model = FastFlow3D(cfg)
            model.load_state_dict(state)
            path = Path(tmp) / f"{label.replace(' ', '_')}.onnx"
            export(model.eval(), path, name=label)
            methods[label] = flowkit.Estimator(path, num_threads=2).predict
        sim = list(E.pairs_from_sim("test", args.sim_test, frames=args.frames))
        print(f"\nsim test, {len(sim)} pairs ({args.sim_test} sequences x {args.frames} frames)")
        print(E.comparison_table(E.evaluate_many(methods, sim)))
        if args.real_pair.exists():
            print(f"\nreal pair {args.real_pair.name}")
            print(E.comparison_table(E.evaluate_many(methods, E.pairs_from_real(args.real_pair))))
        else:
            print(f"\nreal pair not found: {args.real_pair} (skipped)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
