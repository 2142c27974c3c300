"""``flowkit demo``: the shipped model and TrackFlow on a synthetic street (or the real AV2 pair)."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

NAME = "demo"
HELP = "Run the default model and TrackFlow on a synthetic street scene (or --real), print metrics, write BEV PNGs."

EPILOG = """\
examples:
  flowkit demo                      # synthetic street, 2 frame pairs, results in demo_out/
  flowkit demo --real               # the labelled real Argoverse 2 pair (needs ../shared/data/real)
  flowkit demo --model my.onnx --frames 5 --out /tmp/demo

What it does: builds the scene, runs the model as predict does (flowkit.Estimator:
the network, the static gate and the rigid refinement), the network alone
(Estimator(refine=False, static_gate=False)), TrackFlow and the zero /
nearest-neighbour baselines, prints the Bucket Normalized EPE
table (lower is better; zero motion scores 1.0 Dynamic Normalized EPE), and
writes bird's-eye-view pictures of the predicted and the true flow.
With --real the model and TrackFlow keep their ground removal on while nearest
neighbour runs without it (the pair is already ground-removed); `flowkit eval
--data real` runs every method without it, so its figures differ from these.
No network access is needed. Exit codes: 0 done; 1 a step failed, or the
default model ($FLOWKIT_MODEL or the shipped file) is missing, in which case
the other methods still run; 2 bad arguments, including an explicit --model
that does not exist (nothing runs).
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from flowkit.runtime.paths import MODEL_ENV, MODEL_NAME

    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EPILOG
    p.add_argument("--model", default=None, metavar="PATH",
                   help=f"flowkit ONNX model (default: ${MODEL_ENV}, else {MODEL_NAME} here, else the shipped model)")
    p.add_argument("--real", nargs="?", const="", default=None, metavar="NPZ",
                   help="use the labelled real pair (default ../shared/data/real/av2_pair_a.npz) instead of sim; "
                        "nearest neighbour then runs without ground removal, the model and TrackFlow with it; "
                        "then phantom motion and pictures on every raw real sweep pair present")
    p.add_argument("--frames", type=int, default=3, help="synthetic frames, giving frames-1 pairs (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="which synthetic test-split scene (default: %(default)s)")
    p.add_argument("--no-trackflow", action="store_true", help="skip TrackFlow (it needs scipy and filterpy)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default: %(default)s)")
    p.add_argument("--out", default="demo_out", metavar="DIR", help="folder for the PNGs (default: %(default)s)")
    p.add_argument("--rerun", default=None, metavar="OUT.rrd",
                   help="also log the model's flow on every pair to a rerun recording (needs flowkit[rerun])")


class _Steps:
    """Numbered progress lines with elapsed seconds, flushed at once (the demo is watched live)."""

    def __init__(self, total: int):
        self.total, self.i, self.t0 = total, 0, time.perf_counter()

    def __call__(self, text: str) -> None:
        self.i += 1
        print(f"[{self.i}/{self.total}] {text} (t={time.perf_counter() - self.t0:.1f} s)", flush=True)


def run(args) -> int:
    from flowkit.eval import evaluation as E
    from flowkit.runtime.paths import default_model

    if args.frames < 2 or args.threads < 1:
        raise ValueError("--frames must be >= 2 and --threads >= 1")
    if args.seed < 0:  # an index into the test split; a negative one would count from the end
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    model_path = Path(args.model) if args.model else default_model()
    if args.model and not model_path.exists():
        raise FileNotFoundError(f"--model {model_path}: file not found")
    out = Path(args.out)
    step = _Steps(6 if args.real is not None else 5)
    failed = []
    skipped = []  # parts whose optional extra is not installed: named, not a failure

    if args.real is not None:
        path = Path(args.real) if args.real else E.DEFAULT_REAL_PAIR
        step(f"loading the real Argoverse 2 pair {path}")
        pairs = list(E.pairs_from_real(path))
    else:
        from flowkit.sim import make_sequence, split_seeds

        try:
            seed = split_seeds("test", 1, start=args.seed)[0]
        except ValueError as exc:  # past the end of the split
            raise ValueError(f"--seed {args.seed}: {exc}") from None
        step(f"building a synthetic street: test-split scene {args.seed} (seed {seed}), {args.frames} lidar frames")
        pairs = list(E.pairs_from_frames(make_sequence(seed, frames=args.frames), name=f"sim-test-{seed}"))
    print(f"      {len(pairs)} pair(s), {len(pairs[0].pc_t)} points in the first cloud", flush=True)

    step("loading the methods")
    methods = {}
    if model_path.exists():
        import flowkit
        est = flowkit.Estimator(model_path, num_threads=args.threads)
        training = est.meta.training
        print(f"      model: {est!r}", flush=True)
        if not training.get("trained", True):
            print("      note: this model file has untrained (random) weights; its scores mean nothing", flush=True)
        methods[f"model ({model_path.stem})"] = est.predict
        # The network without the runtime steps after it: what they add, side by side.
        methods[f"model ({model_path.stem}) network only"] = flowkit.Estimator(
            model_path, num_threads=args.threads, refine=False, static_gate=False).predict
    else:
        failed.append("model missing")
        print(f"      MODEL MISSING: {model_path} does not exist. The shipped model belongs in models/; "
              f"pass --model PATH to use another. Continuing with the other methods.", flush=True)
    if not args.no_trackflow:
        try:
            import flowkit
            methods["TrackFlow"] = flowkit.TrackFlow().predict
        except ImportError as exc:
            skipped.append("TrackFlow (pip install 'flowkit[trackflow]')")
            print(f"      TrackFlow skipped: {exc}", flush=True)
    from flowkit.eval.baselines import nearest_neighbor_flow, zero_flow
    methods["nearest neighbour"] = nearest_neighbor_flow
    methods["zero (ego only)"] = zero_flow

    step(f"running {len(methods)} methods on {len(pairs)} pair(s)")
    first_preds = {}

    def keep_first(name):
        def hook(pair, pred_compensated, scored):
            first_preds.setdefault(name, pred_compensated)
        return hook

    reports = []
    for name, fn in methods.items():
        t0 = time.perf_counter()
        try:
            reports.append(E.evaluate(fn, pairs, name=name, on_prediction=keep_first(name)))
        except Exception as exc:  # one method failing must not hide the others' results
            failed.append(name)
            print(f"      {name} FAILED: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
            continue
        print(f"      {name}: {time.perf_counter() - t0:.1f} s", flush=True)

    if args.rerun and model_path.exists():
        try:
            from flowkit.eval.rerun_log import FlowRecording

            rec = FlowRecording(args.rerun)
            for k, pair in enumerate(pairs):
                rec.log(frame=k, points=pair.pc_t, ego_motion=pair.ego_motion,
                        flow=est.predict(pair.pc_t, pair.pc_t1, ego_motion=pair.ego_motion))
            rec.close()
            print(f"      rerun recording of the model's flow: {args.rerun}", flush=True)
        except ImportError as exc:
            skipped.append("rerun recording (pip install 'flowkit[rerun]')")
            print(f"      no rerun recording: {exc}", flush=True)
        except Exception as exc:  # reported with the rest, not a crash of the demo
            failed.append("rerun recording")
            print(f"      rerun recording FAILED: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)

    step("scores (Bucket Normalized EPE, points within 35 m; lower is better)")
    if reports:
        print(E.comparison_table(reports), flush=True)

    step(f"writing bird's-eye-view pictures to {out}/")
    try:
        written = _pictures(pairs[0], first_preds, out)
        for p in written:
            print(f"      {p}", flush=True)
    except ImportError as exc:
        skipped.append("pictures (pip install 'flowkit[viz]')")
        print(f"      no pictures: {exc}", flush=True)

    if args.real is not None:
        step("real raw sweeps: phantom motion, Chamfer after warping and BEV pictures of each method")
        try:
            _real_sweeps({k: v for k, v in methods.items() if k.startswith(("model", "TrackFlow"))}, out)
        except ImportError as exc:
            skipped.append("real sweeps")
            print(f"      no real-sweep check: {exc}", flush=True)

    note = f"; skipped, for want of an optional extra: {', '.join(skipped)}" if skipped else ""
    if failed:
        print(f"demo finished with problems: {', '.join(failed)}{note}", flush=True)
        return 1
    print(f"demo finished{note}", flush=True)
    return 0


def _pictures(pair, preds: dict, out: Path) -> list:
    """BEV PNGs of the true flow and of each method's flow on the first pair (motion-compensated)."""
    import re

    from flowkit.eval import viz

    out.mkdir(parents=True, exist_ok=True)
    points = pair.pc_t[:, :3]
    keep = pair.eval_mask()
    written = [viz.bev_flow_png(out / "ground_truth.png", points[keep], pair.compensated_gt()[keep],
                                title=f"ground truth ({pair.name})")]
    for name, comp in preds.items():
        if name.startswith("zero"):
            continue
        slug = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")
        written.append(viz.bev_flow_png(out / f"{slug}.png", points[keep], comp[keep], title=f"{name} ({pair.name})"))
    return written


def _real_sweeps(methods: dict, out: Path) -> None:
    """The raw real sweeps that are present (``flowkit.eval.real_checks.raw_pairs``): every method's phantom
    motion and Chamfer after warping, and a BEV picture of its object motion on each pair."""
    import re

    from flowkit.data import locations
    from flowkit.eval import real_checks as rc

    raw = [rc.with_ego_motion(p) for p in rc.raw_pairs()]
    if not raw:
        print(f"      no real sweeps found (looked in {locations.real_clips_dir()} and {locations.real_data_dir()}; "
              f"${locations.CLIPS_ENV} / ${locations.REAL_ENV} point elsewhere)", flush=True)
        return
    results, flows = {}, {}
    for name, predict in methods.items():
        def build(ground_removed, predict=predict, name=name):
            def run(pc_t, pc_t1, ego_motion=None):
                flow = predict(pc_t, pc_t1, ego_motion=ego_motion)
                flows.setdefault(name, []).append(flow)
                return flow
            return run
        results[name] = rc.check_method(build, raw)
    print(rc.markdown(results), flush=True)
    try:
        from flowkit.eval import viz
    except ImportError:
        return
    out.mkdir(parents=True, exist_ok=True)
    for name, per_pair in flows.items():
        for pair, flow in zip(raw, per_pair):
            slug = re.sub(r"[^a-z0-9]+", "_", f"real {pair.name} {name}".lower()).strip("_")
            path = viz.bev_flow_png(out / f"{slug}.png", pair.pc_t[:, :3], flow, ego_motion=pair.ego_motion,
                                    title=f"{name}: {pair.sensor} ({pair.name}), object motion")
            print(f"      {path}", flush=True)

