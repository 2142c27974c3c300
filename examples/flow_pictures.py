"""Read scene flow back as pictures (flowkit.eval.viz).

For one labelled pair (synthetic by default, or the real Argoverse 2 pair with
--real) this writes:

- ``bev_pred.png`` / ``bev_true.png``: bird's-eye views coloured by flow
  direction (hue) and speed (brightness), static points grey;
- ``residuals.png``: ZeroFlow-style endpoint residuals of moving points,
  rotated so the true motion points up (a lagging method piles up below the
  centre, a method that sees no motion at (0, -speed));
- ``classes.png``: Dynamic Normalized EPE per class for the model and the
  nearest-neighbour and zero baselines.

    python examples/flow_pictures.py --out /tmp/pictures
    python examples/flow_pictures.py --real --model models/zeroflow.onnx

Needs matplotlib (``pip install "flowkit[viz]"``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import flowkit
from flowkit.eval import evaluation as E
from flowkit.eval import viz
from flowkit.eval.baselines import nearest_neighbor_flow, zero_flow
from flowkit.runtime.paths import default_model


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Write BEV flow, residual and per-class pictures for one pair.")
    p.add_argument("--model", default=str(default_model()), help="flowkit ONNX model (default: the shipped one)")
    p.add_argument("--real", action="store_true", help="use the real AV2 pair a instead of a sim pair")
    p.add_argument("--frames", type=int, default=2, help="sim frames (pairs = frames - 1; default: %(default)s)")
    p.add_argument("--out", default="pictures", help="output folder (default: %(default)s)")
    args = p.parse_args(argv)
    if not Path(args.model).exists():
        print(f"model not found: {args.model} (pass --model PATH)", file=sys.stderr)
        return 1
    if args.frames < 2:
        p.error("--frames must be >= 2")

    pairs = list(E.pairs_from_real() if args.real else E.pairs_from_sim("test", 1, frames=args.frames))
    est = flowkit.Estimator(args.model)

    # Keep the compensated predictions of the first pair; evaluate() hands them over.
    kept = {}
    def collect(name):
        return lambda pair, comp, scored: kept.setdefault(name, (pair, comp, scored))

    reports = {name: E.evaluate(fn, pairs, name=name, on_prediction=collect(name))
               for name, fn in (("model", est.predict), ("nearest neighbour", nearest_neighbor_flow),
                                ("zero", zero_flow))}
    out = Path(args.out)
    pair, pred, scored = kept["model"]
    gt = pair.compensated_gt()
    pts = pair.pc_t[scored, :3]
    written = [
        viz.bev_flow_png(out / "bev_pred.png", pts, pred[scored], title=f"{est.name} on {pair.name}"),
        viz.bev_flow_png(out / "bev_true.png", pts, gt[scored], title=f"ground truth, {pair.name}"),
        viz.residual_heatmaps_png(out / "residuals.png", (pred[scored], gt[scored]),
                                  title=f"{est.name}: endpoint residuals"),
        viz.class_bar_chart_png(out / "classes.png", reports, title=f"{len(pairs)} pair(s)"),
    ]
    print(E.comparison_table(list(reports.values())))
    for w in written:
        print(f"wrote {w}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
