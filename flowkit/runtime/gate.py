"""Static gate: motion the next cloud does not support is set to zero.

A network trained on one world predicts small motions on the static structure
of another (walls, vegetation, poles of a real street). The next cloud can
tell: for a static surface, ``pc_t`` (ego-compensated) already lies on
``pc_t1``, and moving it by the predicted motion makes the match no better.
For a mover, its front and back faces only match after moving.

Steps, in the common frame:

1. rows the network saw whose object motion is at most ``min_motion_m`` per
   frame get zero object motion: a motion that small is the network's noise on
   static structure, not a mover it saw. The faster rows are the candidates;
2. clusters of candidates (:func:`flowkit.runtime.refine.clusters`, the same voxel
   components the rigid refinement uses, split where predicted motions differ);
3. per cluster, the mean distance from each point to its nearest neighbour in
   ``pc_t1`` (clipped at ``match_radius_m``), once without motion (``c0``) and
   once with the predicted motion (``c1``);
4. a cluster keeps its motion only when the motion makes the match clearly
   better: ``c1 < (1 - margin) * c0`` and ``c0 - c1 >= min_gain_m``. Other
   clusters get zero object motion.

Needs pykdtree (the nearest-neighbour search); the clustering is numpy
(:func:`flowkit.runtime.refine.components`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowkit.runtime.geometry import finite64, row_norm
from flowkit.runtime.neighbours import PointTree


@dataclass(frozen=True)
class GateConfig:
    """Settings of the static gate (``Estimator(static_gate=GateConfig(...))``).

    The movers are grouped into clusters, and a cluster keeps its predicted motion only when that
    motion brings it closer to ``pc_t1`` than no motion does.

    Parameters
    ----------
    min_motion_m : float
        Rows moving this little per frame, or less, are set to zero without a test.
    cluster_radius_m, max_flow_diff_m : float
        Movers closer than ``cluster_radius_m`` are tested together, unless their predicted
        motions differ by more than ``max_flow_diff_m``.
    match_radius_m : float
        Nearest-neighbour distances to ``pc_t1`` are clipped here.
    margin, min_gain_m : float
        The motion must lower the cluster's mean match distance by this fraction, and by at
        least this many metres.
    max_test_points : int
        A cluster's means use at most this many of its points (an even stride).
    """

    min_motion_m: float = 0.05     # per frame: rows this slow or slower are set to zero, not tested
    cluster_radius_m: float = 1.0  # candidates closer than this are tested together,
    max_flow_diff_m: float = 0.2   # unless their predicted motions differ by more than this
    match_radius_m: float = 0.5    # nearest-neighbour distances are clipped here
    margin: float = 0.1            # the motion must lower the mean match distance by this fraction,
    min_gain_m: float = 0.01       # and by at least this much
    max_test_points: int = 100     # a cluster's means use at most this many of its points (an even stride)

    def __post_init__(self):
        for name in ("min_motion_m", "cluster_radius_m", "max_flow_diff_m", "match_radius_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"GateConfig.{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.margin, (int, float)) and 0 <= self.margin < 1):
            raise ValueError(f"GateConfig.margin must be in [0, 1), got {self.margin!r}")
        if not (isinstance(self.min_gain_m, (int, float)) and np.isfinite(self.min_gain_m) and self.min_gain_m >= 0):
            raise ValueError(f"GateConfig.min_gain_m must be a finite number >= 0, got {self.min_gain_m!r}")
        if not (isinstance(self.max_test_points, (int, np.integer)) and self.max_test_points >= 1):
            raise ValueError(f"GateConfig.max_test_points must be an integer >= 1, got {self.max_test_points!r}")



def gate_config(gate) -> GateConfig | None:
    """The config of a runtime ``static_gate`` argument: False/None (off), True (the defaults) or a
    :class:`GateConfig` (see :func:`flowkit.runtime.refine.runtime_option`)."""
    from flowkit.runtime.refine import runtime_option

    return runtime_option(gate, GateConfig, "static_gate")


def static_gate(xyz_t, xyz_t1, object_flow, candidates, cfg: GateConfig = GateConfig(), *, tree=None):
    """Object motion ``(N, 3)`` float32 with unsupported clusters set to zero, and how many were.

    ``xyz_t`` (N, 3): ``pc_t`` in the common frame; ``xyz_t1`` (M, 3): the points of
    ``pc_t1`` to match against (ground removed); ``object_flow`` (N, 3): the network's
    motion; ``candidates`` (N,) bool: rows that may be gated (the network saw them); ``tree``: an
    optional :class:`flowkit.runtime.neighbours.PointTree` over the finite rows of ``xyz_t1``, shared
    with the refinement.
    """
    from flowkit.runtime.refine import clusters, even_stride, finite_points

    out = np.array(object_flow, dtype=np.float32, copy=True)
    candidates = np.asarray(candidates, bool)
    with np.errstate(invalid="ignore"):
        speed = row_norm(out)
    out[candidates & (speed <= cfg.min_motion_m)] = 0.0  # NaN rows stay NaN (NaN <= x is False)
    idx = np.flatnonzero(candidates & (speed > cfg.min_motion_m))
    idx, p = finite_points(xyz_t, idx, out)
    q = finite64(xyz_t1) if tree is None else tree.points
    if len(idx) == 0 or len(q) == 0:  # nothing to test, or nothing to test against (left as predicted)
        return out, 0
    flow = out[idx].astype(np.float64)
    label = clusters(p, cfg.cluster_radius_m, flow, cfg.max_flow_diff_m)
    count = np.bincount(label)
    test = even_stride(label, len(count), cfg.max_test_points)
    pt, ft, lt = p[test], flow[test], label[test]
    r = cfg.match_radius_m
    # On the whole of pc_t1: the tested points (every mover, phantoms included) cover most of it.
    tree = PointTree(q) if tree is None else tree
    d0 = np.minimum(tree.query(pt, r)[0], r)
    d1 = np.minimum(tree.query(pt + ft, r)[0], r)
    n = np.bincount(lt, minlength=len(count))
    c0 = np.bincount(lt, weights=d0, minlength=len(count)) / n
    c1 = np.bincount(lt, weights=d1, minlength=len(count)) / n
    supported = (c1 < (1.0 - cfg.margin) * c0) & (c0 - c1 >= cfg.min_gain_m)
    drop = ~supported[label]
    out[idx[drop]] = 0.0
    return out, int((~supported).sum())
