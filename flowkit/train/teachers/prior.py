"""The coordinate-network prior shared by NSFP and EulerFlow, plus fitting utilities."""
from __future__ import annotations

import contextlib
import copy

import numpy as np
import torch
from torch import nn

from flowkit.runtime.threads import available_cpus


def mlp(in_dim: int, width: int = 128, depth: int = 8, out_dim: int = 3) -> nn.Sequential:
    """ReLU MLP with ``depth`` hidden layers of ``width`` units (NSFP's prior)."""
    if depth < 1 or width < 1:
        raise ValueError(f"depth and width must be >= 1, got depth={depth}, width={width}")
    layers: list[nn.Module] = [nn.Linear(in_dim, width), nn.ReLU()]
    for _ in range(depth - 1):
        layers += [nn.Linear(width, width), nn.ReLU()]
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


# Keys that config_dict() adds when the runtime's steps are on; constructors accept them back.
STEPS_DERIVED = ("refine_settings", "gate_settings", "steps_min_motion_m")

# A teacher's motion slower than this (m per frame) is set to zero before the steps. A field fitted
# by Chamfer cannot resolve motion below the lidar's point spacing, and a slow wrong motion escapes
# the refinement (which refits only faster clusters), and it was below what the search tried then
# (the clusters left at rest; it now also takes rows up to RefineConfig.search_below_m); at rest,
# the search and the gate decide. Chosen on sim VAL (docs/teachers.md).
STEPS_MIN_MOTION_M = 0.15


def steps_config_dict(config) -> dict:
    """A teacher's label config. Without ``steps`` it is exactly what it was before the option
    existed (so earlier label stores keep their keys); with them, the steps' settings are part of
    it, so labels made by another version of the steps are not reused."""
    from dataclasses import asdict

    out = asdict(config)
    # Fields added later are part of the label config only when set, so earlier stores keep their keys.
    for later in ("min_steps", "focus"):
        if later in out and not out[later]:
            del out[later]
    if not out.pop("steps"):
        return out
    from flowkit.runtime.gate import GateConfig
    from flowkit.runtime.refine import label_settings

    return {**out, "steps": True, "refine_settings": label_settings(), "gate_settings": asdict(GateConfig()),
            "steps_min_motion_m": STEPS_MIN_MOTION_M}


def runtime_steps(xyz_t: np.ndarray, xyz_t1: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """A teacher's motion of one pair after the runtime's steps after the network: motion slower
    than :data:`STEPS_MIN_MOTION_M` set to zero, then the static gate, the rigid refinement and the
    search for small movers (:func:`flowkit.runtime.steps.after_network`, default settings but
    :data:`flowkit.runtime.refine.LABEL_REFINE` for the refinement). Both clouds
    finite, ground removed, in one frame with z up."""
    from flowkit.runtime.gate import GateConfig
    from flowkit.runtime.refine import LABEL_REFINE
    from flowkit.runtime.steps import after_network

    motion = np.array(motion, np.float32)
    motion[np.linalg.norm(motion, axis=1) < STEPS_MIN_MOTION_M] = 0.0
    out, _, _ = after_network(xyz_t, xyz_t1, motion, np.ones(len(xyz_t), bool),
                              GateConfig(), LABEL_REFINE, {})
    return out


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run a block with ``n`` intra-op threads, restoring the previous setting.

    Set explicitly because torch's default (one thread per core) oversubscribes
    a machine that runs several fits at once, and because float reductions -
    hence results - can differ with the thread count.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(int(n) if n else available_cpus())
    try:
        yield
    finally:
        torch.set_num_threads(previous)


class BestKeeper:
    """Early stopping on a (possibly noisy) loss that remembers the best weights.

    ``update`` returns True when the loss has not improved by ``min_delta`` for
    ``patience`` consecutive updates.
    """

    def __init__(self, module: nn.Module, patience: int, min_delta: float):
        self.module, self.patience, self.min_delta = module, patience, min_delta
        self.best = float("inf")
        self.best_step = -1
        self.state = None
        self.stale = 0
        self.step = -1

    def update(self, loss: float) -> bool:
        self.step += 1
        if loss < self.best - self.min_delta:
            self.best, self.best_step, self.stale = loss, self.step, 0
            self.state = copy.deepcopy(self.module.state_dict())
        else:
            self.stale += 1
        return self.stale >= self.patience

    def restore(self) -> None:
        if self.state is not None:
            self.module.load_state_dict(self.state)


def batched(fn, x: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
    """Apply ``fn`` to ``x`` in row chunks without autograd (bounded memory at full resolution)."""
    with torch.no_grad():
        return torch.cat([fn(x[i:i + chunk]) for i in range(0, len(x), chunk)]) if len(x) else fn(x)


def seeded(seed: int) -> np.random.Generator:
    """Seed torch's global generator (weight init) and return a numpy generator (sampling)."""
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


class _Progress:
    """A progress bar that can be switched off and works with plain tqdm or Ray's tqdm."""

    factory = None  # set to ray.experimental.tqdm_ray.tqdm inside Ray workers

    def __init__(self, total: int, desc: str, enabled: bool):
        self.bar = None
        if enabled:
            if _Progress.factory is not None:
                self.bar = _Progress.factory(total=total, desc=desc)
            else:
                from tqdm.auto import tqdm

                self.bar = tqdm(total=total, desc=desc, leave=False)

    def update(self, n: int = 1, **postfix) -> None:
        if self.bar is not None:
            self.bar.update(n)
            if postfix and hasattr(self.bar, "set_postfix"):
                self.bar.set_postfix(**postfix)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def progress(total: int, desc: str, enabled: bool) -> _Progress:
    return _Progress(total, desc, enabled)
