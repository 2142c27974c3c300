"""Shared test fixtures."""
from __future__ import annotations

import numpy as np
import pytest

from flowkit.data.locations import real_data_dir

REAL_DIR = real_data_dir()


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
