"""Pseudo-labels at scale: a resumable per-frame store and a Ray fan-out.

Store layout, one directory per sequence::

    OUT/<sequence>/000000.npz ...   one file per labelled frame (every frame but the last):
                                    flow (N,3) float32 in the AV2 convention, valid (N,) bool,
                                    ground (N,) bool, key (str), teacher (json str)
    OUT/<sequence>/_done.json       written last: the key and the number of frames

``key`` is a SHA-256 over the label format version, the teacher's name and
config (minus thread count and progress display, which do not change what is
computed), the ground-removal config, and the input points, poses and
timestamps. Every file is written to a temporary name and moved into place
with ``os.replace``, so a killed run never leaves a half-written label. A
re-run skips sequences whose ``_done.json`` carries the same key; a killed
run resumes (pair teachers resume frame by frame, sequence teachers refit the
unfinished sequence, deterministically). Files with a *different* key are
never reused: the run stops with :class:`LabelMismatchError` unless
``overwrite=True``.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from flowkit.fileutil import atomic_write_fileobj
from flowkit.runtime.ground import GroundConfig

FORMAT = 1
DONE = "_done.json"
_NOT_HASHED = ("num_threads", "progress")


class LabelMismatchError(ValueError):
    """Existing labels were made by another teacher config or from other input."""


# -- teachers -----------------------------------------------------------------
def make_teacher(teacher="eulerflow", config: dict | None = None):
    """A teacher instance from a name (``"eulerflow"``, ``"nsfp"``) or an instance (returned as is)."""
    from flowkit.train.teachers import TEACHERS

    if isinstance(teacher, str):
        if teacher not in TEACHERS:
            raise ValueError(f"teacher must be one of {sorted(TEACHERS)}, got {teacher!r}")
        return TEACHERS[teacher](**(config or {}))
    if config:
        raise ValueError("teacher_config applies only when teacher is given by name")
    if not hasattr(teacher, "fit") or not hasattr(teacher, "config_dict"):
        raise TypeError(f"teacher must be a name or a teacher object with fit() and config_dict(), got {type(teacher).__name__}")
    return teacher


def _timestamps(frames):
    """Frame timestamps, or None when frames carry none (missing, or all equal as in unlabelled dumps)."""
    ts = [getattr(f, "timestamp", None) for f in frames]
    if any(t is None for t in ts):
        return None
    ts = np.asarray(ts, dtype=np.float64)
    return None if np.all(ts == ts[0]) else ts


def label_key(teacher, frames, ground_config: GroundConfig) -> str:
    """Hash of everything that determines a sequence's labels."""
    config = {k: v for k, v in teacher.config_dict().items() if k not in _NOT_HASHED}
    head = {"format": FORMAT, "teacher": teacher.name, "config": config, "ground": asdict(ground_config)}
    h = hashlib.sha256(json.dumps(head, sort_keys=True, default=str).encode())
    for f in frames:
        h.update(np.ascontiguousarray(np.asarray(f.points)[:, :3], dtype=np.float32).tobytes())
        h.update(np.ascontiguousarray(f.pose, dtype=np.float64).tobytes())
    ts = _timestamps(frames)
    if ts is not None:
        h.update(ts.tobytes())
    return h.hexdigest()


# -- store ----------------------------------------------------------------------


def frame_path(seq_dir: Path, t: int) -> Path:
    return Path(seq_dir) / f"{t:06d}.npz"


def write_label(seq_dir: Path, t: int, label: dict, key: str, teacher_json: str) -> None:
    atomic_write_fileobj(frame_path(seq_dir, t), lambda fh: np.savez(
        fh, flow=label["flow"], valid=label["valid"], ground=label["ground"],
        key=np.str_(key), teacher=np.str_(teacher_json)))


def read_labels(seq_dir, key: str | None = None) -> list[dict]:
    """Labels of one finished sequence, in frame order (checks ``key`` when given)."""
    seq_dir = Path(seq_dir)
    done = seq_dir / DONE
    if not done.exists():
        raise FileNotFoundError(f"{seq_dir} holds no finished labels ({DONE} missing)")
    meta = json.loads(done.read_text())
    if key is not None and meta["key"] != key:
        raise LabelMismatchError(f"labels in {seq_dir} were made with key {meta['key'][:12]}..., expected {key[:12]}...")
    out = []
    for t in range(meta["frames"]):
        with np.load(frame_path(seq_dir, t)) as d:
            out.append({k: d[k] for k in ("flow", "valid", "ground")})
    return out


def _stored_keys(seq_dir: Path) -> dict:
    """Key of each frame file already present (t -> key) and of the done marker (-1 -> key)."""
    keys = {}
    if not seq_dir.is_dir():
        return keys
    for p in sorted(seq_dir.glob("[0-9]*.npz")):
        try:
            with np.load(p) as d:
                keys[int(p.stem)] = str(d["key"])
        except Exception:  # unreadable (e.g. truncated by a disk error): recompute it
            keys[int(p.stem)] = None
    if (seq_dir / DONE).exists():
        keys[-1] = json.loads((seq_dir / DONE).read_text()).get("key")
    return keys


# -- one sequence ------------------------------------------------------------------
def _load_frames(source):
    if isinstance(source, (str, os.PathLike)):
        from flowkit.data.io import read_sequence

        seq = read_sequence(source)
        return list(getattr(seq, "frames", seq))
    return list(source)


def label_sequence(name: str, source, teacher, out_dir, ground_config: GroundConfig | None = None,
                   overwrite: bool = False, progress: bool = False) -> str:
    """Label one sequence into ``out_dir/name``; returns "skipped", "labelled" or "resumed"."""
    from flowkit.train.teachers.prior import progress as bar_for
    from flowkit.train.teachers.sequence import label_frames, prepare_frames, to_frame_flow

    ground_config = ground_config or GroundConfig()
    frames = _load_frames(source)
    if len(frames) < 2:
        raise ValueError(f"sequence {name!r} needs at least two frames, got {len(frames)}")
    key = label_key(teacher, frames, ground_config)
    seq_dir = Path(out_dir) / name
    stored = _stored_keys(seq_dir)
    stale = sorted(t for t, k in stored.items() if k is not None and k != key)
    if stale and not overwrite:
        raise LabelMismatchError(
            f"{seq_dir} holds labels made with another teacher config or input "
            f"(key {stored[stale[0]][:12]}..., this run {key[:12]}...); use another output "
            f"directory or overwrite=True")
    if stored.get(-1) == key and all(stored.get(t) == key for t in range(len(frames) - 1)):
        return "skipped"
    seq_dir.mkdir(parents=True, exist_ok=True)
    if stale:
        for t in stale:
            (seq_dir / DONE if t < 0 else frame_path(seq_dir, t)).unlink(missing_ok=True)
        stored = {t: k for t, k in stored.items() if k == key}
    teacher_json = json.dumps({"teacher": teacher.name, **teacher.config_dict()}, default=str)
    todo = [t for t in range(len(frames) - 1) if stored.get(t) != key]
    resumed = len(todo) < len(frames) - 1
    if teacher.name == "eulerflow":
        labels = label_frames(frames, teacher, ground_config, timestamps=_timestamps(frames))
        for t in todo:
            write_label(seq_dir, t, labels[t], key, teacher_json)
    else:
        # Pair teachers: fit and store pair by pair so that a killed run loses one pair at most.
        prep = prepare_frames(frames, ground_config)
        bar = bar_for(len(todo), f"{name} pairs", progress)
        for t in todo:
            motion = teacher.fit(prep.clouds[t], prep.clouds[t + 1])
            flow = to_frame_flow(prep, t, motion)
            write_label(seq_dir, t, {"flow": flow, "valid": np.isfinite(flow).all(axis=1),
                                     "ground": prep.ground[t]}, key, teacher_json)
            bar.update(1)
        bar.close()
    atomic_write_fileobj(seq_dir / DONE, lambda fh: fh.write(json.dumps(
        {"key": key, "frames": len(frames) - 1, "teacher": json.loads(teacher_json)}, indent=1).encode()))
    return "resumed" if resumed else "labelled"


# -- many sequences ----------------------------------------------------------------
def _named(sequences) -> list[tuple[str, object]]:
    if isinstance(sequences, dict):
        items = list(sequences.items())
    else:
        items = []
        for i, s in enumerate(sequences):
            name = Path(s).name if isinstance(s, (str, os.PathLike)) else f"seq_{i:04d}"
            items.append((name, s))
    names = [n for n, _ in items]
    if len(set(names)) != len(names):
        raise ValueError(f"sequence names must be unique, got {names}")
    for n in names:
        if not n or "/" in n or n.startswith("."):
            raise ValueError(f"invalid sequence name {n!r}")
    return items


def _ray_task(name, source, teacher_name, config, out_dir, ground_config, overwrite, progress):
    from flowkit.train.teachers import prior

    try:
        from ray.experimental.tqdm_ray import tqdm as ray_tqdm

        prior._Progress.factory = ray_tqdm
    except ImportError:
        pass
    teacher = make_teacher(teacher_name, config)
    return label_sequence(name, source, teacher, out_dir, ground_config, overwrite, progress)


def pseudolabel(sequences, teacher="eulerflow", out_dir="pseudolabels", *, teacher_config: dict | None = None,
                address: str | None = None, num_cpus: int | None = None, backend: str = "ray",
                threads: int = 1, ground_config: GroundConfig | None = None, overwrite: bool = False,
                progress: bool = True) -> dict:
    """Pseudo-label many sequences; returns ``{name: "labelled" | "resumed" | "skipped"}``.

    ``sequences``: a dict ``{name: frames or directory}`` or a list of
    directories (named after the directory) or of frame lists (``seq_0000``...).
    ``backend="ray"`` runs one Ray task per sequence, each with ``threads``
    CPUs and torch threads: on an existing cluster when ``address`` is given
    (or Ray is already initialized), else on a local Ray runtime with
    ``num_cpus`` CPUs (all by default) that is shut down afterwards.
    ``backend="local"`` runs in this process, one sequence after another. Both
    give identical labels for the same teacher config and ``threads``.
    """
    items = _named(sequences)
    probe = make_teacher(teacher, teacher_config)
    name = probe.name
    config = {**probe.config_dict(), "num_threads": int(threads)}
    ground_config = ground_config or GroundConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    from tqdm.auto import tqdm

    results = {}
    if backend == "local":
        config["progress"] = progress
        t = make_teacher(name, config)
        for seq_name, source in tqdm(items, desc="sequences", disable=not progress):
            results[seq_name] = label_sequence(seq_name, source, t, out_dir, ground_config, overwrite, progress)
        return results
    if backend != "ray":
        raise ValueError(f"backend must be 'ray' or 'local', got {backend!r}")
    try:
        import ray
    except ImportError:
        raise ImportError("backend='ray' needs Ray: pip install 'flowkit[dist]', or use backend='local'") from None
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=progress)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=progress)
        started = True
    try:
        task = ray.remote(num_cpus=threads)(_ray_task)
        config["progress"] = progress
        pending = {task.remote(n, s, name, config, str(out_dir), ground_config, overwrite, progress): n
                   for n, s in items}
        with tqdm(total=len(items), desc="sequences", disable=not progress) as bar:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    results[pending.pop(ref)] = ray.get(ref)
                    bar.update(1)
        return {n: results[n] for n, _ in items}
    finally:
        if started:
            ray.shutdown()
