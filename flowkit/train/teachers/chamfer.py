"""Truncated Chamfer distance with KD-tree nearest neighbours.

All-pairs Chamfer costs O(N*M) memory and time per iteration, far too much
for CPU clouds of tens of thousands of points. A KD-tree finds the same
nearest neighbours in O(N log M). The neighbour *index* is piecewise constant
in the moving points, so treating it as a constant and differentiating only
the distance to the chosen neighbour gives the exact gradient of the Chamfer
loss almost everywhere - the same gradient all-pairs Chamfer gives.

The target clouds do not move during optimization, so their trees are built
once (:class:`Target`) and reused every iteration; only the tree over the
moving (subsampled, hence small) cloud is rebuilt each step.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

TRUNCATE = 2.0  # metres; neighbour distances above this contribute zero (REFERENCE section 3)


class Target:
    """A fixed cloud with its KD-tree, built once and queried many times."""

    def __init__(self, xyz: np.ndarray):
        self.xyz = np.ascontiguousarray(xyz, dtype=np.float32)
        self.tensor = torch.from_numpy(self.xyz)
        self.tree = cKDTree(self.xyz, leafsize=16, balanced_tree=False)

    def __len__(self) -> int:
        return len(self.xyz)

    def sample(self, n: int, rng: np.random.Generator, p: np.ndarray | None = None) -> torch.Tensor:
        """Random subset of at most ``n`` points (all of them when smaller); with ``p`` (one
        probability per point, summing to 1), ``n`` points drawn with replacement by ``p``."""
        if len(self.xyz) <= n:
            return self.tensor
        if p is not None:
            return self.tensor[torch.from_numpy(rng.choice(len(self.xyz), n, replace=True, p=p))]
        return self.tensor[torch.from_numpy(rng.choice(len(self.xyz), n, replace=False))]


def focus_probabilities(xyz: np.ndarray, other: Target, focus: float, truncate: float = TRUNCATE) -> np.ndarray:
    """Sampling probabilities for the points ``xyz``: a share ``1 - focus`` uniform, a share
    ``focus`` in proportion to each point's distance to its nearest neighbour in ``other``, for
    the points nearer than ``truncate``. Where no point qualifies the draw is uniform.

    Why: a moving object's part of a uniform sample is small (a car is a few per cent of a sweep),
    and so is its part of the loss; its ends, where the motion shows, lie far from the other cloud.
    Points beyond ``truncate`` (no counterpart: occlusions, clutter far away) get no extra share:
    the truncated loss ignores them, and drawn often they bend the field.
    """
    d, _ = other.tree.query(np.asarray(xyz, np.float32), k=1, workers=1)  # the fit's one-thread budget
    d = np.where(d < truncate, d, 0.0)
    uniform = np.full(len(d), 1.0 / len(d))
    total = d.sum()
    p = uniform if total <= 0 else (1.0 - focus) * uniform + focus * d / total
    return p / p.sum()


def _nn_sq(query: torch.Tensor, tree: cKDTree, ref: torch.Tensor, truncate: float) -> torch.Tensor:
    """Mean truncated squared distance from each ``query`` point to its neighbour in ``ref``.

    ``tree`` indexes ``ref``. Gradients flow into whichever of ``query`` and
    ``ref`` requires them; the index itself is treated as a constant.
    """
    _, idx = tree.query(query.detach().numpy(), k=1, workers=1)
    d2 = ((query - ref[torch.from_numpy(idx)]) ** 2).sum(dim=1)
    # Truncation: a point with no counterpart within 2 m (occlusion, an object
    # entering the view) should not drag the field towards an unrelated surface.
    d2 = torch.where(d2 > truncate * truncate, torch.zeros_like(d2), d2)
    return d2.mean()


def truncated_chamfer(moving: torch.Tensor, target: Target, target_sample: torch.Tensor | None = None,
                      truncate: float = TRUNCATE) -> torch.Tensor:
    """Bidirectional truncated L2 Chamfer between ``moving`` (differentiable) and ``target``.

    moving -> target uses the target's prebuilt tree at full resolution.
    target -> moving uses ``target_sample`` (a subset of the target about the
    size of ``moving``, so both directions see a similar point density; the
    whole target when None) against a fresh tree over the detached moving
    points - cheap, because ``moving`` is a subsample.
    """
    forward = _nn_sq(moving, target.tree, target.tensor, truncate)
    tgt = target.tensor if target_sample is None else target_sample
    moving_tree = cKDTree(moving.detach().numpy(), leafsize=16, balanced_tree=False)
    return forward + _nn_sq(tgt, moving_tree, moving, truncate)
