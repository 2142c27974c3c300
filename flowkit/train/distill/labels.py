"""Stages 1-3: the sequences, their teacher pseudo-labels in the store, and the cached training samples."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from flowkit.fileutil import atomic_write
from flowkit.train import data as D
from flowkit.train.distill.config import DistillConfig
from flowkit.train.distill.keys import digest, stored_key


def gather(cfg: DistillConfig) -> tuple[dict, dict, dict]:
    """Stage 1: ``(train, val, test)`` as ``{name: sequence directory}``."""
    seq_dir = Path(cfg.work) / "sequences"
    render = {"frames": cfg.frames, "progress": cfg.progress, "workers": cfg.workers, "style": cfg.sim_style}
    if cfg.data is not None:
        found = D.gather_dir(cfg.data)
        names = sorted(found)
        n_val = max(1, len(names) // 10) if len(names) >= 2 else 0
        train = {n: found[n] for n in names[:len(names) - n_val]}
        val = {n: found[n] for n in names[len(names) - n_val:]}
    else:
        train = D.gather_sim("train", cfg.sim_train, seq_dir, indices=cfg.sim_train_indices, **render)
        val = D.gather_sim("val", cfg.sim_val, seq_dir, **render)
    if cfg.train_fraction < 1.0:
        keep = max(1, int(round(len(train) * cfg.train_fraction)))
        train = dict(list(train.items())[:keep])
    test = D.gather_sim("test", cfg.sim_test, seq_dir, **render) if cfg.sim_test else {}
    return train, val, test


def teacher_ground_config(cfg: DistillConfig):
    """The ground-removal config of the teacher's input, pinned in ``work/ground_config.json`` at first use.

    The store's label hash includes it; pinning keeps finished labels valid
    when the library's defaults change between two runs of one work directory.
    """
    from dataclasses import fields

    from flowkit.runtime.ground import GroundConfig

    path = Path(cfg.work) / "ground_config.json"
    if path.exists():
        stored = json.loads(path.read_text())
        # Added after the first work directories were labelled: those labels were made without it.
        stored.setdefault("pit_depth", 0.0)
        known = {f.name for f in fields(GroundConfig)}
        if set(stored) != known:
            raise ValueError(f"{path} was written by another flowkit version (fields {sorted(stored)}); "
                             f"use a new --work directory")
        return GroundConfig(**stored)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(asdict(GroundConfig()), indent=1).encode())  # a torn file would stop a resume
    return GroundConfig()


def label(cfg: DistillConfig, sequences: dict, teacher: str, teacher_config: dict, out_dir) -> None:
    """Stage 3: pseudo-label ``sequences`` into the store (finished sequences are skipped)."""
    from flowkit.train.pseudolabel import pseudolabel

    if not sequences:
        return
    kwargs = dict(teacher=teacher, out_dir=out_dir, teacher_config=teacher_config, threads=cfg.label_threads,
                  progress=cfg.progress, ground_config=teacher_ground_config(cfg))
    if cfg.backend == "ray":
        pseudolabel(sequences, backend="ray", address=cfg.ray_address, **kwargs)
    else:
        pseudolabel(sequences, backend="local", **kwargs)


def samples_for(cfg: DistillConfig, sequences: dict, label_root: Path | None, grid) -> list:
    """Stage 2 for each sequence: cached samples from frames + labels (pseudo, or exact when ``label_root`` is None).

    Sequences without a valid cache are preprocessed in ``cfg.workers`` processes, each writing its
    sequence's cache file; the samples are then read back in sequence order."""
    from tqdm.auto import tqdm

    cache = Path(cfg.work) / "samples"
    jobs = []
    for name, path in sequences.items():
        if label_root is None:
            key = D.sample_key(f"exact:{digest(json.loads((Path(path) / 'manifest.json').read_text()))}", grid)
            file = cache / "exact" / f"{name}.npz"
        else:
            key = D.sample_key(stored_key(Path(label_root) / name), grid)
            file = cache / Path(label_root).name / f"{name}.npz"
        jobs.append((name, path, label_root, grid, file, key))
    loaded = {job[0]: D.load_samples(job[4], job[5]) for job in jobs}
    todo = [job for job in jobs if loaded[job[0]] is None]
    with tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="preprocess pairs", disable=not cfg.progress) as bar:
        # Each job writes its sequence's cache file; the arrays are read back here, not sent between processes.
        D.run_jobs(_preprocess_sequence, todo, cfg.workers, bar)
    out = []
    for name, *_, file, key in jobs:
        samples = loaded[name] if loaded[name] is not None else D.load_samples(file, key)
        if samples is None:
            raise RuntimeError(f"preprocessing {name} wrote no readable samples to {file}")
        out += samples
    return out


def _preprocess_sequence(name, path, label_root, grid, file, key) -> None:
    """Preprocess one sequence into its cache ``file`` (module level so that worker processes can run it)."""
    from flowkit.data.io import read_sequence
    from flowkit.train.pseudolabel import read_labels

    frames = read_sequence(path)
    if label_root is None:
        labels = [{"flow": f.flow, "valid": np.isfinite(f.flow).all(axis=1)} for f in frames[:-1]]
    else:
        labels = read_labels(Path(label_root) / name)
    D.save_samples(file, D.samples_from_frames(frames, labels, grid, name), key)
