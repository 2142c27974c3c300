"""Where the real lidar data lives: the labelled Argoverse 2 pairs and the short real clips.

Both folders sit beside the checkout on the project's own machines and are absent elsewhere; an
environment variable points flowkit at another copy. Every tool that reads real data asks here.
"""
from __future__ import annotations

import os
from pathlib import Path

# The checkout's root (flowkit/data/locations.py -> three levels up).
_ROOT = Path(__file__).resolve().parents[2]

REAL_ENV = "FLOWKIT_REAL_DATA"
CLIPS_ENV = "FLOWKIT_REAL_CLIPS"


def real_data_dir() -> Path:
    """The folder of the real Argoverse 2 pairs: ``$FLOWKIT_REAL_DATA``, else ``../shared/data/real``
    beside the checkout (present only on the project's own machines)."""
    env = os.environ.get(REAL_ENV)
    return Path(env) if env else _ROOT.parent / "shared" / "data" / "real"


def real_clips_dir() -> Path:
    """The folder of the short real lidar clips: ``$FLOWKIT_REAL_CLIPS``, else ``real_clips`` beside
    :func:`real_data_dir`."""
    env = os.environ.get(CLIPS_ENV)
    return Path(env) if env else real_data_dir().parent / "real_clips"


LABELLED_PAIR = "av2_pair_a.npz"  # with per-point flow labels
RAW_PAIR = "av2_pair_b_unlabeled.npz"  # raw sweeps, no labels


def labelled_pair() -> Path:
    """The labelled real Argoverse 2 pair under :func:`real_data_dir`."""
    return real_data_dir() / LABELLED_PAIR


def raw_pair() -> Path:
    """The raw, unlabelled real Argoverse 2 pair under :func:`real_data_dir`."""
    return real_data_dir() / RAW_PAIR
