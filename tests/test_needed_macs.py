"""benchmarks/needed_macs.py: the dense count matches torch's, and the needed share follows the occupancy."""
from __future__ import annotations

import numpy as np
import pytest

from scripts import load_script

torch = pytest.importorskip("torch")


def test_dense_count_is_torchs_and_the_needed_count_grows_with_the_pillars():
    from flowkit.runtime import preprocess as pp
    from flowkit.train.student import CONFIGS, count_macs

    needed_macs = load_script("benchmarks/needed_macs.py").needed_macs
    cfg = CONFIGS["cpu"]
    rng = np.random.default_rng(0)
    xyz = np.c_[rng.uniform(-50, 50, (4000, 2)), rng.uniform(-2, 2, 4000)].astype(np.float32)
    pair = pp.prepare_pair(xyz, xyz, cfg.grid, remove_ground=False)
    got, dense = needed_macs(pair.t.pillar_cells, cfg.to_dict())
    assert dense == count_macs(cfg, pair.arrays())["conv"]
    assert 0 < got <= dense
    every = needed_macs(np.arange(cfg.grid.num_cells), cfg.to_dict())
    assert every == (dense, dense)
    one, _ = needed_macs(pair.t.pillar_cells[:1], cfg.to_dict())
    assert one < got
