"""Synthetic lidar world with exact ground truth (numpy only).

``make_sequence(seed, frames, **options)`` renders a procedural street (or a
tabletop scene for a depth camera) with a ray-cast sensor and returns a list
of :class:`flowkit.data.frame.Frame` with classes, instances, boxes, ground masks and
exact flow in the Argoverse 2 convention.
"""
from __future__ import annotations

from flowkit.sim.classes import CLASS_NAMES, class_index
from flowkit.sim.sensor import PRESETS, SensorConfig, make_sensor
from flowkit.sim.sequence import make_sequence
from flowkit.sim.splits import SPLITS, make_split, split_seeds
from flowkit.sim.street import StreetConfig

# Bumped whenever the same seed and options render different sweeps, so caches
# of rendered sequences can tell they are stale.
SIM_VERSION = 10

__all__ = ["SIM_VERSION", "CLASS_NAMES", "class_index", "PRESETS", "SensorConfig", "make_sensor", "make_sequence",
           "SPLITS", "make_split", "split_seeds", "StreetConfig"]
