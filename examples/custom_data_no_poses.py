"""Scene flow on your own lidar files when you have no poses and no ground masks.

Give it a folder of sweeps in time order (KITTI ``.bin``, ``.pcd``, ``.ply``,
``.npy`` ...; sorted by file name). For each consecutive pair it

1. reads both files with :func:`flowkit.data.io.read_points`,
2. finds the ground (:func:`flowkit.runtime.ground.ground_mask`, no map needed),
3. estimates the ego motion (:func:`flowkit.runtime.egomotion.estimate`, ICP on the
   non-ground points), chaining the motions into a trajectory (odometry),
4. computes the flow in the Argoverse 2 convention (``pc_t + flow`` lies in
   ``pc_t1``'s frame, ego motion included) with the ONNX model when
   ``--model`` is given, else with the nearest-neighbour baseline,

and writes ``flow_XXXXX.npy`` (one row per point of sweep XXXXX) and
``poses.npy`` (sweep -> first sweep, 4x4 each) to ``--out``.

Without a folder it first writes a short synthetic drive as KITTI .bin files
(or PCD with ``--format pcd``) to a temporary folder, the way a logger would,
and also prints the error of the estimated ego motion against the drive's
true poses.

    python examples/custom_data_no_poses.py                        # synthetic drive, KITTI .bin
    python examples/custom_data_no_poses.py --format pcd --frames 4
    python examples/custom_data_no_poses.py my_sweeps/ --model models/zeroflow.onnx --out flows/
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from flowkit.data import io
from flowkit.eval.baselines import nearest_neighbor_flow
from flowkit.fileutil import atomic_write
from flowkit.runtime.egomotion import estimate
from flowkit.runtime.geometry import invert_rigid, rigid_flow
from flowkit.runtime.ground import ground_mask

EXTENSIONS = (".bin", ".pcd", ".ply", ".npy", ".feather", ".txt", ".xyz", ".csv")


def write_synthetic_drive(directory: Path, frames: int, fmt: str, seed: int = 7) -> list:
    """Render a sim drive and store only the points, as a logger would; returns the true poses."""
    from flowkit.sim import make_sequence

    sweeps = make_sequence(seed, frames=frames)
    for k, sweep in enumerate(sweeps):
        path = directory / f"{k:06d}.{fmt}"
        if fmt == "bin":
            io.write_kitti_bin(path, sweep.points)
        else:
            io.write_pcd(path, sweep.points)
    return [s.pose for s in sweeps]


def sweep_files(directory: Path) -> list:
    files = sorted(p for p in Path(directory).iterdir() if p.suffix.lower() in EXTENSIONS)
    if len(files) < 2:
        raise FileNotFoundError(f"{directory}: need at least two sweeps with one of {EXTENSIONS}, found {len(files)}")
    return files


def _save(path: Path, array: np.ndarray) -> None:
    """np.save through a temporary file: a crash never leaves half a file."""
    def write(tmp):
        with open(tmp, "wb") as fh:
            np.save(fh, array)

    atomic_write(path, write)


def run(directory: Path, out: Path, model: str | None = None, true_poses=None, threads: int = 2) -> dict:
    """Process every consecutive pair in ``directory``; returns a summary (also printed)."""
    out.mkdir(parents=True, exist_ok=True)
    estimator = None
    if model:
        import flowkit

        estimator = flowkit.Estimator(model, num_threads=threads)
    files = sweep_files(directory)
    poses = [np.eye(4)]  # sweep k -> sweep 0, from the chained ego motions
    summary = {"pairs": [], "method": "onnx model" if estimator else "nearest-neighbour baseline"}
    print(f"{len(files)} sweeps in {directory}; flow by the {summary['method']}")
    print(f"{'pair':>9} {'points':>7} {'ground':>7} {'ego |t|':>8} {'yaw':>7} {'moving':>7}" +
          (f" {'ego err':>8}" if true_poses is not None else ""))
    prev = io.read_points(files[0])
    last_ego = None
    for k in range(1, len(files)):
        cur = io.read_points(files[k])
        ground = ground_mask(prev)
        # frame k <- frame k-1; the previous motion is the starting guess
        # (constant velocity), which keeps fast drives inside ICP's capture range.
        ego = last_ego = estimate(prev, cur, init=last_ego)
        poses.append(poses[-1] @ invert_rigid(ego))
        if estimator is not None:
            flow = estimator.predict(prev, cur, ego_motion=ego)
        else:
            flow = nearest_neighbor_flow(prev, cur, ego_motion=ego)
        # Object motion = flow minus the ego part. Over 0.25 m per sweep (2.5 m/s
        # at 10 Hz) counts as moving: below that, nearest-neighbour matches
        # between different lidar samplings of the same surface are noise.
        obj = flow - rigid_flow(ego, prev[:, :3].astype(np.float64))
        movers = int((np.linalg.norm(obj, axis=1) > 0.25).sum())
        _save(out / f"flow_{k - 1:06d}.npy", flow.astype(np.float32))
        row = {"pair": (k - 1, k), "points": len(prev), "ground_share": float(ground.mean()),
               "translation_m": float(np.linalg.norm(ego[:3, 3])),
               "yaw_deg": float(np.degrees(np.arctan2(ego[1, 0], ego[0, 0]))), "movers": movers}
        line = (f"{k - 1:>4}->{k:<4} {len(prev):>7} {100 * row['ground_share']:>6.1f}% "
                f"{row['translation_m']:>7.2f}m {row['yaw_deg']:>6.2f}° {movers:>7}")
        if true_poses is not None:
            truth = invert_rigid(true_poses[k]) @ true_poses[k - 1]
            row["ego_error_cm"] = float(100 * np.linalg.norm((invert_rigid(truth) @ ego)[:3, 3]))
            line += f" {row['ego_error_cm']:>6.2f}cm"
        print(line)
        summary["pairs"].append(row)
        prev = cur
    _save(out / "poses.npy", np.stack(poses))
    summary["poses"] = np.stack(poses)
    print(f"wrote {len(files) - 1} flow files and poses.npy to {out}")
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("directory", nargs="?", help="folder of sweeps in time order (default: a synthetic drive)")
    p.add_argument("--model", help="flowkit ONNX model (default: nearest-neighbour baseline)")
    p.add_argument("--out", help="output folder (default: <directory>/flowkit_out; for the synthetic "
                                  "drive a temporary folder, deleted at the end)")
    p.add_argument("--format", choices=("bin", "pcd"), default="bin", help="file format of the synthetic drive")
    p.add_argument("--frames", type=int, default=5, help="sweeps in the synthetic drive")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    if args.model and not Path(args.model).exists():
        print(f"model not found: {args.model}", file=sys.stderr)
        return 2
    if args.directory:
        directory = Path(args.directory)
        run(directory, Path(args.out or directory / "flowkit_out"), args.model, threads=args.threads)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp) / "sweeps"
        directory.mkdir()
        poses = write_synthetic_drive(directory, args.frames, args.format)
        out = Path(args.out) if args.out else Path(tmp) / "out"
        run(directory, out, args.model, true_poses=poses, threads=args.threads)
    if not args.out:
        print(f"{tmp} was a temporary folder and is now deleted; pass --out DIR to keep the flow files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
