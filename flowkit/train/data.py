"""Training data for the student: gather sequences, turn labelled pairs into samples, augment, batch.

Stage 1 (:func:`gather_sim`, :func:`gather_dir`, :func:`gather_av2`) puts every
source into one on-disk form, the project's sequence format
(:func:`flowkit.data.io.write_sequence`), so that the pseudo-label store and Ray
workers read sequences by path and a re-run skips what is already there.

Stage 2 (:func:`pair_samples`) runs the runtime's own preprocessing,
:func:`flowkit.runtime.preprocess.prepare_pair` (ego compensation into frame t+1,
ground removal with :func:`flowkit.runtime.ground.ground_mask`), once per pair and
keeps the non-ground points near the grid together with their training
target: the pseudo-label's object motion in frame t+1's axes, which is what
the network predicts (the runtime adds the ego part back). Augmentation
(:func:`augment`) then rotates/flips these clouds and targets together, and
:func:`to_inputs` voxelizes them with the same shared code the runtime uses,
so training never sees features the runtime would compute differently.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowkit.fileutil import atomic_write_fileobj
from flowkit.runtime import preprocess as pp
from flowkit.runtime.geometry import finite_rows

SIM_FRAMES = 10


# -- stage 1: sequences ---------------------------------------------------------------------------
def sim_name(split: str, seed: int, style: str = "boxes") -> str:
    return f"sim-{split}-{seed:07d}" + ("" if style == "boxes" else f"-{style}")


def gather_sim(split: str, count: int, out_dir, frames: int = SIM_FRAMES, start: int = 0,
               progress: bool = True, indices=None, workers: int | None = 1, style: str = "boxes") -> dict:
    """Render ``count`` sequences of a sim split into ``out_dir/<name>``; returns ``{name: path}``.

    ``indices`` (optional) picks sequences of the split by position instead
    (``count`` and ``start`` are then ignored). ``workers`` > 1 (None: one per
    CPU core) renders that many sequences at once in separate processes (rendering
    is the slow part of a large split: docs/sim.md gives its cost).

    A sequence whose manifest exists is not rendered again (the sim is
    deterministic in the seed, so the files would be identical) unless its
    manifest was written by another sim version or holds another frame count.
    ``style="mesh"`` renders the mesh world (its sequences are named ``...-mesh``).
    """
    from tqdm.auto import tqdm

    from flowkit.sim import SIM_VERSION, split_seeds

    if indices is not None:
        every = split_seeds(split, max(indices) + 1)
        seeds = [every[i] for i in indices]
    else:
        seeds = split_seeds(split, count, start)
    out, todo = {}, []
    for seed in seeds:
        name = sim_name(split, seed, style)
        path = Path(out_dir) / name
        meta = {"sim_version": SIM_VERSION, "seed": int(seed), "frames": int(frames)}
        if style != "boxes":  # box-world manifests keep their old form (and stay valid)
            meta["style"] = style
        out[name] = path
        if not _cached_sim(path, meta):
            todo.append((path, name, meta))
    with tqdm(total=len(seeds), initial=len(seeds) - len(todo), desc=f"sim {split} sequences",
              disable=not progress) as bar:
        run_jobs(_render_sim, todo, workers, bar)
    return out


def run_jobs(fn, jobs: list, workers: int | None, bar=None) -> list:
    """``[fn(*job) for job in jobs]``, in up to ``workers`` processes (None: one per CPU core) when
    there are several jobs.

    ``fn`` must be a module-level function (worker processes import it by name); ``bar``, a tqdm
    bar, ticks once per finished job. Results come back in job order."""
    from concurrent.futures import ProcessPoolExecutor

    if workers is None:
        workers = os.cpu_count() or 1
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers must be an int >= 1 or None, got {workers!r}")
    out = []
    if workers == 1 or len(jobs) <= 1:
        results = (fn(*job) for job in jobs)
        pool = None
    else:
        pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)))
        results = pool.map(fn, *zip(*jobs))
    try:
        for r in results:
            out.append(r)
            if bar is not None:
                bar.update()
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return out


def _render_sim(path: Path, name: str, meta: dict) -> None:
    """Render one sim sequence (module level so that worker processes can run it)."""
    from flowkit.data.io import write_sequence
    from flowkit.sim import make_sequence

    frames = make_sequence(meta["seed"], frames=meta["frames"], style=meta.get("style", "boxes"))
    write_sequence(path, frames, name=name, meta=meta)


def _cached_sim(path: Path, meta: dict) -> bool:
    """True when ``path`` holds a complete render with exactly this sim version, seed and frame count."""
    from flowkit.data.io import MANIFEST, read_manifest

    if not (path / MANIFEST).exists():
        return False
    try:
        manifest = read_manifest(path)
    except ValueError:
        return False  # unreadable or foreign manifest: render again
    return manifest.get("meta") == meta and len(manifest["frames"]) == meta["frames"]


def gather_dir(data_dir) -> dict:
    """Sequences of a user directory: every sub-directory with a ``manifest.json`` (or the directory itself)."""
    from flowkit.data.io import MANIFEST

    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise FileNotFoundError(f"--data directory not found: {data_dir}")
    if (data_dir / MANIFEST).exists():
        return {data_dir.name: data_dir}
    found = {p.name: p for p in sorted(data_dir.iterdir()) if (p / MANIFEST).exists()}
    if not found:
        av2 = gather_av2(data_dir, data_dir / "_flowkit_sequences")
        if av2:
            return av2
        raise ValueError(f"--data {data_dir} holds no sequence (no sub-directory with {MANIFEST}, "
                         f"no Argoverse 2 log with sensors/lidar/*.feather); see docs/data_format.md")
    return found


def _quat_to_matrix(qw, qx, qy, qz) -> np.ndarray:
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    w, x, y, z = qw / n, qx / n, qy / n, qz / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_av2_log(log_dir) -> list:
    """Frames of one Argoverse 2 sensor log: ``sensors/lidar/<ns>.feather`` + ``city_SE3_egovehicle.feather``.

    Points are in the ego frame (AV2 stores sweeps that way); the pose of each
    sweep is the city <- ego transform at its timestamp. No labels are read.
    """
    import pyarrow.feather as feather

    from flowkit.data.frame import Frame
    from flowkit.data.io import read_points

    log_dir = Path(log_dir)
    sweeps = sorted((log_dir / "sensors" / "lidar").glob("*.feather"))
    table = feather.read_table(log_dir / "city_SE3_egovehicle.feather").to_pydict()
    poses = {}
    for i, ts in enumerate(table["timestamp_ns"]):
        T = np.eye(4)
        T[:3, :3] = _quat_to_matrix(table["qw"][i], table["qx"][i], table["qy"][i], table["qz"][i])
        T[:3, 3] = [table["tx_m"][i], table["ty_m"][i], table["tz_m"][i]]
        poses[int(ts)] = T
    frames = []
    for path in sweeps:
        ts = int(path.stem)
        if ts not in poses:
            raise ValueError(f"{path}: no pose for timestamp {ts} in city_SE3_egovehicle.feather")
        frames.append(Frame(points=read_points(path), pose=poses[ts], timestamp=ts * 1e-9))
    return frames


def gather_av2(root, out_dir) -> dict:
    """Convert every AV2 log under ``root`` (directories with ``sensors/lidar``) to the sequence format."""
    from flowkit.data.io import MANIFEST, write_sequence

    logs = [p for p in sorted(Path(root).iterdir()) if (p / "sensors" / "lidar").is_dir()]
    out = {}
    for log in logs:
        path = Path(out_dir) / log.name
        if not (path / MANIFEST).exists():
            write_sequence(path, read_av2_log(log), name=log.name)
        out[log.name] = path
    return out


# -- stage 2: samples -----------------------------------------------------------------------------
@dataclass
class Sample:
    """One training pair after preprocessing, before augmentation and voxelization.

    ``pc_t`` (n, 3): non-ground points of frame t, ego-compensated into frame
    t+1; ``pc_t1`` (m, 3): non-ground points of frame t+1; ``target`` (n, 3):
    object motion of each ``pc_t`` point in frame t+1's axes (NaN: no label).
    """

    pc_t: np.ndarray
    pc_t1: np.ndarray
    target: np.ndarray
    frame_rate_hz: float = 10.0
    name: str = ""


def crop_grid(grid: pp.Grid) -> pp.Grid:
    """The grid's z range with a square that holds the grid under any rotation about z.

    Samples are cropped to it (not to the grid) so that a rotated sample still
    fills the model's whole range.
    """
    half = max(abs(v) for v in (*grid.x_range, *grid.y_range)) * math.sqrt(2.0)
    size = grid.pillar_size[0]
    half = math.ceil(half / size) * size
    return pp.Grid(x_range=(-half, half), y_range=(-half, half), z_range=grid.z_range,
                   pillar_size=(size, size))


def make_sample(xyz_t, xyz_t1, label_flow, grid: pp.Grid, ego_motion=None, frame_rate_hz: float = 10.0,
                name: str = "") -> Sample:
    """A :class:`Sample` from two raw clouds and a flow label of ``xyz_t`` in the AV2 convention.

    Uses :func:`flowkit.runtime.preprocess.prepare_pair` (the runtime's compensation
    and ground removal); the target is ``xyz_t + label - compensated(xyz_t)``,
    i.e. what the network must add to the compensated point.
    """
    xyz_t = np.asarray(xyz_t, dtype=np.float32)[:, :3]
    xyz_t1 = np.asarray(xyz_t1, dtype=np.float32)[:, :3]
    box = crop_grid(grid)
    pair = pp.prepare_pair(xyz_t, xyz_t1, box, ego_motion=ego_motion, remove_ground=True)
    keep_t = pp.in_range(pair.xyz_t, box) & ~pair.ground_t
    keep_t1 = pp.in_range(xyz_t1, box) & ~pair.ground_t1
    target = (xyz_t.astype(np.float64) + label_flow - pair.xyz_t).astype(np.float32)
    target[~finite_rows(target)] = np.nan
    return Sample(pair.xyz_t[keep_t].copy(), xyz_t1[keep_t1].copy(), target[keep_t], frame_rate_hz, name)


def samples_from_frames(frames, labels, grid: pp.Grid, name: str = "seq") -> list[Sample]:
    """Samples of one sequence; ``labels[t]`` has ``flow`` and ``valid`` for frame t (pseudo or true)."""
    out = []
    for t in range(len(frames) - 1):
        a, b = frames[t], frames[t + 1]
        flow = np.array(labels[t]["flow"], dtype=np.float32)
        flow[~np.asarray(labels[t]["valid"], bool)] = np.nan
        dt = b.timestamp - a.timestamp
        out.append(make_sample(a.points, b.points, flow, grid, ego_motion=a.ego_motion_to(b),
                               frame_rate_hz=1.0 / dt if dt > 0 else 10.0, name=f"{name}/{t:06d}"))
    return out


def save_samples(path, samples: list[Sample], key: str) -> None:
    """All samples of one sequence in one .npz (written atomically), tagged with ``key``."""
    arrays = {"key": np.str_(key), "names": np.array([s.name for s in samples]),
              "rates": np.array([s.frame_rate_hz for s in samples]),
              "n_t": np.array([len(s.pc_t) for s in samples]), "n_t1": np.array([len(s.pc_t1) for s in samples]),
              "pc_t": np.concatenate([s.pc_t for s in samples]), "pc_t1": np.concatenate([s.pc_t1 for s in samples]),
              "target": np.concatenate([s.target for s in samples])}
    atomic_write_fileobj(path, lambda fh: np.savez(fh, **arrays))  # a file: np.savez would add .npz to a path


def load_samples(path, key: str | None = None) -> list[Sample] | None:
    """Samples saved by :func:`save_samples`; None when missing, unreadable or made with another key."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        with np.load(path) as d:
            if key is not None and str(d["key"]) != key:
                return None
            ct, ct1 = np.r_[0, np.cumsum(d["n_t"])], np.r_[0, np.cumsum(d["n_t1"])]
            pc_t, pc_t1, target = d["pc_t"], d["pc_t1"], d["target"]
            return [Sample(pc_t[ct[i]:ct[i + 1]], pc_t1[ct1[i]:ct1[i + 1]], target[ct[i]:ct[i + 1]],
                           float(d["rates"][i]), str(d["names"][i])) for i in range(len(d["names"]))]
    except Exception:  # a damaged cache file is rebuilt, never trusted
        return None


def sample_key(label_key: str, grid: pp.Grid) -> str:
    """Cache key of a sequence's samples: its label key plus the grid (the crop depends on it)."""
    import hashlib
    from dataclasses import asdict

    from flowkit.runtime.ground import GroundConfig

    text = json.dumps({"labels": label_key, "grid": grid.to_dict(), "ground": asdict(GroundConfig()), "v": 1},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


# -- augmentation and batching ---------------------------------------------------------------------
def augment(sample: Sample, rng: np.random.Generator, max_yaw_deg: float = 180.0,
            flip_prob: float = 0.5) -> Sample:
    """Rotate about z by a random yaw and mirror y with probability ``flip_prob``.

    Both clouds and the target vectors get the same linear map, so the
    augmented target is exactly the flow of the augmented scene. It runs
    before voxelization, so pillar features are computed from the moved
    points by the shared code.
    """
    yaw = np.deg2rad(rng.uniform(-max_yaw_deg, max_yaw_deg)) if max_yaw_deg > 0 else 0.0
    c, s = math.cos(yaw), math.sin(yaw)
    A = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)
    if flip_prob > 0 and rng.random() < flip_prob:
        A = A @ np.diag([1.0, -1.0, 1.0]).astype(np.float32)
    return Sample(sample.pc_t @ A.T, sample.pc_t1 @ A.T, sample.target @ A.T, sample.frame_rate_hz, sample.name)


def to_inputs(sample: Sample, grid: pp.Grid):
    """(PairInputs, target rows of the network output) for one sample, via the shared voxelization."""
    pair = pp.prepare_pair(sample.pc_t, sample.pc_t1, grid, remove_ground=False)
    return pair, sample.target[pair.t.point_index]


def speed_weights(target: np.ndarray, frame_rate_hz) -> np.ndarray:
    """ZeroFlow's speed weighting ``clip(1.8 s - 0.8, 0.1, 1.0)``, ``s`` in m/s."""
    s = np.linalg.norm(target, axis=1) * np.asarray(frame_rate_hz)
    return np.clip(1.8 * s - 0.8, 0.1, 1.0).astype(np.float32)
