"""Neural Scene Flow Prior (NSFP): test-time optimization for one pair of clouds.

Two ReLU MLPs are fitted from scratch to each pair: a forward field
``f(p)`` that moves ``P_t`` onto ``P_t+1`` and a reverse field ``g`` that moves
``P_t + f`` back onto ``P_t``. The reverse Chamfer term acts as a smoothness
regularizer: a shattered forward flow cannot be undone by a smooth reverse
one. Hyper-parameters follow the published defaults (8 x 128 layers, Adam
8e-3, truncation 2 m, early stopping with patience and min_delta).

CPU changes: KD-tree Chamfer, a random subsample of both clouds per
iteration for the losses (a fresh one each iteration, so every point is seen),
and one batched pass over the full-resolution cloud at the end. Because the
loss is noisy under subsampling, early stopping watches an exponential moving
average of it and the best-scoring weights are the ones returned.
"""
from __future__ import annotations

import math
import numbers
import time
from dataclasses import dataclass, fields

import numpy as np
import torch

from flowkit.runtime.geometry import as_points, describe, finite_rows

from .chamfer import TRUNCATE, Target, focus_probabilities, truncated_chamfer
from .prior import (
    STEPS_DERIVED,
    BestKeeper,
    batched,
    mlp,
    progress,
    runtime_steps,
    seeded,
    steps_config_dict,
    torch_threads,
)


@dataclass(frozen=True)
class NSFPConfig:
    width: int = 128
    depth: int = 8
    lr: float = 8e-3
    max_iters: int = 450          # budget from measured convergence (docs/teachers.md)
    patience: int = 100           # iterations without EMA improvement before stopping
    min_delta: float = 5e-5
    ema: float = 0.9              # smoothing of the subsampled loss for early stopping
    sample: int | None = 4096     # points per cloud per iteration for the losses (None: every point)
    truncate: float = TRUNCATE
    seed: int = 0
    num_threads: int | None = 1   # torch intra-op threads (None = all CPUs); see docs/teachers.md
    progress: bool = False
    steps: bool = False           # then the runtime's gate, refinement and search (prior.runtime_steps)
    # Share of each loss sample drawn in proportion to the point's distance to the other cloud
    # (chamfer.focus_probabilities), the rest uniform; 0 is a uniform sample. Only with a sample.
    focus: float = 0.0

    def __post_init__(self):
        counts = ("width", "depth", "max_iters", "patience") + (() if self.sample is None else ("sample",))
        check_config(self, counts=counts, positive=("lr", "truncate"), non_negative=("min_delta",), fractions=("ema",))
        if not (isinstance(self.focus, numbers.Real) and not isinstance(self.focus, bool) and 0 <= self.focus <= 1):
            raise ValueError(f"NSFPConfig.focus must be a number in [0, 1], got {self.focus!r} "
                             f"({type(self.focus).__name__})")
        if self.focus and self.sample is None:
            raise ValueError("NSFPConfig.focus needs a loss sample (sample=None uses every point)")


# The published settings for dense clouds (every point, Argoverse): Adam at 3e-3, up to 5000
# iterations, early stopping after 100 without a 1e-4 gain of the (full, hence unsmoothed) loss.
# Beside the CPU default: NSFP(**PAPER_DENSE), or --teacher-config with these values.
PAPER_DENSE = dict(width=128, depth=8, lr=3e-3, max_iters=5000, patience=100, min_delta=1e-4, ema=0.0, sample=None)


def check_config(cfg, counts=(), positive=(), non_negative=(), fractions=()) -> None:
    """Reject a teacher config whose values would make the fit meaningless, naming the field.

    Without this a JSON config such as ``{"max_iters": -1}`` runs zero
    optimizer steps and stores the untrained network's output as labels.
    ``counts`` are ints >= 1, ``positive`` numbers > 0, ``non_negative``
    numbers >= 0, ``fractions`` numbers in [0, 1); ``seed`` (int >= 0),
    ``num_threads`` (None or int >= 1) and ``progress`` (bool) are checked
    for every config. Values are not converted, so a valid config keeps its hash.
    """
    name = type(cfg).__name__

    def bad(field, value, want):
        raise ValueError(f"{name}.{field} must be {want}, got {value!r} ({type(value).__name__})")

    def is_int(v):
        return isinstance(v, numbers.Integral) and not isinstance(v, bool)

    def is_number(v):
        return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)

    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if f.name in counts and not (is_int(v) and v >= 1):
            bad(f.name, v, "an int >= 1")
        elif f.name in positive and not (is_number(v) and v > 0):
            bad(f.name, v, "a finite number > 0")
        elif f.name in non_negative and not (is_number(v) and v >= 0):
            bad(f.name, v, "a finite number >= 0")
        elif f.name in fractions and not (is_number(v) and 0 <= v < 1):
            bad(f.name, v, "a number in [0, 1)")
        elif f.name == "seed" and not (is_int(v) and v >= 0):
            bad(f.name, v, "an int >= 0")
        elif f.name == "num_threads" and not (v is None or (is_int(v) and v >= 1)):
            bad(f.name, v, "None or an int >= 1")
        elif f.name in ("progress", "steps") and not isinstance(v, bool):
            bad(f.name, v, "true or false")


class NSFP:
    """``NSFP(**config).fit(pc_t, pc_t1) -> (N, 3) float32 flow``.

    Both clouds must be in one coordinate frame (ego motion removed) with the
    ground already removed. Rows of ``pc_t`` with NaN/inf coordinates get NaN
    flow; non-finite rows of ``pc_t1`` are ignored. After ``fit``,
    ``history_`` holds the per-iteration loss and ``stats_`` the timings.
    """

    name = "nsfp"

    def __init__(self, **config):
        self.config = NSFPConfig(**{k: v for k, v in config.items() if k not in STEPS_DERIVED})

    def config_dict(self) -> dict:
        return steps_config_dict(self.config)

    def fit(self, pc_t, pc_t1) -> np.ndarray:
        cfg = self.config
        src_all = as_points(pc_t, "pc_t")[:, :3].astype(np.float32)
        dst_all = as_points(pc_t1, "pc_t1")[:, :3].astype(np.float32)
        keep = finite_rows(src_all)
        dst = dst_all[finite_rows(dst_all)]
        if len(dst) == 0:
            raise ValueError(f"pc_t1 has no finite points ({describe(dst_all)})")
        flow = np.full(src_all.shape, np.nan, dtype=np.float32)
        if not keep.any():
            return flow
        src = src_all[keep]
        with torch_threads(cfg.num_threads):
            flow[keep] = self._fit(src, dst)
        if cfg.steps:
            flow[keep] = runtime_steps(src, dst, flow[keep])
        return flow

    def _fit(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        cfg = self.config
        t0, c0 = time.perf_counter(), time.process_time()
        rng = seeded(cfg.seed)
        fwd = mlp(3, cfg.width, cfg.depth)
        rev = mlp(3, cfg.width, cfg.depth)
        params = list(fwd.parameters()) + list(rev.parameters())
        opt = torch.optim.Adam(params, lr=cfg.lr)
        source, target = Target(src), Target(dst)  # trees built once
        both = torch.nn.ModuleList([fwd, rev])
        keeper = BestKeeper(both, cfg.patience, cfg.min_delta)
        self.history_ = []
        ema = None
        bar = progress(cfg.max_iters, "NSFP", cfg.progress)
        t_setup = time.perf_counter() - t0
        n = cfg.sample if cfg.sample is not None else max(len(src), len(dst))
        p_src = p_dst = None
        if cfg.focus:  # both samples lean towards the points far from the other cloud
            p_src = focus_probabilities(src, target, cfg.focus, cfg.truncate)
            p_dst = focus_probabilities(dst, source, cfg.focus, cfg.truncate)
        for _ in range(cfg.max_iters):
            x = source.sample(n, rng, p_src)
            moved = x + fwd(x)
            back = moved + rev(moved)
            loss = truncated_chamfer(moved, target, target.sample(n, rng, p_dst), cfg.truncate) \
                + truncated_chamfer(back, source, x, cfg.truncate)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            value = float(loss.detach())
            self.history_.append(value)
            ema = value if ema is None else cfg.ema * ema + (1 - cfg.ema) * value
            bar.update(1)
            if keeper.update(ema):
                break
        bar.close()
        keeper.restore()
        t_opt = time.perf_counter() - t0 - t_setup
        out = batched(fwd, torch.from_numpy(src)).numpy()
        self.stats_ = {
            "iterations": len(self.history_), "best_iteration": keeper.best_step,
            "cpu_s": time.process_time() - c0, "setup_s": t_setup, "optimize_s": t_opt,
            "inference_s": time.perf_counter() - t0 - t_setup - t_opt,
            "points": len(src), "target_points": len(dst),
        }
        return out



def baseline_method(threads: int = 2, ground_removed: bool = False, iterations: int | None = None):
    """NSFP as a baseline with a fixed budget of ``iterations`` optimizer steps and no early stop:
    ``f(pc_t, pc_t1, *, ego_motion=None)`` for :mod:`flowkit.eval.methods` (the "nsfp" entry).

    It compensates ``pc_t`` with ``ego_motion``, removes the ground from both clouds unless
    ``ground_removed`` (NSFP expects clouds without it), fits, and returns flow for every row in
    the Argoverse 2 convention: ground rows get the ego motion alone, non-finite rows NaN.
    """
    from flowkit.eval.methods import NSFP_ITERATIONS
    from flowkit.runtime.geometry import transform
    from flowkit.runtime.ground import ground_mask

    iterations = NSFP_ITERATIONS if iterations is None else int(iterations)

    def nsfp_flow(pc_t, pc_t1, *, ego_motion=None):
        a = as_points(pc_t, "pc_t")[:, :3].astype(np.float64)
        b = as_points(pc_t1, "pc_t1")[:, :3].astype(np.float32)
        T = np.eye(4) if ego_motion is None else np.asarray(ego_motion, np.float64)
        fa = finite_rows(a)
        moved = transform(T, np.where(fa[:, None], a, 0.0)).astype(np.float32)
        flow = (moved - a).astype(np.float32)
        src = fa.copy()
        b = b[finite_rows(b)]
        if not ground_removed:
            src[fa] = ~ground_mask(moved[fa])
            b = b[~ground_mask(b)]
        if src.any() and len(b):
            flow[src] += NSFP(max_iters=iterations, patience=10 ** 9, num_threads=threads).fit(moved[src], b)
        flow[~fa] = np.nan
        return flow

    return nsfp_flow
