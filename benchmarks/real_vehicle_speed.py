"""How well a model gets the speed and heading of the moving objects in the real pair a.

    python benchmarks/real_vehicle_speed.py [--model models/zeroflow.onnx] [--samples RUN/samples/eulerflow]

Per AV2 category with moving points (true flow > 0.05 m/frame): the number of points, the
median true speed, the median ratio |predicted| / |true| and the median cosine between the two
vectors. With ``--samples`` (a distillation work directory's cached training samples) it also
prints how fast the moving pseudo-labelled training points are, for comparison.
"""
from __future__ import annotations

import argparse
import glob
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    from flowkit.evaluation import DEFAULT_REAL_PAIR
    from flowkit.paths import default_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(default_model()))
    ap.add_argument("--pair", default=str(DEFAULT_REAL_PAIR))
    ap.add_argument("--samples", default=None, help="folder of cached training samples (*.npz with 'target')")
    args = ap.parse_args(argv)

    import flowkit

    pair = Path(args.pair)
    d = np.load(pair)
    flow = flowkit.Estimator(args.model).predict(d["pc0"], d["pc1"])
    true = d["flow"]
    speed = np.linalg.norm(true, axis=1)
    moving = d["flow_valid"] & (speed > 0.05)
    names = [str(n) for n in d["category_names"]]
    print(f"{args.model} on {pair.name}, 10 Hz\n")
    print("| category | moving points | median true speed (m/s) | median pred/true speed | median cosine |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for c in np.unique(d["classes"][moving]):
        m = moving & (d["classes"] == c)
        p, t = flow[m], true[m]
        ratio = np.linalg.norm(p, axis=1) / speed[m]
        cos = (p * t).sum(axis=1) / np.maximum(np.linalg.norm(p, axis=1) * speed[m], 1e-9)
        name = names[c] if c >= 0 else "BACKGROUND"
        print(f"| {name} | {m.sum()} | {10 * np.median(speed[m]):.1f} | {np.median(ratio):.2f} | {np.median(cos):.2f} |")

    if args.samples:
        files = sorted(glob.glob(str(Path(args.samples) / "*.npz")))
        if not files:
            ap.error(f"no *.npz samples in {args.samples}")
        s = np.concatenate([np.linalg.norm(np.load(f)["target"], axis=1) for f in files])
        s = s[np.isfinite(s) & (s > 0.05)]
        q = np.percentile(s, [10, 50, 90, 99])
        print(f"\ntraining labels ({len(files)} files): {len(s)} moving points; speed quantiles 10/50/90/99 % "
              f"{' / '.join(f'{10 * v:.1f}' for v in q)} m/s; {100 * (s > 1.0).mean():.1f} % faster than 10 m/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
