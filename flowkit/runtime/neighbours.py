"""Nearest-neighbour queries against the next cloud, for the static gate and the refinement.

Both steps ask one question many times per ``predict``: for each of a few thousand
points, the closest point of ``pc_t1`` within a radius. ``pykdtree`` answers it faster
than ``scipy.spatial.cKDTree`` (``benchmarks/neighbours.py`` times both on real clouds)
and gives the same distances, so it serves these queries (a tie between two points at
one distance may go to the other point); scipy stays for the pair searches of the clustering.

pykdtree parallelises a query with OpenMP (``OMP_NUM_THREADS`` caps it), not with
the estimator's ``num_threads``.
"""
from __future__ import annotations

import numpy as np


class PointTree:
    """A KD-tree over ``points`` (M, 3), answering nearest-neighbour queries within a radius.

    ``points`` is kept as float64 (``self.points``); ``self.n`` is M.
    """

    def __init__(self, points: np.ndarray):
        from pykdtree.kdtree import KDTree

        self.points = np.ascontiguousarray(points, dtype=np.float64)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"PointTree needs an (M, 3) array, got shape {self.points.shape}")
        self.n = len(self.points)
        # pykdtree refuses an empty tree; every query of one is a miss.
        self._tree = KDTree(self.points, leafsize=16) if self.n else None

    def query(self, x: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """For each row of ``x`` (K, 3): the distance to its nearest point within ``radius``
        and that point's row, as float64 and int64 arrays; ``inf`` and ``self.n`` where no
        point is that close (as ``scipy.spatial.cKDTree.query`` reports a miss)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        if len(x) == 0 or self._tree is None:
            return np.full(len(x), np.inf), np.full(len(x), self.n, dtype=np.int64)
        d, j = self._tree.query(x, k=1, distance_upper_bound=float(radius))
        return d, j.astype(np.int64)
