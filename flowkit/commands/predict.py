"""``flowkit predict A B -o flow.npy``: per-point scene flow for one pair of point clouds."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

NAME = "predict"
HELP = "Predict per-point scene flow from cloud A (time t) to cloud B (time t+1) with an ONNX model."
DEFAULT_MODEL = "models/zeroflow.onnx"


def add_arguments(p):
    p.add_argument("pc_t", help="cloud at time t (.npy, .npz, KITTI .bin, .pcd, .ply, ...)")
    p.add_argument("pc_t1", help="cloud at time t+1")
    p.add_argument("-o", "--output", required=True, help="where to write the (N, 3) float32 flow (.npy)")
    p.add_argument("--model", default=DEFAULT_MODEL,
                   help=f"flowkit ONNX model (default: {DEFAULT_MODEL}, in the working directory or the source checkout)")
    p.add_argument("--ego-motion", default=None,
                   help="4x4 rigid transform frame t+1 <- frame t (.npy or whitespace text), or 'estimate'; "
                        "omit when both clouds are in one frame")
    p.add_argument("--key-t", default=None, help="array name inside an .npz for pc_t (default: points, then pc0)")
    p.add_argument("--key-t1", default=None, help="array name inside an .npz for pc_t1 (default: points, then pc0)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: one per core)")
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
    """np.save (one array) or np.savez (named arrays) to a temporary file, then rename into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=path.suffix, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            if arrays:
                np.savez(f, **arrays)
            else:
                np.save(f, array)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def run(args) -> int:
    from flowkit.estimator import Estimator
    from flowkit.io import read_points

    model = Path(args.model)
    if args.model == DEFAULT_MODEL and not model.exists():
        # A source checkout (pip install -e .) ships the default model next to the package.
        model = Path(__file__).resolve().parents[2] / DEFAULT_MODEL
    if not model.exists():
        raise FileNotFoundError(f"model file not found: {model} (pass --model PATH to a flowkit ONNX file)")
    pc_t = read_points(args.pc_t, key=args.key_t)
    pc_t1 = read_points(args.pc_t1, key=args.key_t1)
    ego = args.ego_motion
    if ego is not None and ego != "estimate":
        ego = _read_transform(ego)
    out = Path(args.output)
    if out.suffix != ".npy":
        raise ValueError(f"--output must end in .npy, got {out}")
    details = Path(args.details) if args.details else None
    if details is not None and details.suffix != ".npz":
        raise ValueError(f"--details must end in .npz, got {details}")
    est = Estimator(model, num_threads=args.threads)
    pred = est.predict_details(pc_t, pc_t1, ego_motion=ego)
    _save_atomic(out, pred.flow)
    if details is not None:
        ego_motion = pred.ego_motion if pred.ego_motion is not None else np.eye(4)
        _save_atomic(details, flow=pred.flow, ego_flow=pred.ego_flow, object_flow=pred.object_flow,
                     valid=pred.valid, ground=pred.ground, in_range=pred.in_range, predicted=pred.predicted,
                     ego_motion=ego_motion)
    t = pred.timings_ms
    print(f"{len(pred.flow)} points -> {out}  (network on {int(pred.predicted.sum())}, ground {int(pred.ground.sum())}, "
          f"out of range {int((~pred.in_range & pred.valid).sum())}, invalid {int((~pred.valid).sum())}; "
          f"{t['total']:.0f} ms)")
    return 0
