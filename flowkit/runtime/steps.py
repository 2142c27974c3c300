"""The runtime's steps after the network, in their order: the static gate, then the refinement.

Both the one-graph :class:`flowkit.Estimator` and :class:`flowkit.FlowStream` run them, and so
does the teachers' prior (the training side), through :func:`after_network`.
"""
from __future__ import annotations

import time

from flowkit.runtime.gate import static_gate
from flowkit.runtime.geometry import finite64
from flowkit.runtime.neighbours import PointTree
from flowkit.runtime.refine import refine
from flowkit.runtime.threads import both


def tree_over(xyz_t1) -> PointTree:
    """The nearest-neighbour tree every step matches against: ``xyz_t1``'s finite rows."""
    return PointTree(finite64(xyz_t1))


def network_beside_tree(run, xyz_t1, parallel: bool):
    """``(run(), tree)``: the network's output, and with ``parallel`` the steps' :func:`tree_over`
    ``xyz_t1``, built on a second thread while ``run`` runs. The tree is None without ``parallel``,
    or when ``xyz_t1`` is None (no steps to run): :func:`after_network` then builds its own."""
    prebuild = parallel and xyz_t1 is not None
    tree, out = both(lambda: tree_over(xyz_t1) if prebuild else None, run, prebuild)
    return out, tree


def after_network(xyz_t, xyz_t1, object_flow, candidates, gate, refine_cfg, timings: dict, *, tree=None):
    """The runtime's steps after the network, in order: the static gate (``gate``, a
    :class:`flowkit.runtime.gate.GateConfig` or None: off), then the refinement and search (``refine_cfg``,
    a :class:`RefineConfig` or None). Arguments as for :func:`flowkit.runtime.refine.refine`; each step that runs adds its
    milliseconds to ``timings`` ("gate", "refine"). ``tree``: :func:`tree_over` of ``xyz_t1``, when the caller
    built it already (the estimator does, while the network runs); otherwise it is built here and the
    first step that runs counts its time. Returns ``(object_flow, gated, refined)``."""
    gated = refined = 0
    if gate is None and refine_cfg is None:
        return object_flow, gated, refined
    t0 = time.perf_counter()
    # One tree over pc_t1 serves every step's matches: building it once is cheaper than cutting out
    # and indexing the part each step can reach.
    if tree is None:
        tree = tree_over(xyz_t1)
    if gate is not None:
        object_flow, gated = static_gate(xyz_t, xyz_t1, object_flow, candidates, gate, tree=tree)
        timings["gate"] = 1e3 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
    if refine_cfg is not None:
        object_flow, refined = refine(xyz_t, xyz_t1, object_flow, candidates, refine_cfg, tree=tree)
        timings["refine"] = 1e3 * (time.perf_counter() - t0)
    return object_flow, gated, refined
