"""EulerFlow: one neural velocity field fitted to a whole sequence of clouds.

A single ReLU MLP ``F(x, y, z, t, d)`` describes, for a point at ``(x, y, z)``
at sequence-normalized time ``t`` in [-1, 1], its displacement over one
frame step in direction ``d`` (+1 forward, -1 backward). Flow between any two
frames is extracted by Euler integration: ``x <- x + F(x, t, d)`` with ``t``
advanced by one frame at every step, so a k-step rollout from frame ``i``
queries the field at the times of frames ``i, i+d, ..., i+(k-1)d``: each step
asks "how does a point that is here, now, move over the next frame". (Keeping
the anchor time for every step instead would make the field at time ``t``
describe motion far from ``t``.)

Loss, summed over every frame ``i`` of the sequence:
    sum_{k in -W..W, k != 0} TruncChamfer(Euler_k(P_i), P_{i+k})
    + alpha * mean || Euler_-1(Euler_+1(P_i)) - P_i ||
with W = 3 and alpha = 0.01 (the thesis' values). Rollouts are shared: the
states after 1, 2, 3 steps of one rollout feed the k = 1, 2, 3 terms.

CPU changes: KD-trees of every frame are built once; each optimizer step
works on one frame (one step per sliding window, as in the reference
optimisation) with a random subsample of its points; early stopping on the
smoothed per-epoch loss keeps the best weights; the flow is finally queried at full
resolution. The learning rate is higher than the reference's 8e-5 because
the CPU budget allows tens of epochs, not a thousand (docs/teachers.md).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from flowkit.runtime.geometry import as_points, describe, finite_rows

from .chamfer import TRUNCATE, Target, truncated_chamfer
from .nsfp import check_config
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
class EulerFlowConfig:
    width: int = 128
    depth: int = 8
    window: int = 3               # W: Chamfer terms for k = +-1 .. +-W
    cycle_weight: float = 0.01    # alpha
    lr: float = 1e-3
    max_epochs: int = 80          # one epoch = one optimizer step per frame
    patience: int = 12            # epochs without improvement of the smoothed loss before stopping
    min_delta: float = 1e-4
    ema: float = 0.5              # smoothing of the (sampled, noisy) epoch loss for early stopping
    sample: int = 2048            # points of the anchor frame per step
    truncate: float = TRUNCATE
    seed: int = 0
    num_threads: int | None = 1   # torch intra-op threads (None = all CPUs); see docs/teachers.md
    progress: bool = False
    steps: bool = False           # then the runtime's gate, refinement and search on each pair (prior.runtime_steps)
    # A budget of at least this many optimizer steps however short the sequence (0: no floor; early
    # stopping may still end sooner). An epoch is one step per frame, so a two-frame sequence gets a
    # fifth of a ten-frame one's steps; below the floor, max_epochs and patience are stretched alike.
    min_steps: int = 0

    def __post_init__(self):
        check_config(self, counts=("width", "depth", "window", "max_epochs", "patience", "sample"),
                     positive=("lr", "truncate"), non_negative=("cycle_weight", "min_delta", "min_steps"),
                     fractions=("ema",))
        if isinstance(self.min_steps, bool) or not isinstance(self.min_steps, int):
            raise ValueError(f"EulerFlowConfig.min_steps must be an int >= 0, got {self.min_steps!r}")


class EulerFlow:
    """``EulerFlow(**config).fit(clouds, timestamps=None) -> list of (N_t, 3) flows``.

    ``clouds`` are ego-compensated into one common frame with the ground
    removed. The result has one flow per cloud except the last: the flow of
    frame ``t`` is ``F(P_t, t, +1)``, in the common frame. Rows with NaN/inf
    coordinates get NaN flow. After ``fit``, :meth:`track` integrates
    arbitrary points through the field; ``history_`` holds the per-epoch loss.
    """

    name = "eulerflow"

    def __init__(self, **config):
        self.config = EulerFlowConfig(**{k: v for k, v in config.items() if k not in STEPS_DERIVED})
        self.net_ = None

    def config_dict(self) -> dict:
        return steps_config_dict(self.config)

    # -- time ---------------------------------------------------------------
    @staticmethod
    def _normalized_times(n: int, timestamps) -> np.ndarray:
        if timestamps is None:
            ts = np.arange(n, dtype=np.float64)
        else:
            ts = np.asarray(timestamps, dtype=np.float64)
            if ts.shape != (n,):
                raise ValueError(f"timestamps must have shape ({n},) to match clouds, got {describe(ts)}")
            if not np.isfinite(ts).all() or np.any(np.diff(ts) <= 0):
                raise ValueError("timestamps must be finite and strictly increasing")
        return (2.0 * (ts - ts[0]) / (ts[-1] - ts[0]) - 1.0).astype(np.float32)

    def _step(self, x: torch.Tensor, frame: int, direction: int) -> torch.Tensor:
        """One Euler step from the time of ``frame`` in ``direction``."""
        tt = torch.full((len(x), 1), float(self.times_[frame]))
        dd = torch.full((len(x), 1), float(direction))
        return x + self.net_(torch.cat([x, tt, dd], dim=1))

    # -- fitting ------------------------------------------------------------
    def fit(self, clouds, timestamps=None, callback=None) -> list[np.ndarray]:
        """Fit the field; ``callback(epoch, loss)`` (optional) runs after every epoch.

        A callback may call :meth:`current_flows` to watch quality as the fit
        goes (the benchmark's budget curve does); it must not change the model.
        """
        cfg = self.config
        if isinstance(clouds, np.ndarray) or len(clouds) < 2:
            raise ValueError("clouds must be a list of at least two (N, 3) arrays")
        arrays = [as_points(c, f"clouds[{i}]")[:, :3].astype(np.float32) for i, c in enumerate(clouds)]
        keeps = [finite_rows(a) for a in arrays]
        for i, (a, k) in enumerate(zip(arrays, keeps)):
            if not k.any():
                raise ValueError(f"clouds[{i}] has no finite points ({describe(a)})")
        self.times_ = self._normalized_times(len(arrays), timestamps)
        with torch_threads(cfg.num_threads):
            flows = self._fit([a[k] for a, k in zip(arrays, keeps)], callback)
        if cfg.steps:
            flows = [runtime_steps(a[k], b[kb], f) for a, k, b, kb, f in
                     zip(arrays[:-1], keeps[:-1], arrays[1:], keeps[1:], flows)]
        out = []
        for a, k, f in zip(arrays[:-1], keeps[:-1], flows):
            full = np.full(a.shape, np.nan, dtype=np.float32)
            full[k] = f
            out.append(full)
        return out

    def _frame_loss(self, i: int, targets: list[Target], rng: np.random.Generator) -> torch.Tensor:
        cfg, n = self.config, len(targets)
        x0 = targets[i].sample(cfg.sample, rng)
        loss = x0.new_zeros(())
        first_forward = None
        for direction in (+1, -1):
            x, frame = x0, i
            for _ in range(min(cfg.window, n - 1 - i if direction > 0 else i)):
                x = self._step(x, frame, direction)
                frame += direction
                if direction > 0 and first_forward is None:
                    first_forward = x
                tgt = targets[frame]
                loss = loss + truncated_chamfer(x, tgt, tgt.sample(cfg.sample, rng), cfg.truncate)
        if first_forward is not None:
            # Cycle: one step forward, then one step back from the next frame's time.
            back = self._step(first_forward, i + 1, -1)
            loss = loss + cfg.cycle_weight * (back - x0).norm(dim=1).mean()
        return loss

    def _fit(self, clouds: list[np.ndarray], callback=None) -> list[np.ndarray]:
        cfg = self.config
        t0, c0 = time.perf_counter(), time.process_time()
        rng = seeded(cfg.seed)
        self.net_ = mlp(5, cfg.width, cfg.depth)
        opt = torch.optim.Adam(self.net_.parameters(), lr=cfg.lr)
        targets = [Target(c) for c in clouds]  # one tree per frame, reused all run
        self._targets = targets
        stretch = max(1, -(-cfg.min_steps // (len(targets) * cfg.max_epochs)))  # ceil; 1 without a floor
        max_epochs = cfg.max_epochs * stretch
        keeper = BestKeeper(self.net_, cfg.patience * stretch, cfg.min_delta)
        self.history_ = []
        smooth = None
        t_setup = time.perf_counter() - t0
        bar = progress(max_epochs, "EulerFlow epochs", cfg.progress)
        for _ in range(max_epochs):
            total = 0.0
            for i in rng.permutation(len(targets)):
                loss = self._frame_loss(int(i), targets, rng)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += float(loss.detach())
            epoch_loss = total / len(targets)
            self.history_.append(epoch_loss)
            bar.update(1, loss=f"{epoch_loss:.4f}")
            smooth = epoch_loss if smooth is None else cfg.ema * smooth + (1 - cfg.ema) * epoch_loss
            stop = keeper.update(smooth)
            if callback is not None:
                callback(len(self.history_), epoch_loss)
            if stop:
                break
        bar.close()
        keeper.restore()
        t_opt = time.perf_counter() - t0 - t_setup
        flows = self.current_flows()
        self.stats_ = {
            "epochs": len(self.history_), "best_epoch": keeper.best_step,
            "steps": len(self.history_) * len(targets),
            "cpu_s": time.process_time() - c0, "setup_s": t_setup, "optimize_s": t_opt,
            "inference_s": time.perf_counter() - t0 - t_setup - t_opt,
            "frames": len(targets), "points": int(sum(len(t) for t in targets)),
        }
        return flows

    def current_flows(self) -> list[np.ndarray]:
        """Flow of every fitted frame but the last from the field as it is now (finite rows only)."""
        return [(batched(lambda x, i=i: self._step(x, i, +1), t.tensor) - t.tensor).numpy()
                for i, t in enumerate(self._targets[:-1])]

    # -- tracking -----------------------------------------------------------
    def track(self, points, t_from: int, t_to: int) -> np.ndarray:
        """Integrate ``points`` (at frame ``t_from``) through the field to frame ``t_to``.

        Returns positions of shape ``(|t_to - t_from| + 1, N, 3)``: row 0 is the
        input, row j the position after j frame steps (backwards in time when
        ``t_to < t_from``). Points are in the common frame used by ``fit``.
        NaN rows stay NaN.
        """
        if self.net_ is None:
            raise RuntimeError("EulerFlow.track needs a fitted field: call fit() first")
        n = len(self.times_)
        for name, v in (("t_from", t_from), ("t_to", t_to)):
            if not isinstance(v, (int, np.integer)) or not 0 <= v < n:
                raise ValueError(f"{name} must be a frame index in [0, {n - 1}], got {v!r}")
        pts = as_points(points, "points")[:, :3].astype(np.float32)
        direction = 1 if t_to >= t_from else -1
        out = [pts]
        x = torch.from_numpy(pts.copy())
        with torch_threads(self.config.num_threads):
            for frame in range(t_from, t_to, direction):
                x = batched(lambda q, f=frame: self._step(q, f, direction), x)
                out.append(x.numpy())
        return np.stack(out)

