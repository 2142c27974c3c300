"""Synthetic world statistics and generation speed.

Prints, per sensor preset, for ``--runs`` sequences of ``--frames`` frames
(seeds from the "val" split):

- generation time per sequence (median wall and CPU seconds) and per frame;
- a baseline timed in the same run on the same frames: the same ray caster
  without azimuth culling and with a plain (unbracketed) ground search,
  so the ratio shows what the culling buys;
- points per frame, ground share, moving share;
- the share of points per class and per AV2 meta-class (all points, inside
  the 35 m evaluation box, and non-ground inside it), and how often
  pedestrians and cyclists are present near the ego;
- the same class shares on the real Argoverse 2 pair a when it is available
  (that pair is already ground-removed, so compare it with the non-ground
  column);
- a sweep profile (horizontal range, height, intensity) next to the raw real
  AV2 sweep of pair b.

Usage: ``python benchmarks/sim_stats.py [--sensors vlp32 av2] [--frames 50] [--runs 3]``.
Times are wall-clock and CPU time on whatever else the machine is running.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from flowkit.data.locations import labelled_pair, raw_pair
from flowkit.eval.metrics import AV2_META_CLASSES
from flowkit.sim import CLASS_NAMES, make_sequence, split_seeds
from flowkit.sim.sequence import _render_frame, build_world

REAL = labelled_pair()
REAL_RAW = raw_pair()
EVAL_BOX = 35.0


def meta_of(classes):
    """AV2 meta-class name per point (None for ignored categories)."""
    lookup = {}
    for meta, names in AV2_META_CLASSES.items():
        for n in names:
            if n in CLASS_NAMES:
                lookup[CLASS_NAMES.index(n)] = meta
    lookup[-1] = "BACKGROUND"
    return np.array([lookup.get(int(c), "IGNORED") for c in classes])


def shares(classes, masks: dict) -> list:
    rows = []
    for c in np.unique(classes):
        name = "BACKGROUND (-1)" if c < 0 else CLASS_NAMES[c]
        rows.append((name, *[float(np.mean(classes[m] == c)) if m.any() else float("nan") for m in masks.values()]))
    return rows


def print_table(title, header, rows):
    print(f"\n{title}")
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join(["---"] * len(header)) + "|")
    for r in rows:
        print("| " + " | ".join(f"{v:.2%}" if isinstance(v, float) else str(v) for v in r) + " |")


class _PlainTerrain:
    """The same height field without its bounding planes: the ground search samples the whole range."""

    def __init__(self, terrain):
        self.terrain = terrain

    def __call__(self, x, y):
        return self.terrain(x, y)


def baseline_frame_seconds(seed, sensor, repeats=2):
    """Median wall seconds per frame: culled caster vs the brute-force reference, on the same frame."""
    world, cfg = build_world(seed, 1, sensor)
    dirs = cfg.directions()
    E0, E1 = world.ego_pose(0.0), world.ego_pose(1 / cfg.rate_hz)
    A0, A1 = world.actor_poses(0.0), world.actor_poses(1 / cfg.rate_hz)
    times = {"culled": [], "brute": []}
    counts = {}
    for _ in range(repeats):
        for mode in ("culled", "brute"):
            terrain = world.terrain
            if mode == "brute":
                world.terrain = _PlainTerrain(terrain)
            t0 = time.perf_counter()
            f = _render_frame(world, cfg, dirs, E0, E1, A0, A1, 0.0, np.random.default_rng(0), cull=mode == "culled")
            times[mode].append(time.perf_counter() - t0)
            counts[mode] = len(f.points)
            world.terrain = terrain
    return {m: float(np.median(v)) for m, v in times.items()}, counts


def run_sensor(sensor, frames, runs):
    seeds = split_seeds("val", runs)
    wall, cpu, seqs = [], [], []
    for seed in seeds:
        t0, c0 = time.perf_counter(), time.process_time()
        seqs.append(make_sequence(seed, frames=frames, sensor=sensor))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    base, counts = baseline_frame_seconds(seeds[0], sensor)
    frames_all = [f for s in seqs for f in s]
    n = np.array([len(f.points) for f in frames_all])
    cls = np.concatenate([f.classes for f in frames_all])
    ground = np.concatenate([f.is_ground for f in frames_all])
    near = np.concatenate([np.abs(f.xyz[:, :2]).max(axis=1) <= EVAL_BOX for f in frames_all])
    moving = np.concatenate([np.linalg.norm(f.flow_compensated, axis=1) > 0.05 for f in frames_all])

    print(f"\n## sensor {sensor}: {runs} sequences x {frames} frames (val seeds {seeds[0]}..{seeds[-1]})")
    print(f"generation: median {np.median(wall):.1f} s wall, {np.median(cpu):.1f} s CPU per sequence "
          f"({np.median(wall) / frames * 1000:.0f} ms wall per frame); runs: {', '.join(f'{w:.1f}' for w in wall)} s")
    print(f"baseline on one frame: culled caster {base['culled'] * 1000:.0f} ms vs brute force "
          f"{base['brute'] * 1000:.0f} ms (x{base['brute'] / base['culled']:.1f}); points {counts['culled']} vs {counts['brute']}")
    print(f"points per frame: mean {n.mean():.0f}, min {n.min()}, max {n.max()}; ground {ground.mean():.1%}; "
          f"moving (>0.05 m/frame) {moving.mean():.1%} of all, {moving[near & ~ground].mean():.1%} of non-ground within {EVAL_BOX:.0f} m")
    masks = {"all points": np.ones_like(near), f"within {EVAL_BOX:.0f} m": near, f"non-ground within {EVAL_BOX:.0f} m": near & ~ground}
    print_table("class shares", ["class", *masks], shares(cls, masks))
    meta = meta_of(cls)
    rows = [(m, *[float(np.mean(meta[k] == m)) for k in masks.values()]) for m in [*AV2_META_CLASSES, "IGNORED"]]
    print_table("AV2 meta-class shares", ["meta-class", *masks], rows)
    ped, cyc = CLASS_NAMES.index("PEDESTRIAN"), CLASS_NAMES.index("BICYCLIST")
    for name, c in (("PEDESTRIAN", ped), ("BICYCLIST", cyc)):
        per_frame = np.array([((f.classes == c) & (np.abs(f.xyz[:, :2]).max(axis=1) <= EVAL_BOX)).sum() for f in frames_all])
        inst = np.array([len(np.unique(f.instance[(f.classes == c) & (np.abs(f.xyz[:, :2]).max(axis=1) <= EVAL_BOX)]))
                         for f in frames_all])
        print(f"{name} within {EVAL_BOX:.0f} m: {per_frame.mean():.0f} points/frame (median {np.median(per_frame):.0f}), "
              f"{inst.mean():.1f} instances/frame, present in {np.mean(per_frame >= 20):.0%} of frames (>= 20 points)")
    return [profile(s[0].points) for s in seqs]


def profile(points) -> dict:
    r = np.hypot(points[:, 0], points[:, 1])
    out = {"points": len(points), "median range m": float(np.median(r)), "within 35 m": float(np.mean(r <= EVAL_BOX)),
           "beyond 70 m": float(np.mean(r > 70)), "median z m": float(np.median(points[:, 2]))}
    if points.shape[1] > 3:
        i = points[:, 3]
        out.update({"intensity p5/p50/p95": "/".join(f"{v:.0f}" for v in np.percentile(i, [5, 50, 95])),
                    "intensity > 100": float(np.mean(i > 100))})
    return out


def print_profiles(profiles: dict):
    keys = list(next(iter(profiles.values()))[0])
    print("\n## sweep profile (first frame of each sequence, mean of numbers; real: pair b sweep 0)")
    print("| | " + " | ".join(keys) + " |")
    print("|" + "---|" * (len(keys) + 1))
    for name, rows in profiles.items():
        cells = []
        for k in keys:
            vals = [r[k] for r in rows]
            if isinstance(vals[0], str):
                cells.append(vals[0] if len(vals) == 1 else " ; ".join(vals))
            elif k == "points":
                cells.append(f"{np.mean(vals):.0f}")
            elif k.endswith(" m m") or k.startswith("median"):
                cells.append(f"{np.mean(vals):.1f}")
            else:  # shares
                cells.append(f"{np.mean(vals):.1%}")
        print(f"| {name} | " + " | ".join(cells) + " |")


def real_shares():
    if not REAL.exists():
        print(f"\n(real pair not found at {REAL}; skipping the AV2 comparison)")
        return
    with np.load(REAL) as d:
        classes, pc0, valid = d["classes"], d["pc0"], d["flow_valid"]
    near = np.abs(pc0[:, :2]).max(axis=1) <= EVAL_BOX
    masks = {"all points": np.ones(len(classes), bool), f"within {EVAL_BOX:.0f} m": near, "flow_valid": valid}
    print(f"\n## real AV2 pair a ({len(pc0)} points, already ground-removed): compare with the non-ground column")
    print_table("class shares", ["class", *masks], shares(classes, masks))
    meta = meta_of(classes)
    rows = [(m, *[float(np.mean(meta[k] == m)) for k in masks.values()]) for m in [*AV2_META_CLASSES, "IGNORED"]]
    print_table("AV2 meta-class shares", ["meta-class", *masks], rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sensors", nargs="+", default=["vlp32", "av2"])
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    profiles = {}
    for sensor in args.sensors:
        profiles[f"sim {sensor}"] = run_sensor(sensor, args.frames, args.runs)
    real_shares()
    if REAL_RAW.exists():
        with np.load(REAL_RAW) as d:
            profiles["real AV2 (pair b)"] = [profile(d["pc0"])]
    print_profiles(profiles)


if __name__ == "__main__":
    main()
