"""How well a model gets the speed and heading of moving objects, per category (real pair a or sim test).

    python benchmarks/object_speed.py [--model models/zeroflow.onnx] [--sim-test N] [--no-refine] [--samples RUN/samples/eulerflow]

Per category with moving points (true object motion > 0.05 m/frame, ground and invalid points
left out): the number of points, the median true speed, the median ratio |predicted| / |true|
of the object motion and the median cosine between the two vectors. The real pair a is the
default; ``--sim-test N`` scores the first N sequences of the sim TEST split instead (rendered
on the fly, exact flow, the model given each pair's ego motion). A ratio well below 1 with a
cosine near 1 means the model points the right way and under-predicts the speed. With
``--samples`` (a distillation work directory's cached training samples) it also prints how
fast the moving pseudo-labelled training points are, for comparison.
"""
from __future__ import annotations

import argparse
import glob
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    from flowkit.eval.evaluation import DEFAULT_REAL_PAIR, pairs_from_real, pairs_from_sim
    from flowkit.eval.real_checks import MOVING_M_PER_FRAME, speed_table
    from flowkit.runtime.paths import default_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(default_model()))
    ap.add_argument("--pair", default=str(DEFAULT_REAL_PAIR), help="labelled real pair (default: av2_pair_a.npz)")
    ap.add_argument("--sim-test", type=int, default=0, metavar="N", help="score N sim TEST sequences instead")
    ap.add_argument("--no-refine", action="store_true", help="run the model with Estimator(refine=False)")
    ap.add_argument("--samples", default=None, help="folder of cached training samples (*.npz with 'target')")
    args = ap.parse_args(argv)
    if args.sim_test < 0:
        ap.error(f"--sim-test must be >= 0, got {args.sim_test}")

    import flowkit

    if args.sim_test:
        pairs, where = pairs_from_sim("test", args.sim_test, frames=10), f"{args.sim_test} sim test sequences"
        est = flowkit.Estimator(args.model, refine=not args.no_refine)
    else:
        # The real pair holds no ground, so no ground filter runs on it (as in flowkit.eval.evaluation).
        pairs, where = pairs_from_real(args.pair), Path(args.pair).name
        est = flowkit.Estimator(args.model, remove_ground=False, refine=not args.no_refine)
    print(f"{args.model}{' without refine' if args.no_refine else ''} on {where}, 10 Hz\n")
    print("| category | moving points | median true speed (m/s) | median pred/true speed | median cosine |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for r in speed_table(est.predict, pairs):
        print(f"| {r['category']} | {r['points']} | {r['true_speed_mps']:.1f} | {r['speed_ratio']:.2f} | {r['cosine']:.2f} |")

    if args.samples:
        files = sorted(glob.glob(str(Path(args.samples) / "*.npz")))
        if not files:
            ap.error(f"no *.npz samples in {args.samples}")
        s = np.concatenate([np.linalg.norm(np.load(f)["target"], axis=1) for f in files])
        s = s[np.isfinite(s) & (s > MOVING_M_PER_FRAME)]
        q = np.percentile(s, [10, 50, 90, 99])
        print(f"\ntraining labels ({len(files)} files): {len(s)} moving points; speed quantiles 10/50/90/99 % "
              f"{' / '.join(f'{10 * v:.1f}' for v in q)} m/s; {100 * (s > 1.0).mean():.1f} % faster than 10 m/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
