"""``flowkit eval``: score scene flow methods on a dataset and print the table.

Methods (any mix, each adds a row):
  --model M.onnx           a flowkit ONNX model (flowkit.Estimator, as predict runs it), repeatable
  --no-refine              also score each model without the rigid refinement
  --no-gate                also score each model without the static gate
  --method zero,nn,icp,trackflow
                           baselines (flowkit.eval.baselines) and TrackFlow, comma-separated
  --pred-dir DIR           precomputed flows: DIR/000000.npy, 000001.npy, ... one (N, 3)
                           float array per pair in dataset order (AV2 convention, ego
                           motion included); --list-pairs prints that order. Repeatable.
Data:
  sim:SPLIT[:N]            N sequences (default 2) of the synthetic split (train|val|test),
                           --sim-frames frames each
  real[:PATH]              the labelled Argoverse 2 pair (default ../shared/data/real/av2_pair_a.npz)
  DIR                      a sequence-format directory (manifest.json), or a directory of them
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flowkit.fileutil import check_output_path

NAME = "eval"
HELP = "Score scene flow methods (ONNX model, baselines, TrackFlow or saved flows) on sim, real or sequence data."


def add_arguments(p):
    p.description = __doc__.split("\n", 1)[1]
    p.formatter_class = __import__("argparse").RawDescriptionHelpFormatter
    p.add_argument("--model", action="append", default=[], metavar="M.onnx", help="flowkit ONNX model (repeatable)")
    p.add_argument("--no-refine", action="store_true",
                   help="also score each --model without the rigid refinement (Estimator(refine=False)), "
                        "as a row 'NAME no refine'")
    p.add_argument("--no-gate", action="store_true",
                   help="also score each row of --model (and --no-refine) without the static gate "
                        "(Estimator(static_gate=False)), as a row 'NAME[ no refine] no gate'")
    from flowkit.eval.methods import METHODS

    p.add_argument("--method", default=None, help=f"comma-separated: {', '.join(METHODS)}")
    p.add_argument("--pred-dir", action="append", default=[], metavar="DIR", help="directory of saved flows (repeatable)")
    p.add_argument("--data", required=True, help="sim:SPLIT[:N] | real[:PATH] | DIR")
    p.add_argument("--sim-frames", type=int, default=6, help="frames per synthetic sequence (default 6: 5 pairs)")
    p.add_argument("--json", default=None, metavar="OUT.json", help="write all reports as JSON (atomically)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads for --model")
    p.add_argument("--sort", action="store_true", help="rank rows by mean Dynamic Normalized EPE")
    p.add_argument("--details", action="store_true", help="also print each method's per-class tables")
    p.add_argument("--no-ego-motion", action="store_true",
                   help="do not give methods the true ego motion (they must estimate it; scoring still uses it)")
    p.add_argument("--resume", action="store_true",
                   help="reuse methods already finished in the --json file of an interrupted run (same data)")
    p.add_argument("--list-pairs", action="store_true", help="print the pairs of --data in order and exit")
    p.add_argument("--plots", default=None, metavar="DIR",
                   help="write PNGs: per-class bar chart, residual heatmaps and a BEV flow picture per method")


def load_pairs(spec: str, sim_frames: int = 6) -> list:
    """The pairs a ``--data`` spec names (see the module docstring)."""
    from flowkit.eval import evaluation as E

    if spec.startswith("sim:"):
        parts = spec.split(":")
        if len(parts) not in (2, 3) or not parts[1]:
            raise ValueError(f"--data {spec!r}: expected sim:SPLIT or sim:SPLIT:N")
        try:
            count = int(parts[2]) if len(parts) == 3 else 2
        except ValueError:
            raise ValueError(f"--data {spec!r}: N must be an integer number of sequences") from None
        if count < 1 or sim_frames < 2:
            raise ValueError(f"--data {spec!r}: need N >= 1 sequences and --sim-frames >= 2, got {count}, {sim_frames}")
        pairs = E.pairs_from_sim(parts[1], count, frames=sim_frames)
        try:  # rendering takes a while; show it
            from tqdm import tqdm
            pairs = tqdm(pairs, desc=f"sim {parts[1]}", unit="pair", total=count * (sim_frames - 1))
        except ImportError:
            pass
        return list(pairs)
    if spec == "real" or spec.startswith("real:"):
        path = spec[5:] or E.DEFAULT_REAL_PAIR
        return list(E.pairs_from_real(path))
    directory = Path(spec)
    if not directory.is_dir():
        raise FileNotFoundError(f"--data {spec!r}: not sim:SPLIT[:N], real[:PATH] or an existing directory")
    from flowkit.data.io import read_sequence

    dirs = [directory] if (directory / "manifest.json").exists() else sorted(
        d for d in directory.iterdir() if (d / "manifest.json").exists())
    if not dirs:
        raise FileNotFoundError(f"--data {spec!r}: no manifest.json in it or in its subdirectories")
    pairs = []
    for d in dirs:
        pairs += list(E.pairs_from_frames(read_sequence(d), name=d.name))
    if not pairs:
        raise ValueError(f"--data {spec!r}: no labelled frame pairs (frames need flow and classes)")
    return pairs


def saved_flows(directory: str):
    """A method that returns the k-th saved flow on its k-th call (pairs in dataset order)."""
    root = Path(directory)
    if not root.is_dir():
        raise FileNotFoundError(f"--pred-dir {directory}: not a directory")
    state = {"k": 0}

    def method(pc_t, pc_t1, ego_motion=None):
        path = root / f"{state['k']:06d}.npy"
        state["k"] += 1
        if not path.exists():
            raise FileNotFoundError(f"--pred-dir: missing {path} (one file per pair, see --list-pairs)")
        return np.load(path, allow_pickle=False)

    method.__name__ = f"pred:{root.name}"
    return method


def build_methods(args, ground_removed: bool = False) -> dict:
    """The methods the arguments name, by row name.

    ``ground_removed``: the data holds no ground (the real pair a), so the
    model and TrackFlow are built without their ground filter; the baselines
    get ``remove_ground=False`` from :func:`flowkit.eval.evaluation.evaluate`.
    """
    from flowkit.eval import methods as registry

    methods = {}
    for path in args.model:
        if not Path(path).exists():
            raise FileNotFoundError(f"--model {path}: file not found")
        name, k = Path(path).stem, 2
        while name in methods:  # two models with one file name stay two rows
            name, k = f"{Path(path).stem}-{k}", k + 1
        for refine in (True, False) if args.no_refine else (True,):
            for gate in (True, False) if args.no_gate else (True,):
                row = name + ("" if refine else " no refine") + ("" if gate else " no gate")
                methods[row] = registry.model(path, threads=args.threads, refine=refine, static_gate=gate,
                                              ground_removed=ground_removed)
    for name in [m.strip() for m in (args.method or "").split(",") if m.strip()]:
        if name not in registry.METHODS:
            raise ValueError(f"--method {name!r}: choose from {', '.join(registry.METHODS)}")
        methods[name] = registry.build(name, threads=args.threads, ground_removed=ground_removed)
    for d in args.pred_dir:
        fn = saved_flows(d)
        methods[fn.__name__] = fn
    if not methods:
        raise ValueError("give at least one of --model, --method or --pred-dir")
    return methods


def _write_json(path: Path, doc: dict) -> None:
    from flowkit.fileutil import atomic_write

    atomic_write(path, json.dumps(doc, indent=1, allow_nan=False).encode())


def _write_plots(directory: Path, reports, residuals, first, data: str) -> None:
    from flowkit.eval import viz

    safe = lambda n: "".join(c if c.isalnum() or c in "-_." else "_" for c in n)  # noqa: E731
    written = [viz.class_bar_chart_png(directory / "dynamic_norm_epe.png", {r.method: r for r in reports},
                                       title=f"Dynamic Normalized EPE on {data}")]
    for r in reports:
        res = np.concatenate(residuals[r.method]) if residuals[r.method] else np.zeros((0, 2))
        written.append(viz.residual_heatmaps_png(directory / f"residuals_{safe(r.method)}.png", res,
                                                 title=f"{r.method} on {data}: endpoint residuals"))
        pair, comp = first[r.method]
        keep = pair.eval_mask()
        points = pair.pc_t[:, :3].astype(np.float64)
        written.append(viz.bev_flow_png(directory / f"bev_{safe(r.method)}.png", points[keep], comp[keep],
                                        title=f"{r.method}: flow of {pair.name} (object motion, non-ground)"))
    print("\nplots: " + ", ".join(str(p) for p in written))


def _resumable(path: Path, header: dict) -> dict:
    """Reports of an earlier run with the same data, pairs and ego setting, by method name."""
    from flowkit.eval.evaluation import EvalReport

    if not path.exists():
        return {}
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        raise ValueError(f"--resume: {path} is not a readable flowkit eval JSON; remove it or pick another --json")
    if any(doc.get(k) != v for k, v in header.items()):
        raise ValueError(f"--resume: {path} was written for other data or settings "
                         f"(data={doc.get('data')!r}, ego_motion_given={doc.get('ego_motion_given')}); "
                         "remove it or pick another --json")
    return {r["method"]: EvalReport.from_json(r) for r in doc.get("reports", [])}


def run(args) -> int:
    from flowkit.eval import evaluation as E

    if args.resume and not args.json:
        raise ValueError("--resume needs --json (the file that keeps finished methods)")
    check_output_path("--json", args.json, directory=False)
    check_output_path("--plots", args.plots, directory=True)
    pairs = load_pairs(args.data, args.sim_frames)
    if args.list_pairs:
        for k, p in enumerate(pairs):
            print(f"{k:06d}  {p.name}  points={len(p.pc_t)}")
        return 0
    ground_removed = bool(pairs) and all(p.ground_removed for p in pairs)
    methods = build_methods(args, ground_removed=ground_removed)
    header = {"data": args.data, "ego_motion_given": not args.no_ego_motion, "pairs": [p.name for p in pairs]}
    done = _resumable(Path(args.json), header) if args.resume else {}
    plots = None if args.plots is None else Path(args.plots)
    reports, residuals, first = [], {}, {}
    for name, fn in methods.items():
        if name in done:
            print(f"{name}: reusing the result in {args.json} (--resume)")
            reports.append(done[name])
            continue
        if plots is None:
            collect = None
        else:
            from flowkit.eval.viz import rotated_residuals

            residuals[name] = []

            def collect(pair, comp, scored, name=name):
                gt = pair.compensated_gt()
                residuals[name].append(rotated_residuals(comp[scored], gt[scored]))
                first.setdefault(name, (pair, comp))
        reports.append(E.evaluate(fn, pairs, name=name, progress=True, on_prediction=collect,
                                  give_ego_motion=not args.no_ego_motion))
        if args.json:  # after every method, so an interrupted run can --resume
            _write_json(Path(args.json), {**header, "reports": [r.to_json() for r in reports]})
    points = sum(int(p.eval_mask().sum()) for p in pairs)
    ego = "methods estimate the ego motion" if args.no_ego_motion else "true ego motion given"
    ground = "; clouds already ground-removed, methods run with remove_ground=False" if ground_removed else ""
    print(f"data: {args.data} ({len(pairs)} pairs, {points} valid non-ground points before the 35 m box; "
          f"{ego}{ground})\n")
    print(E.comparison_table(reports, sort=args.sort))
    print("\nDynamic Normalized EPE per meta-class (lower is better; zero flow = 1.0); Static EPE and "
          "Threeway EPE in m/frame; ms/pair = median method time.")
    if args.details:
        for r in reports:
            print("\n" + r.to_markdown())
    if plots is not None:
        fresh = [r for r in reports if r.method in residuals]
        if len(fresh) < len(reports):
            print("\nnote: plots cover only the methods run now, not those reused with --resume")
        if fresh:
            _write_plots(plots, fresh, residuals, first, args.data)
    if args.json:
        _write_json(Path(args.json), {**header, "reports": [r.to_json() for r in reports]})
        print(f"\nwrote {args.json}")
    return 0
