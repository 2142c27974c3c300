"""The teachers as evaluation methods: their stored outputs on the test data replayed, or a fit per pair."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from flowkit.train.distill.keys import digest, stored_key


class StoredFlow:
    """A method that answers with flows computed earlier (teacher labels), matched by the input cloud."""

    def __init__(self, name: str):
        self.__name__ = name
        self.flows = {}

    @staticmethod
    def _key(pc_t) -> str:
        xyz = np.ascontiguousarray(np.asarray(pc_t)[:, :3], dtype=np.float32)
        return hashlib.sha1(xyz.tobytes()).hexdigest()

    def add(self, pc_t, flow) -> None:
        self.flows[self._key(pc_t)] = flow

    def __call__(self, pc_t, pc_t1, *, ego_motion=None):
        try:
            return self.flows[self._key(pc_t)]
        except KeyError:
            raise KeyError(f"{self.__name__}: no stored flow for this cloud") from None


def teacher_method(name: str, config: dict):
    """A teacher as an evaluation method on one pair: ground removal, compensation, fit, AV2 flow."""
    from flowkit.data.frame import Frame
    from flowkit.runtime.geometry import invert_rigid
    from flowkit.train.pseudolabel import make_teacher
    from flowkit.train.teachers import label_frames

    teacher = make_teacher(name, {**config, "num_threads": 1})

    def method(pc_t, pc_t1, *, ego_motion=None):
        T = np.eye(4) if ego_motion is None else np.asarray(ego_motion, dtype=np.float64)
        frames = [Frame(points=pc_t, pose=np.eye(4), timestamp=0.0),
                  Frame(points=pc_t1, pose=invert_rigid(T), timestamp=0.1)]
        return label_frames(frames, teacher)[0]["flow"]

    method.__name__ = name
    return method


def stored_method(name: str, store: Path, seq_frames: dict) -> tuple:
    """``(name, StoredFlow, cache key)`` replaying the labels in ``store`` for the sequences ``seq_frames``."""
    from flowkit.train.pseudolabel import read_labels

    stored = StoredFlow(name)
    for seq, frames in seq_frames.items():
        labels = read_labels(store / seq)
        if len(labels) != len(frames) - 1:
            raise ValueError(f"{store / seq}: {len(labels)} labelled frames for a sequence of {len(frames)}")
        for frame, lab in zip(frames, labels):
            stored.add(frame.points, lab["flow"])
    return name, stored, digest([stored_key(store / n) for n in seq_frames])


def strided_pairs(seq_frames: dict, stride: int) -> dict:
    """``{"<seq>-<t:06d>": frames[t:t + 2]}`` for every ``stride``-th pair: how pair fits (NSFP) are stored."""
    return {f"{name}-{t:06d}": frames[t:t + 2] for name, frames in seq_frames.items()
            for t in range(0, len(frames) - 1, stride)}


def on_stride(pair, stride: int) -> bool:
    """Whether an evaluation pair (named ``<seq>/<t>``) is one of :func:`strided_pairs`."""
    return int(pair.name.rsplit("/", 1)[1]) % stride == 0


def stored_pair_method(name: str, store: Path, sub: dict):
    """A StoredFlow replaying the one-pair fits in ``store`` for the entries of :func:`strided_pairs`."""
    from flowkit.train.pseudolabel import read_labels

    stored = StoredFlow(name)
    for key, frames in sub.items():
        stored.add(frames[0].points, read_labels(store / key)[0]["flow"])
    return stored
