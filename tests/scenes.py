"""Small synthetic scenes for the steps after the network (tests of flowkit.runtime.gate and flowkit.runtime.refine)
and TrackFlow's box refinement."""
from __future__ import annotations

import numpy as np


def box_faces(rng, n, length, width, height, offset=(0.0, 0.0, 0.0)):
    """Points on the rear and left faces of a box (what a sensor behind and to the left sees)."""
    k = rng.integers(0, 2, n)
    u, v = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    return np.stack([np.where(k == 0, 0.0, u * length), np.where(k == 0, u * width, 0.0), v * height], axis=1) + offset


def flat_wall(rng, n, y):
    """A 40 m long, 3 m high wall along x at ``y``."""
    return np.stack([rng.uniform(-20, 20, n), np.full(n, y), rng.uniform(0, 3, n)], axis=1)


def moved(rng, make_object, motion, make_wall):
    """Frame t and frame t+1 (fresh samples of the same surfaces; the object moved by ``motion``), and
    the number of object rows, which come first."""
    o_t, o_t1 = make_object(rng), make_object(rng) + motion
    return np.vstack([o_t, make_wall(rng)]), np.vstack([o_t1, make_wall(rng)]), len(o_t)


def ringed_person(rng, centre, rings=np.arange(0.1, 1.8, 0.22), per_ring=40, z_noise=0.01):
    """A person (0.25 m radius cylinder) as a lidar sees it: points on a few scan rings at fixed
    heights, at fresh angles in every sweep."""
    z = np.repeat(rings, per_ring)
    a = rng.uniform(0, 2 * np.pi, len(z))
    if z_noise:
        z = z + rng.normal(0, z_noise, len(z))
    return np.stack([centre[0] + 0.25 * np.cos(a), centre[1] + 0.25 * np.sin(a), z], 1)
