"""Sim pairs of any size: one rendered street sweep pair, subsampled or tiled to the size asked.

For timing and memory work, where the point count matters and the labels do not; a sequence with
labels comes from :func:`flowkit.sim.make_sequence`.
"""
from __future__ import annotations

import numpy as np

from flowkit.runtime.geometry import invert_rigid, transform

_SIM_CACHE: dict = {}


def _sim_base(sensor: str, seed: int):
    key = (sensor, seed)
    if key not in _SIM_CACHE:
        from flowkit.data.frame import ego_motion
        from flowkit.sim.sequence import make_sequence

        f0, f1 = make_sequence(seed, frames=2, sensor=sensor)
        _SIM_CACHE[key] = (f0.xyz, f1.xyz, ego_motion(f0, f1))
    return _SIM_CACHE[key]


def _resize(xyz: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if n <= len(xyz):
        return xyz[np.sort(rng.choice(len(xyz), n, replace=False))]
    # Tile the sweep with small jitter: a denser scan of the same surfaces, as a
    # higher-resolution sensor would give.
    reps = xyz[rng.integers(0, len(xyz), n - len(xyz))]
    reps = reps + rng.normal(0.0, 0.02, reps.shape).astype(np.float32)
    return np.concatenate([xyz, reps])


def street_pair(num_points: int, *, seed: int = 0, sensor: str | None = None):
    """``(pc_t, pc_t1, ego_motion)``: a street pair with ``num_points`` points per cloud, each in its
    own (raw) ego frame, and the 4x4 transform frame t+1 <- frame t.

    Rendered with the vlp32 preset up to 50k points and vls128 above (``sensor`` overrides), then
    subsampled, or above the sweep's size tiled with 2 cm jitter.
    """
    if isinstance(num_points, bool) or not isinstance(num_points, (int, np.integer)) or num_points < 1:
        raise ValueError(f"num_points must be a whole number >= 1, got {num_points!r}")
    sensor = sensor or ("vlp32" if num_points <= 50_000 else "vls128")
    a, b, T = _sim_base(sensor, seed)
    rng = np.random.default_rng([seed, num_points])
    return _resize(a, num_points, rng), _resize(b, num_points, rng), T


def common_frame_sequence(frames: int, *, seed: int = 0, sensor: str = "vlp32") -> list[np.ndarray]:
    """A sim sequence with every sweep moved into the first sweep's ego frame (what a stream needs)."""
    from flowkit.sim.sequence import make_sequence

    seq = make_sequence(seed, frames=frames, sensor=sensor)
    ref = invert_rigid(seq[0].pose)
    return [transform(ref @ f.pose, f.xyz.astype(np.float64)).astype(np.float32) for f in seq]
