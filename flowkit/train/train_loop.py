"""Student training on pseudo-labels: EPE loss, augmentation, LR schedule, atomic checkpoints, resume.

Loss: mean over labelled points of the L2 end-point error between the
student's flow and the pseudo-label (ZeroFlow's loss), optionally with
ZeroFlow's speed weights ``clip(1.8 s - 0.8, 0.1, 1.0)`` (``s`` in m/s),
which stop the many static points from dominating.

Optionally (``static_threshold_mps``), label vectors slower than a threshold
are set to zero first, so the teacher's small phantom motion on static
structure is not learnt as noise.

Schedule: AdamW with a linear warm-up and a cosine decay to 5% of the peak
learning rate, over the invocation's step count (with a time budget, its running
estimate). Sampling: each step draws ``batch_size`` pairs from a fresh
permutation of all training pairs (every pair once per epoch).

Optionally (``ema_decay``) an exponential moving average of the weights and
BatchNorm statistics is kept next to them. It is what gets validated and
returned; the raw weights' validation is logged beside it, so one run shows
what the average changes.

A checkpoint (model, optimizer, step, random state, history) is written to a
temporary file and renamed over the previous one every ``checkpoint_every``
steps and at the end; :func:`train` continues from it when the config
matches, so a killed run loses at most that many steps.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from flowkit.fileutil import atomic_write
from flowkit.runtime import preprocess as pp
from flowkit.train import data as D
from flowkit.train.student import FastFlow3D, FastFlow3DConfig, to_tensors


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 2000
    batch_size: int = 4
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 50
    min_lr_ratio: float = 0.05
    speed_weighting: bool = True
    # Pseudo-label vectors slower than this (m/s) become zero before the loss: the teacher's
    # small phantom motion on static structure would otherwise be learnt as noise. 0 keeps the
    # labels as they are. 0.5 m/s is the evaluation's own static/dynamic split.
    static_threshold_mps: float = 0.0
    # Augmentation is off by default: on sim driving data in the sensor frame, where most motion
    # runs along the ego heading, +-180 deg rotations with mirroring made the student's sim test
    # error 1.7x larger at an equal step budget (docs/results/distillation_log.md, "Recipe ablations").
    max_yaw_deg: float = 0.0       # random rotation about z within +-max_yaw_deg; 0: none
    flip_prob: float = 0.0         # probability of mirroring y; 0: never
    # Exponential moving average of the weights, updated after every step (torch's AveragedModel);
    # 0: off. With it, validation and the returned model use the averaged weights. The average
    # starts from the first step's weights with no warm-up: choose 1 / (1 - decay) well below the
    # step count (0.999 for runs of several thousand steps, 0.99 for a few hundred).
    ema_decay: float = 0.0
    # bfloat16 autocast for the convolutions. None: on only where it measures faster (AMX/AVX-512
    # CPUs: ~1.5x faster steps); an AVX2 CPU emulates it, ~90x slower than float32 on a conv.
    bf16: bool | None = None
    max_minutes: float | None = None  # time budget of one invocation: ``steps`` cut to what fits, re-estimated every 10 steps
    val_every: int = 250
    checkpoint_every: int = 100
    # Also a checkpoint once this many seconds passed since the last one, so a killed run loses at
    # most about that much work even before its first checkpoint_every steps (0: steps only).
    checkpoint_seconds: float = 60.0
    seed: int = 0
    num_threads: int = 2


def config_hash(student: FastFlow3DConfig, cfg: TrainConfig, data_key: str, init_key: str = "") -> str:
    """What a checkpoint must share with the run to be resumed (steps and intervals may change).

    ``init_key`` names the weights a fine-tuning run started from ("" for random ones)."""
    fixed = {k: v for k, v in asdict(cfg).items() if k not in ("steps", "max_minutes", "val_every", "checkpoint_every",
                                                        "checkpoint_seconds", "num_threads")}
    # bf16 is a speed choice of the machine, like num_threads, so a run may resume on another CPU.
    # It is hashed as the True that every checkpoint hashed while it was a fixed setting.
    fixed["bf16"] = True
    # Fields added later hash only when set, so checkpoints made before they existed still resume.
    for later in ("static_threshold_mps", "ema_decay"):
        if not fixed[later]:
            del fixed[later]
    keyed = {"student": student.to_dict(), "train": fixed, "data": data_key}
    if init_key:  # only when set, so runs from random weights keep their keys
        keyed["init"] = init_key
    text = json.dumps(keyed, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def lr_at(step: int, cfg: TrainConfig, total: int | None = None) -> float:
    """Learning rate at ``step`` of a run of ``total`` steps (default ``cfg.steps``)."""
    total = cfg.steps if total is None else total
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    span = max(1, total - cfg.warmup)
    progress = min(1.0, (step - cfg.warmup) / span)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def batch_tensors(samples, grid: pp.Grid, speed_weighting: bool, static_threshold_mps: float = 0.0):
    """Network inputs, targets and per-point weights for a list of samples."""
    pairs, targets, weights = [], [], []
    for s in samples:
        pair, target = D.to_inputs(s, grid)
        valid = np.isfinite(target).all(axis=1)
        if static_threshold_mps > 0:
            # NaN rows compare False, so unlabelled rows stay unlabelled.
            slow = np.linalg.norm(target, axis=1) * s.frame_rate_hz < static_threshold_mps
            target = np.where(slow[:, None], 0.0, target)
        w = np.zeros(len(target), np.float32)
        if speed_weighting:
            w[valid] = D.speed_weights(target[valid], s.frame_rate_hz)
        else:
            w[valid] = 1.0
        pairs.append(pair)
        targets.append(np.where(valid[:, None], target, 0.0).astype(np.float32))
        weights.append(w)
    inputs = to_tensors(pp.collate(pairs))
    return inputs, torch.from_numpy(np.concatenate(targets)), torch.from_numpy(np.concatenate(weights))


def epe_loss(pred, target, weights):
    """Mean of ``weights * ||pred - target||`` over the labelled points (weight > 0)."""
    n = (weights > 0).sum().clamp(min=1)
    return (weights * torch.linalg.vector_norm(pred - target, dim=1)).sum() / n


@torch.no_grad()
def validate(model: FastFlow3D, samples, grid: pp.Grid) -> dict:
    """Mean EPE on labelled points, overall and on moving ones (> 0.5 m/s), in eval mode."""
    was = model.training
    model.eval()
    err_sum = err_n = dyn_sum = dyn_n = 0.0
    for s in samples:
        pair, target = D.to_inputs(s, grid)
        valid = np.isfinite(target).all(axis=1)
        if not valid.any():
            continue
        pred = model(**to_tensors(pair.arrays())).numpy()
        err = np.linalg.norm(pred[valid] - target[valid], axis=1)
        moving = np.linalg.norm(target[valid], axis=1) * s.frame_rate_hz > 0.5
        err_sum += err.sum()
        err_n += len(err)
        dyn_sum += err[moving].sum()
        dyn_n += moving.sum()
    model.train(was)
    return {"epe": float(err_sum / max(err_n, 1)), "dynamic_epe": float(dyn_sum / dyn_n) if dyn_n else float("nan"),
            "points": int(err_n), "dynamic_points": int(dyn_n)}


def averaged_weights(checkpoint: dict) -> dict | None:
    """The moving-average state dict of a loaded checkpoint (``ema_decay`` runs), as the plain model's keys; else None."""
    avg = checkpoint.get("ema")
    if not avg:
        return None
    # AveragedModel wraps the model as ``module`` and adds its own ``n_averaged`` counter.
    return {k[len("module."):]: v for k, v in avg.items() if k.startswith("module.")}


def load_checkpoint(path) -> dict:
    """A checkpoint written by :func:`train`, loaded without running code from the file.

    ``weights_only=True``: tensors and plain data (dicts, lists, numbers, strings) only. A file
    that needs more (any pickled object, a crafted file among them) is refused with a ValueError
    naming it, so a checkpoint from elsewhere (``--init``) cannot execute anything.
    """
    import pickle

    path = Path(path)
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{path}: not a flowkit checkpoint that loads as tensors and plain data "
                         f"(refused, nothing in it was run): {first}") from None
    if not isinstance(ck, dict):
        raise ValueError(f"{path}: a flowkit checkpoint holds a dict, got {type(ck).__name__}")
    return ck


def _save(path: Path, state: dict) -> None:
    atomic_write(path, lambda tmp: torch.save(state, tmp))


def bf16_is_faster(repeats: int = 3) -> bool:
    """Whether bfloat16 autocast runs a small conv forward and backward faster than float32 here.

    Only CPUs that report an AVX-512 (or newer) capability are timed; elsewhere bfloat16 is
    emulated and the answer is no without a measurement.
    """
    if not torch.backends.cpu.get_cpu_capability().startswith(("AVX512", "AMX")):
        return False
    x = torch.randn(4, 32, 64, 64)
    conv = torch.nn.Conv2d(32, 32, 3, padding=1)
    seconds = {}
    for bf16 in (False, True):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            conv(x).float().sum().backward()  # warm-up
            t0 = time.perf_counter()
            for _ in range(repeats):
                conv(x).float().sum().backward()
        seconds[bf16] = time.perf_counter() - t0
    return seconds[True] < seconds[False] / 1.1


def train(train_samples, val_samples, student: FastFlow3DConfig, cfg: TrainConfig, checkpoint,
          data_key: str = "", progress: bool = True, log=None, until: int | None = None,
          invocation: str | None = None, init_weights: dict | None = None, init_key: str = ""):
    """Train (or resume) a student; returns ``(model, summary)``.

    ``checkpoint`` is the checkpoint path; a matching checkpoint is resumed,
    one from another config raises ValueError (delete it or use another
    work directory). ``log(dict)`` receives a line per validation.
    ``until`` stops (after a checkpoint) once that step is reached, leaving
    the run to be resumed later with the same config. ``invocation`` (e.g.
    the command line) is appended to the run's ``invocations``, kept in the
    checkpoint, so a resumed run lists exactly the invocations that trained it.
    ``init_weights`` (a state dict of the same student config) starts a fresh
    run from those weights instead of random ones (fine-tuning); the optimizer
    and the schedule start fresh. ``init_key`` names those weights in the
    checkpoint's key, so the run resumes only with the same starting point.
    """
    from tqdm.auto import tqdm

    if not train_samples:
        raise ValueError("no training samples")
    checkpoint = Path(checkpoint)
    if init_weights is not None and not init_key:
        raise ValueError("init_weights needs an init_key that names them (e.g. the checkpoint's hash)")
    key = config_hash(student, cfg, data_key, init_key)
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.num_threads)
    use_bf16 = bf16_is_faster() if cfg.bf16 is None else bool(cfg.bf16)
    torch.manual_seed(cfg.seed)
    model = FastFlow3D(student)
    if init_weights is not None:
        model.load_state_dict(init_weights)  # before the average below, which copies the model
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = None
    if cfg.ema_decay:
        if not 0 < cfg.ema_decay < 1:
            raise ValueError(f"ema_decay must be in (0, 1), got {cfg.ema_decay}")
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

        # use_buffers: BatchNorm running statistics are averaged too. Its integer num_batches_tracked
        # becomes meaningless in the average; harmless because every BatchNorm here uses a fixed momentum
        # and never reads it (nor does the ONNX export).
        ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=True)
    rng = np.random.default_rng(cfg.seed)
    state = {"step": 0, "history": [], "val": [], "order": [], "seconds": 0.0}
    if checkpoint.exists():
        ck = load_checkpoint(checkpoint)
        if ck.get("key") != key:
            raise ValueError(f"checkpoint {checkpoint} was made by another student/training config or data; "
                             f"remove it or use another work directory")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        if ema is not None:
            ema.load_state_dict(ck["ema"])
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        state = ck["state"]
    state.setdefault("invocations", [])  # checkpoints made before the field existed
    if invocation is not None:
        state["invocations"].append(invocation)

    last_save = [time.perf_counter()]

    def save():
        last_save[0] = time.perf_counter()
        _save(checkpoint, {"key": key, "model": model.state_dict(), "optimizer": opt.state_dict(),
                           "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "state": state,
                           "ema": ema.state_dict() if ema is not None else None, "student": student.to_dict(), "train": asdict(cfg)})

    model.train()
    # The step count of this invocation: cfg.steps, or with a time budget what fits in it at the
    # speed measured since its first step (so a resumed run can be given a new budget).
    state["total"] = cfg.steps
    first, t_first = state["step"], None
    bar = tqdm(total=state["total"], initial=state["step"], desc="train student", disable=not progress)
    t0 = time.perf_counter() - state["seconds"]
    try:
        while state["step"] < min(state["total"], until or state["total"]):
            step = state["step"]
            if t_first is None:
                t_first = time.perf_counter()
            if len(state["order"]) < cfg.batch_size:
                state["order"] += rng.permutation(len(train_samples)).tolist()
            idx, state["order"] = state["order"][:cfg.batch_size], state["order"][cfg.batch_size:]
            batch = [D.augment(train_samples[i], rng, cfg.max_yaw_deg, cfg.flip_prob) for i in idx]
            inputs, target, weights = batch_tensors(batch, student.grid, cfg.speed_weighting, cfg.static_threshold_mps)
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg, state["total"])
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16):
                pred = model(**inputs, batch_size=len(batch))
            loss = epe_loss(pred.float(), target, weights)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if ema is not None:
                ema.update_parameters(model)
            state["history"].append(float(loss.detach()))
            state["step"] = step + 1
            state["seconds"] = time.perf_counter() - t0
            done_here = state["step"] - first
            if cfg.max_minutes is not None and done_here % 10 == 0:
                # Budget from the mean speed of this invocation so far, every 10 steps: on a shared
                # machine the first steps alone can be several times slower or faster than the
                # rest. The 10% margin roughly covers validation passes (with ema_decay each
                # validation runs twice, so such runs end a little later).
                per_step = (time.perf_counter() - t_first) / done_here
                fits = int(0.9 * cfg.max_minutes * 60 / per_step)
                state["total"] = max(state["step"], min(cfg.steps, first + fits))
                bar.total = state["total"]
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(state['history'][-20:]):.4f}")
            done = state["step"] == state["total"]
            if val_samples and (state["step"] % cfg.val_every == 0 or done):
                v = {"step": state["step"], **validate(model if ema is None else ema.module, val_samples, student.grid),
                     "train_loss": float(np.mean(state["history"][-cfg.val_every:]))}
                if ema is not None:
                    raw = validate(model, val_samples, student.grid)
                    v.update(raw_epe=raw["epe"], raw_dynamic_epe=raw["dynamic_epe"])
                state["val"].append(v)
                if log:
                    log(v)
            if (state["step"] % cfg.checkpoint_every == 0 or done or state["step"] == until
                    or (cfg.checkpoint_seconds and time.perf_counter() - last_save[0] >= cfg.checkpoint_seconds)):
                save()
    finally:
        bar.close()
        torch.set_num_threads(prev_threads)
    if invocation is not None and state["step"] == first:
        save()  # no step ran (the run was complete): the loop saved nothing, so record the invocation here
    if ema is not None:
        model = ema.module
    model.eval()
    hist = state["history"]
    k = max(1, min(50, len(hist) // 10))
    summary = {
        "steps": state["step"], "planned_steps": cfg.steps, "batch_size": cfg.batch_size, "pairs_seen": state["step"] * cfg.batch_size,
        "train_pairs": len(train_samples), "epochs": state["step"] * cfg.batch_size / len(train_samples),
        "loss_first": float(np.mean(hist[:k])), "loss_last": float(np.mean(hist[-k:])),
        "loss_curve": [float(np.mean(c)) for c in np.array_split(np.asarray(hist), min(20, len(hist)))],
        "train_seconds": state["seconds"], "invocations": list(state["invocations"]),
        "weights": "moving average" if ema is not None else "last step", "validation": state["val"], "config": asdict(cfg),
        "bf16_used": use_bf16,
    }
    return model, summary
