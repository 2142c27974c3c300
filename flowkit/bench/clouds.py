"""The clouds a benchmark times: the real Argoverse 2 pairs when present, and sim pairs of any size."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowkit.data.locations import LABELLED_PAIR, RAW_PAIR, real_data_dir
from flowkit.sim.pairs import street_pair


@dataclass
class Cloud:
    """One benchmark input: a pair of clouds and the ego motion to pass (None: one common frame)."""

    name: str
    pc_t: np.ndarray
    pc_t1: np.ndarray
    ego_motion: np.ndarray | None = None

    @property
    def points(self) -> int:
        return len(self.pc_t)


def real_clouds(directory=None) -> list[Cloud]:
    """The real pairs under ``directory`` (default :func:`flowkit.data.locations.real_data_dir`):
    a (compensated, ground already removed) and b (raw sweeps, 4 columns)."""
    directory = real_data_dir() if directory is None else Path(directory)
    out = []
    for name, file in (("real_a", LABELLED_PAIR), ("real_b", RAW_PAIR)):
        path = directory / file
        if path.exists():
            with np.load(path) as d:
                out.append(Cloud(name, d["pc0"], d["pc1"]))
    return out


def sim_pair(num_points: int, *, seed: int = 0, sensor: str | None = None) -> Cloud:
    """:func:`flowkit.sim.pairs.street_pair` as a benchmark cloud named by its size (``sim_50k``)."""
    return Cloud(f"sim_{_short(num_points)}", *street_pair(num_points, seed=seed, sensor=sensor))


def _short(n: int) -> str:
    return f"{n // 1_000_000}M" if n % 1_000_000 == 0 else f"{n // 1000}k" if n % 1000 == 0 else str(n)


def parse_size(text: str) -> int:
    """'50k' -> 50000, '1M' -> 1000000, '1234' -> 1234."""
    t = str(text).strip().lower()
    mult = 1_000_000 if t.endswith("m") else 1000 if t.endswith("k") else 1
    try:
        value = float(t.rstrip("km")) * mult
    except ValueError:
        raise ValueError(f"cannot read point count {text!r} (use e.g. 10k, 300k, 1M)") from None
    if value < 1 or value != int(value):
        raise ValueError(f"point count must be a positive whole number, got {text!r}")
    return int(value)
