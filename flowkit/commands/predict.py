"""``flowkit predict A B -o flow.npy``: per-point scene flow for one pair of point clouds;
``flowkit predict --bag BAG [--topic T] -o OUT_DIR``: for every consecutive pair of a ROS bag."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from flowkit.fileutil import check_output_path
from flowkit.runtime.paths import MODEL_ENV, MODEL_NAME, default_model

NAME = "predict"
HELP = "Predict per-point scene flow from cloud A (time t) to cloud B (time t+1) with an ONNX model."


def add_arguments(p):
    p.add_argument("pc_t", nargs="?", help="cloud at time t (.npy, .npz, KITTI .bin, .pcd, .ply, ...)")
    p.add_argument("pc_t1", nargs="?", help="cloud at time t+1")
    p.add_argument("-o", "--output", required=True,
                   help="where to write the (N, 3) float32 flow (.npy); with --bag, a folder")
    p.add_argument("--bag", default=None, metavar="PATH",
                   help="a ROS1 .bag or ROS2 bag (folder, .db3 or .mcap) instead of two clouds: the flow of every "
                        "consecutive pair of its PointCloud2 messages goes to OUTPUT/000000.npy, ... with "
                        "OUTPUT/index.json (needs flowkit[ros]); the ego motion comes from the bag's /tf when it "
                        "reaches the clouds' frame, else it is estimated (--ego-motion tf|estimate|none forces one)")
    p.add_argument("--topic", default=None, help="with --bag: the PointCloud2 topic (default: the only one)")
    p.add_argument("--rerun", default=None, metavar="OUT.rrd",
                   help="also log the points coloured by their object motion, with arrows, to a rerun recording "
                        "(one frame per pair; needs flowkit[rerun])")
    p.add_argument("--model", default=None,
                   help=f"flowkit ONNX model (default: ${MODEL_ENV}, else {MODEL_NAME} here, else the shipped model)")
    p.add_argument("--ego-motion", default=None,
                   help="4x4 rigid transform frame t+1 <- frame t (.npy or whitespace text), or 'estimate'; "
                        "omit when both clouds are in one frame")
    p.add_argument("--key-t", default=None, help="array name inside an .npz for pc_t (default: points, then pc0)")
    p.add_argument("--key-t1", default=None,
                   help="array name inside an .npz for pc_t1 (default: points, then pc0; pc1 when pc_t1 is the "
                        "same .npz as pc_t and holds pc1)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: one per core)")
    p.add_argument("--no-refine", action="store_true",
                   help="skip the rigid refinement after the network (Estimator(refine=False): faster, "
                        "and real vehicles come out slower than they are)")
    p.add_argument("--details", default=None, metavar="PATH.npz",
                   help="also write ego_flow, object_flow, the valid/ground/in_range/predicted masks and "
                        "the ego motion used to this .npz")


def _read_transform(path: str) -> np.ndarray:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"--ego-motion file not found: {p}")
    try:
        return np.load(p) if p.suffix == ".npy" else np.loadtxt(p)
    except (OSError, ValueError) as exc:
        raise ValueError(f"--ego-motion {p}: cannot read a 4x4 matrix: {exc}") from None


def _save_atomic(path: Path, array=None, **arrays) -> None:
    """np.save (one array) or np.savez (named arrays), written atomically."""
    from flowkit.fileutil import atomic_write

    buf = io.BytesIO()
    if arrays:
        np.savez(buf, **arrays)
    else:
        np.save(buf, array)
    atomic_write(path, buf.getbuffer())


def _npz_files(path) -> list:
    try:
        with np.load(path, allow_pickle=False) as d:
            return list(d.files)
    except Exception:  # unreadable: read_points reports it with the file name
        return []


def _keys(args) -> tuple:
    """--key-t / --key-t1, with pc1 as the t+1 default when both clouds come from one .npz.

    ``flowkit predict pair.npz pair.npz`` would otherwise read pc0 twice and
    return the flow of a cloud to itself; reading one array twice is refused.
    """
    key_t, key_t1 = args.key_t, args.key_t1
    same_file = Path(args.pc_t).resolve() == Path(args.pc_t1).resolve()
    if not same_file:
        return key_t, key_t1
    if Path(args.pc_t).suffix.lower() == ".npz":
        files = _npz_files(args.pc_t)
        if key_t1 is None and "pc1" in files and key_t in (None, "pc0") and "points" not in files:
            key_t1 = "pc1"
        default = next((k for k in ("points", "pc0") if k in files), files[0] if len(files) == 1 else None)
        if (key_t or default) != (key_t1 or default):
            return key_t, key_t1
    elif key_t != key_t1:
        return key_t, key_t1
    raise ValueError(f"pc_t and pc_t1 both name the same array of {args.pc_t}; "
                     "pass --key-t / --key-t1 to pick two arrays of one .npz")


def run(args) -> int:
    from flowkit.data.io import read_points
    from flowkit.runtime.estimator import Estimator

    model = Path(args.model) if args.model else default_model()
    if not model.exists():
        raise FileNotFoundError(f"model file not found: {model} (pass --model PATH to a flowkit ONNX file, "
                                f"or set ${MODEL_ENV})")
    if args.bag is not None:
        if args.pc_t is not None or args.pc_t1 is not None:
            raise ValueError("give --bag or two clouds, not both")
        for flag, value in (("--details", args.details), ("--key-t", args.key_t), ("--key-t1", args.key_t1)):
            if value is not None:
                raise ValueError(f"{flag} is for two clouds, not --bag")
        return _run_bag(args, model)
    if args.pc_t is None or args.pc_t1 is None:
        raise ValueError("give two clouds (pc_t pc_t1), or --bag PATH")
    if args.topic is not None:
        raise ValueError("--topic needs --bag")
    key_t, key_t1 = _keys(args)
    pc_t = read_points(args.pc_t, key=key_t)
    pc_t1 = read_points(args.pc_t1, key=key_t1)
    ego = args.ego_motion
    if ego is not None and ego != "estimate":
        ego = _read_transform(ego)
    out = Path(args.output)
    if out.suffix != ".npy":
        raise ValueError(f"--output must end in .npy, got {out}")
    details = Path(args.details) if args.details else None
    if details is not None and details.suffix != ".npz":
        raise ValueError(f"--details must end in .npz, got {details}")
    check_output_path("--output", args.output, directory=False)
    check_output_path("--details", args.details, directory=False)
    est = Estimator(model, num_threads=args.threads, refine=not args.no_refine)
    pred = est.predict_details(pc_t, pc_t1, ego_motion=ego)
    _save_atomic(out, pred.flow)
    if details is not None:
        ego_motion = pred.ego_motion if pred.ego_motion is not None else np.eye(4)
        _save_atomic(details, flow=pred.flow, ego_flow=pred.ego_flow, object_flow=pred.object_flow,
                     valid=pred.valid, ground=pred.ground, in_range=pred.in_range, predicted=pred.predicted,
                     ego_motion=ego_motion)
    if args.rerun:
        from flowkit.eval.rerun_log import FlowRecording

        rec = FlowRecording(args.rerun)
        rec.log(frame=0, points=pc_t, flow=pred.flow, ego_motion=pred.ego_motion)
        rec.close()
        print(f"rerun recording -> {args.rerun}")
    t = pred.timings_ms
    print(f"{len(pred.flow)} points -> {out}  (network on {int(pred.predicted.sum())}, ground {int(pred.ground.sum())}, "
          f"out of range {int((~pred.in_range & pred.valid).sum())}, invalid {int((~pred.valid).sum())}; "
          f"{t['total']:.0f} ms)")
    return 0


def _run_bag(args, model: Path) -> int:
    """Every consecutive pair of the bag's clouds, one flow file per pair, resumable.

    Each flow is written atomically; ``index.json`` (rewritten after every pair) names the bag, topic,
    model and settings, so a re-run with the same ones skips the pairs already written, and one with
    others is refused instead of mixing outputs.
    """
    import hashlib
    import json
    import time

    from flowkit.data.bag import cloud_frame_id, tf_poses
    from flowkit.data.io import read_bag
    from flowkit.runtime.estimator import Estimator

    if args.ego_motion not in (None, "tf", "estimate", "none"):
        raise ValueError(f"with --bag, --ego-motion is 'tf', 'estimate' or 'none' (default: tf when the bag "
                         f"has it, else estimate), got {args.ego_motion!r}")
    pose_at = None
    if args.ego_motion in (None, "tf"):
        frame = cloud_frame_id(args.bag, args.topic)
        pose_at = tf_poses(args.bag, frame)
        if pose_at is None and args.ego_motion == "tf":
            raise ValueError(f"{args.bag}: no /tf or /tf_static transforms reach the clouds' frame {frame!r}")
        print(f"ego motion: {'/tf (frame ' + repr(frame) + ')' if pose_at else 'estimated (no /tf for ' + repr(frame) + ')'}",
              flush=True)
    ego = None if args.ego_motion == "none" else ("tf" if pose_at else "estimate")
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--output {out}: with --bag it is a folder, and this is a file")
    out.mkdir(parents=True, exist_ok=True)
    settings = {"bag": str(Path(args.bag).resolve()), "topic": args.topic, "ego_motion": ego,
                "refine": not args.no_refine,
                "model_sha256": hashlib.sha256(model.read_bytes()).hexdigest()}
    index_path = out / "index.json"
    index = {"settings": settings, "pairs": []}
    if index_path.exists():
        old = json.loads(index_path.read_text())
        if old.get("settings") != settings:
            raise ValueError(f"--output {out} holds flows of another bag, topic, model or setting "
                             f"({index_path}); give an empty folder")
        index = old
    done = {e["file"] for e in index["pairs"] if "skipped" in e or (out / e["file"]).exists()}
    est = Estimator(model, num_threads=args.threads, refine=not args.no_refine)
    rec = None
    if args.rerun:
        from flowkit.eval.rerun_log import FlowRecording

        rec = FlowRecording(args.rerun)
    prev = None
    t_start = time.perf_counter()
    for k, (stamp, points) in enumerate(read_bag(args.bag, topic=args.topic)):
        if prev is not None:
            name = f"{k - 1:06d}.npy"
            if name not in done and (len(prev[1]) == 0 or len(points) == 0):
                # A driver may publish an empty sweep (start-up, dropout): no flow for its pairs.
                _record(index, {"file": name, "timestamp_t": prev[0], "timestamp_t1": stamp,
                                "points": int(len(prev[1])), "skipped": "an empty cloud"})
                print(f"pair {k - 1}: skipped (an empty cloud)", flush=True)
            elif name not in done:
                motion = ego
                if ego == "tf":
                    P0, P1 = pose_at(prev[0]), pose_at(stamp)
                    # frame t+1 <- frame t from the two poses; outside the recorded /tf span: estimated
                    motion = np.linalg.solve(P1, P0) if P0 is not None and P1 is not None else "estimate"
                pred = est.predict_details(prev[1], points, ego_motion=motion)
                _save_atomic(out / name, pred.flow)
                _record(index, {
                    "file": name, "timestamp_t": prev[0], "timestamp_t1": stamp, "points": int(len(prev[1])),
                    "ego_motion": None if pred.ego_motion is None else pred.ego_motion.tolist(),
                    "ego_source": "none" if ego is None else "tf" if not isinstance(motion, str) else "estimated",
                    "ms": round(pred.timings_ms["total"], 1)})
                if k % 20 == 0:  # the index every 20 pairs and at the end: a long bag must not rewrite it per pair
                    _write_index(index_path, index)
                print(f"pair {k - 1}: {len(prev[1])} points -> {out / name} ({pred.timings_ms['total']:.0f} ms)",
                      flush=True)
                if rec is not None:
                    rec.log(frame=k - 1, points=prev[1], flow=pred.flow, ego_motion=pred.ego_motion,
                            timestamp_s=prev[0])
        prev = (stamp, points)
    _write_index(index_path, index)
    if rec is not None:
        rec.close()
        print(f"rerun recording -> {args.rerun} (pairs computed in this run)")
    if prev is None:
        raise ValueError(f"{args.bag}: the topic holds no messages")
    print(f"{len(index['pairs'])} pairs in {out} ({time.perf_counter() - t_start:.1f} s); index: {index_path}")
    return 0


def _record(index: dict, entry: dict) -> None:
    """Put one pair's entry in the index, replacing an earlier one of the same file."""
    index["pairs"] = [e for e in index["pairs"] if e["file"] != entry["file"]] + [entry]


def _write_index(path: Path, index: dict) -> None:
    import json

    from flowkit.fileutil import atomic_write

    index["pairs"].sort(key=lambda e: e["file"])
    atomic_write(path, json.dumps(index, indent=1).encode())

