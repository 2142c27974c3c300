"""Real-lidar check: phantom motion on every real raw pair, and scores and vehicle speeds on pair a.

    python benchmarks/real_check.py [--methods SPEC ...] [--frames I J] [--json OUT.json]

SPEC is ``zero``, ``trackflow`` or an ONNX model run as ``predict`` runs it, with optional
suffixes: ``@norefine`` (the rigid refinement off) and ``@nogate`` (the static gate off), e.g.
``models/zeroflow.onnx@norefine@nogate`` is the network alone. The default compares the shipped
model as ``predict`` runs it, without refinement, as the network alone, and TrackFlow.

Raw pairs (no labels): AV2 pair b and frames 0-1 of each clip in the real clips folder
(:mod:`flowkit.eval.real_checks`); ego motion from the clip's poses where it has them, else
estimated once by ICP and given to every method. Columns: the share of points in the 35 m box
whose object motion exceeds 0.1 m/frame (truly moving: a few percent), and the mean
nearest-neighbour distance after warping (with ego motion alone in the last column).

Pair a (labelled, ground already removed, so no method runs a ground filter on it): mean
Dynamic Normalized EPE, and per vehicle category the median predicted / true speed of the
moving points. Needs the real data folders (``$FLOWKIT_REAL_DATA``, ``$FLOWKIT_REAL_CLIPS``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def build(spec: str, threads: int, ground_removed: bool):
    """``predict`` of one method spec (see the module docstring)."""
    import flowkit
    from flowkit.eval.baselines import zero_flow

    if spec == "zero":
        return zero_flow
    if spec == "trackflow":
        from flowkit.trackflow import GeometricDetector, TrackFlow

        return TrackFlow(GeometricDetector(remove_ground=not ground_removed)).predict
    path, *flags = spec.split("@")
    unknown = set(flags) - {"norefine", "nogate"}
    if unknown:
        raise ValueError(f"{spec!r}: unknown suffix {sorted(unknown)} (use @norefine, @nogate)")
    return flowkit.Estimator(path, num_threads=threads, refine="norefine" not in flags, static_gate="nogate" not in flags,
                             remove_ground=False if ground_removed else None).predict


def main(argv=None) -> int:
    from flowkit.eval import real_checks as rc
    from flowkit.eval.evaluation import DEFAULT_REAL_PAIR, pairs_from_real
    from flowkit.runtime.paths import default_model

    model = default_model()
    if model.is_absolute() and model.is_relative_to(Path.cwd()):
        model = model.relative_to(Path.cwd())  # row names without this machine's folders
    model = str(model)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", nargs="+", default=[model, f"{model}@norefine", f"{model}@norefine@nogate", "trackflow"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write every figure to this JSON file")
    ap.add_argument("--frames", type=int, nargs=2, default=(0, 1), metavar=("I", "J"),
                    help="the frames of each clip to pair (default 0 1); clips without them are left out")
    args = ap.parse_args(argv)

    raw = rc.raw_pairs(frames=tuple(args.frames))
    labelled = [DEFAULT_REAL_PAIR] if Path(DEFAULT_REAL_PAIR).exists() else []
    if not raw and not labelled:
        print("no real data found (set FLOWKIT_REAL_DATA / FLOWKIT_REAL_CLIPS)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    raw = [rc.with_ego_motion(p) for p in raw]
    print(f"{len(raw)} raw pairs (ego motion: {', '.join(f'{p.name} {p.ego_source}' for p in raw)}; "
          f"{time.perf_counter() - t0:.1f} s)\n", flush=True)

    pairs = list(pairs_from_real(labelled[0])) if labelled else None
    results = {}
    for spec in args.methods:
        results[spec] = rc.check_method(lambda ground_removed: build(spec, args.threads, ground_removed), raw, pairs)
        print(f"done: {spec}", flush=True)
    print()
    print(rc.markdown(results))
    if args.json:
        from flowkit.fileutil import atomic_write

        atomic_write(args.json, json.dumps(results, indent=1, default=float).encode())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
