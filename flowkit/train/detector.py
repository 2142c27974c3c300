"""Train TrackFlow's learned BEV detector on the simulator's exact boxes, and export it to ONNX.

    flowkit train-detector --out work/detector [--frames 800] [--steps 2000] [--export models/detector.onnx]

Data: street frames of sim TRAIN sequences, both worlds (boxes and procedural meshes), four
lidar presets and 2-5 trucks or buses per street, each cloud turned by a random heading and, half
the time, mirrored, with a random share of its points dropped (domain randomization). Targets
(CenterPoint): per class a Gaussian peak at each box centre with at least ``MIN_POINTS`` points
inside; the box (offset, height above the ground, log size, heading as twice its angle) is
regressed at the centre cell. Loss: the focal loss of CenterNet on the heat maps plus L1 on the
boxes.

The work folder holds the rendered frames (``frames.npz``), checkpoints (``checkpoint.pt``,
written atomically every ``--save-every`` steps) and the log; a run started again in the same
folder resumes from the checkpoint. The pre- and post-processing are
:mod:`flowkit.trackflow.learned`'s, shared with inference.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flowkit.fileutil import atomic_write, atomic_write_fileobj
from flowkit.trackflow.boxes import Boxes
from flowkit.trackflow.learned import CLASSES, METADATA_KEY, NUM_FEATURES, NUM_REGRESSION, BevConfig, bev_input

MIN_POINTS = 5
SENSORS = ("vlp16", "vlp32", "hdl64", "vls128")


def block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class BevDetector(nn.Module):
    """A small multi-scale network: input raster -> output cells ``stride`` (2) times larger ->
    ``levels - 1`` coarser context levels, each 2x coarser, upsampled and joined back -> heat maps
    and box regressions.

    ``levels=2`` is the shipped detector. ``levels=3`` adds a level of 3.2 m cells, which widens
    what a cell sees from about 16 m of the raster to about 30 m (a bus is up to 12 m long); it was
    trained once and not shipped (models/detector.md, "Tried and not shipped").
    """

    def __init__(self, width: int = 32, levels: int = 2):
        super().__init__()
        if levels not in (2, 3):
            raise ValueError(f"levels must be 2 or 3, got {levels!r}")
        self.levels = levels
        # Full resolution only for the first, narrow layer: most of the cost is at the finest raster.
        self.stem = nn.Sequential(block(NUM_FEATURES, width // 2), block(width // 2, width, 2), block(width, width))
        self.down = nn.Sequential(block(width, 2 * width, 2), block(2 * width, 2 * width), block(2 * width, 2 * width))
        if levels == 3:  # the coarse level costs little: its raster is 1/64 of the input's
            self.down2 = nn.Sequential(block(2 * width, 2 * width, 2), block(2 * width, 2 * width))
            self.up2 = nn.Sequential(nn.Upsample(scale_factor=2, mode="nearest"), block(2 * width, 2 * width))
        self.up = nn.Sequential(nn.Upsample(scale_factor=2, mode="nearest"), block(2 * width, width))
        self.join = nn.Sequential(block(2 * width, width), block(width, width))
        self.heat = nn.Conv2d(width, len(CLASSES), 1)
        self.reg = nn.Conv2d(width, NUM_REGRESSION, 1)
        nn.init.constant_(self.heat.bias, -2.19)  # start at a 0.1 prior, as CenterNet does

    def forward(self, x):
        a = self.stem(x)
        d = self.down(a)
        if self.levels == 3:
            d = d + self.up2(self.down2(d))
        f = self.join(torch.cat([a, self.up(d)], 1))
        return self.heat(f), self.reg(f)


class Exported(nn.Module):
    """The ONNX graph: sigmoid heat maps with non-maxima (3 x 3) set to zero, and the boxes."""

    def __init__(self, net: BevDetector):
        super().__init__()
        self.net = net

    def forward(self, x):
        heat, reg = self.net(x)
        heat = torch.sigmoid(heat)
        peak = nn.functional.max_pool2d(heat, 3, 1, 1)
        return heat * (heat == peak).to(heat.dtype), reg


def targets(boxes: Boxes, counts: np.ndarray, ground_map: np.ndarray, cfg: BevConfig):
    """Heat maps (C, S', S'), regressions (8, S', S') and the mask (S', S') of the centre cells."""
    so, cell = cfg.out_size, cfg.out_cell_m
    heat = np.zeros((len(CLASSES), so, so), np.float32)
    reg = np.zeros((NUM_REGRESSION, so, so), np.float32)
    mask = np.zeros((so, so), np.float32)
    grid = np.arange(so)
    for k in range(len(boxes)):
        if counts[k] < MIN_POINTS or boxes.label[k] not in CLASSES:
            continue
        x, y, z, length, width, h, yaw = boxes.params[k]
        u, v = (x + cfg.half_range_m) / cell, (y + cfg.half_range_m) / cell
        i, j = int(np.floor(u)), int(np.floor(v))
        if not (0 <= i < so and 0 <= j < so):
            continue
        c = CLASSES.index(int(boxes.label[k]))
        sigma = max(0.5, 0.15 * min(length, width) / cell)
        g = np.exp(-((grid[:, None] - i) ** 2 + (grid[None, :] - j) ** 2) / (2 * sigma ** 2))
        np.maximum(heat[c], g.astype(np.float32), out=heat[c])
        heat[c, i, j] = 1.0
        reg[:, i, j] = [u - i, v - j, z - ground_map[i, j], np.log(length), np.log(width), np.log(h),
                        np.sin(2 * yaw), np.cos(2 * yaw)]
        mask[i, j] = 1.0
    return heat, reg, mask


def _turn(points: np.ndarray, boxes: Boxes, angle: float, mirror: bool):
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    pts = points.copy()
    pts[:, :2] = pts[:, :2] @ rot.T
    params = boxes.params.copy()
    params[:, :2] = params[:, :2] @ rot.T
    params[:, 6] += angle
    if mirror:
        pts[:, 1] *= -1
        params[:, 1] *= -1
        params[:, 6] *= -1
    return pts, Boxes(params, boxes.score, boxes.label, boxes.track_id)


def render_frames(count: int, cfg: BevConfig, seed: int = 0, log=print) -> dict:
    """``count`` randomized training frames as stacked arrays (inputs float16, targets)."""
    from flowkit.sim import make_sequence, split_seeds

    rng = np.random.default_rng(seed)
    seeds = split_seeds("train", count)
    out = {"x": [], "heat": [], "reg": [], "mask": []}
    t0 = time.time()
    for n, s in enumerate(seeds):
        style = "mesh" if n % 2 else "boxes"
        # More trucks and buses than a default street holds: they are the rarest class.
        frame = make_sequence(s, frames=1, sensor=SENSORS[n % len(SENSORS)], style=style,
                              trucks=int(rng.integers(2, 6)))[0]
        boxes = Boxes.from_sim(frame.boxes, frame.class_names)
        pts, boxes = _turn(frame.points[:, :3].astype(np.float64), boxes, rng.uniform(-np.pi, np.pi),
                           rng.random() < 0.5)
        pts = pts[rng.random(len(pts)) >= rng.uniform(0.0, 0.3)]
        inside = boxes.point_box_index(pts) if len(boxes) else np.zeros(0, np.int64)
        counts = np.bincount(inside[inside >= 0], minlength=len(boxes))
        x, ground_map = bev_input(pts, cfg)
        heat, reg, mask = targets(boxes, counts, ground_map, cfg)
        for key, value in (("x", x[0].astype(np.float16)), ("heat", heat), ("reg", reg), ("mask", mask)):
            out[key].append(value)
        if (n + 1) % 50 == 0:
            log(f"rendered {n + 1}/{count} frames ({time.time() - t0:.0f} s)")
    return {k: np.stack(v) for k, v in out.items()}


def focal_loss(logits, target):
    """CenterNet's penalty-reduced focal loss, normalized by the number of centres."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg = 1 - pos
    pos_loss = -(torch.log(p) * (1 - p) ** 2 * pos).sum()
    neg_loss = -(torch.log(1 - p) * p ** 2 * (1 - target) ** 4 * neg).sum()
    return (pos_loss + neg_loss) / pos.sum().clamp(min=1)


def train(work: Path, *, frames: int, steps: int, batch: int, lr: float, save_every: int, threads: int,
          levels: int = 2, log=print):
    torch.set_num_threads(threads)
    cfg = BevConfig()
    work.mkdir(parents=True, exist_ok=True)
    data_path = work / "frames.npz"
    if data_path.exists():
        data = dict(np.load(data_path))
    else:
        data = render_frames(frames, cfg, log=log)
        atomic_write_fileobj(data_path, lambda f: np.savez(f, **data))
    if len(data["x"]) < batch:  # a resumed folder keeps the frames it was started with
        raise ValueError(f"--batch {batch} is more than the {len(data['x'])} frames rendered in {work}")
    net = BevDetector(levels=levels)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    step = 0
    ckpt = work / "checkpoint.pt"
    if ckpt.exists():
        state = torch.load(ckpt, weights_only=False)
        # The learning-rate schedule spans the run's steps; a checkpoint resumes only the same schedule.
        if state["sched"].get("total_steps") != steps:
            raise ValueError(f"{work} holds a run of --steps {state['sched'].get('total_steps')}, not {steps}: "
                             "resume it with that value, or start a new work folder")
        if state.get("levels", 2) != levels:  # checkpoints before the option are the two-level network
            raise ValueError(f"{work} holds a run of --levels {state.get('levels', 2)}, not {levels}: "
                             "resume it with that value, or start a new work folder")
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        step = state["step"]
        log(f"resumed at step {step}")
    rng = np.random.default_rng(step)
    n = len(data["x"])
    net.train()
    t0 = time.time()
    while step < steps:
        idx = rng.choice(n, batch, replace=False)
        x = torch.from_numpy(data["x"][idx].astype(np.float32))
        heat_t, reg_t, mask = (torch.from_numpy(data[k][idx]) for k in ("heat", "reg", "mask"))
        heat, reg = net(x)
        m = mask[:, None]
        l_heat = focal_loss(heat, heat_t)
        l_reg = (torch.abs(reg - reg_t) * m).sum() / m.sum().clamp(min=1) / NUM_REGRESSION
        loss = l_heat + 2.0 * l_reg
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        if step % 25 == 0:
            log(f"step {step}/{steps}: loss {loss.item():.3f} (heat {l_heat.item():.3f}, box {l_reg.item():.3f}), "
                f"{(time.time() - t0) / 25:.2f} s/step")
            t0 = time.time()
        if step % save_every == 0 or step == steps:
            state = {"net": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "step": step,
                     "levels": levels}
            atomic_write_fileobj(ckpt, lambda f: torch.save(state, f))
    return net, cfg


def export(net: BevDetector, cfg: BevConfig, path: Path, *, training: dict) -> None:
    """The ONNX file with its metadata (the raster config and how it was trained), written atomically."""
    import warnings

    import onnx

    from flowkit.train.export.onnx import OPSET

    net.eval()
    x = torch.zeros(1, NUM_FEATURES, cfg.size, cfg.size)

    def write(tmp):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice; shapes are static
            torch.onnx.export(Exported(net), (x,), tmp, input_names=["bev"], output_names=["heat", "boxes"],
                              opset_version=OPSET, do_constant_folding=True, dynamo=False)
        proto = onnx.load(tmp)
        for key, value in ((METADATA_KEY, cfg.to_json()), ("flowkit_detector_training", json.dumps(training))):
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.save(proto, tmp)

    atomic_write(path, write)


def train_from_args(args) -> None:
    """Train (and export) as ``flowkit train-detector`` asks (its options: :mod:`flowkit.commands.train_detector`)."""
    def log(text):
        print(text, flush=True)
        with open(args.out / "log.txt", "a") as f:
            f.write(text + "\n")

    args.out.mkdir(parents=True, exist_ok=True)
    net, cfg = train(args.out, frames=args.frames, steps=args.steps, batch=args.batch, lr=args.lr,
                     save_every=args.save_every, threads=args.threads, levels=args.levels, log=log)
    if args.export:
        export(net, cfg, args.export, training={"frames": args.frames, "steps": args.steps, "batch": args.batch,
                                                "lr": args.lr, "levels": args.levels, "sensors": list(SENSORS),
                                                "styles": ["boxes", "mesh"], "min_points": MIN_POINTS,
                                                "split": "train"})
        log(f"wrote {args.export}")
