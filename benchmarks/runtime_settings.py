"""Compare runtime settings (static gate, rigid refinement) on sim VAL, the real raw pairs and pair a.

    python benchmarks/runtime_settings.py [--model M.onnx] [--val 6] [--frames 6] [--style boxes|mesh]
                                          [--split val|test] [--configs JSON ...]

Each JSON object names :class:`flowkit.Estimator` options: ``static_gate`` and ``refine``, each
``false``, ``true`` or an object of :class:`flowkit.GateConfig` / :class:`flowkit.RefineConfig`
fields; a missing option keeps the default. ``{}`` is the default ``predict``. ``--style mesh``
takes the VAL sequences from the mesh world (:mod:`flowkit.sim.meshes`). Sim VAL is the split
to choose settings on; ``--split test`` reports the chosen ones on as many TEST sequences instead
(``--val 24 --frames 10`` are the model card's 216 TEST pairs), never to choose. Columns: mean Dynamic Normalized EPE and the
per-class figures on VAL, its mean Static EPE, the phantom-motion share on each real raw pair
(:mod:`flowkit.eval.real_checks`) and the mean Dynamic Normalized EPE on pair a (``remove_ground=False``,
its ground is already removed) with its per-class figures.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

DEFAULT_CONFIGS = ['{"static_gate": false, "refine": false}', '{"refine": false}', "{}"]


def options(text: str) -> dict:
    """Estimator keyword arguments from one ``--configs`` JSON object."""
    import flowkit

    kinds = {"static_gate": flowkit.GateConfig, "refine": flowkit.RefineConfig}
    raw = json.loads(text)
    if not isinstance(raw, dict) or set(raw) - set(kinds):
        raise ValueError(f"--configs {text!r}: a JSON object with keys among {sorted(kinds)}")
    return {k: kinds[k](**v) if isinstance(v, dict) else v for k, v in raw.items()}


def main(argv=None) -> int:
    import flowkit
    from flowkit.eval import real_checks as rc
    from flowkit.eval.evaluation import DEFAULT_REAL_PAIR, evaluate, pairs_from_real, pairs_from_sim
    from flowkit.runtime.paths import default_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(default_model()))
    ap.add_argument("--val", type=int, default=6, help="sim sequences (of --split)")
    ap.add_argument("--split", choices=("val", "test"), default="val", help="test: for reporting, never to choose")
    ap.add_argument("--frames", type=int, default=6, help="frames per sequence")
    ap.add_argument("--configs", nargs="*", default=DEFAULT_CONFIGS, help="Estimator options as JSON objects")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--style", choices=("boxes", "mesh"), default="boxes", help="sim world of the VAL sequences")
    args = ap.parse_args(argv)

    settings = [(c, options(c)) for c in args.configs]
    sim = list(pairs_from_sim(args.split, args.val, frames=args.frames, style=args.style))
    raw = [rc.with_ego_motion(p) for p in rc.raw_pairs()]
    real = list(pairs_from_real()) if Path(DEFAULT_REAL_PAIR).exists() else []
    split = args.split.upper()
    print(f"| settings | {split} | per class | {split} static EPE | " + " | ".join(p.name for p in raw) + " | pair a | per class |")
    print("| --- | ---: | --- | ---: |" + " ---: |" * len(raw) + " ---: | --- |")
    for name, kw in settings:
        def build(ground_removed, kw=kw):
            return flowkit.Estimator(args.model, num_threads=args.threads,
                                     remove_ground=False if ground_removed else None, **kw).predict

        r = evaluate(build(False), sim, name=name).bucketed
        classes = ", ".join(f"{k} {v[1]:.3f}" for k, v in r.per_class.items() if k != "BACKGROUND")
        check = rc.check_method(build, raw, real or None)
        a, a_classes = "-", "-"
        if check["pair_a"] is not None:
            a = f"{check['pair_a']['mean_dynamic_norm_epe']:.3f}"
            a_classes = ", ".join(f"{k} {v:.3f}" for k, v in check["pair_a"]["per_class"].items()
                                  if k != "BACKGROUND" and v == v)
        print(f"| {name} | {r.mean_dynamic_norm_epe:.3f} | {classes} | {r.mean_static_epe:.4f} | "
              + " | ".join(f"{100 * check['raw'][p.name]['moving_share']:.1f}" for p in raw)
              + f" | {a} | {a_classes} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
