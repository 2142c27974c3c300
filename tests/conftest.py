"""Shared test fixtures."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REAL_DIR = Path(os.environ.get("FLOWKIT_REAL_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"))


@pytest.fixture(scope="session")
def real_pair_a():
    """The labelled real Argoverse 2 pair (skips when the shared data is absent)."""
    path = REAL_DIR / "av2_pair_a.npz"
    if not path.exists():
        pytest.skip(f"real data not found at {path}")
    with np.load(path) as d:
        return {k: d[k] for k in d.files}


@pytest.fixture(scope="session")
def real_pair_b():
    """The unlabelled real Argoverse 2 pair (raw ego frames, with intensity)."""
    path = REAL_DIR / "av2_pair_b_unlabeled.npz"
    if not path.exists():
        pytest.skip(f"real data not found at {path}")
    with np.load(path) as d:
        return {k: d[k] for k in d.files}
