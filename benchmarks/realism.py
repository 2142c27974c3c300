"""Realism report: real lidar next to the simulator's box world and its mesh world.

    python benchmarks/realism.py [--seeds 2] [--model models/zeroflow.onnx] [--pairs 3] [--no-model]

Part 1, sweep statistics, inside 35 m of the sensor, per rig: the real sweeps of that rig and
frame 0 of ``--seeds`` VAL streets rendered with the matching preset in each style:

| rig | real | preset |
|---|---|---|
| AV2 (two VLP-32C) | the AV2 sweep with labelled boxes | av2 |
| KITTI HDL-64E | frame 0 of both KITTI clips | hdl64 |
| Ouster OS-1-128 | frame 0 of the Ouster clip | os1_128 |

Columns: points; ground share (``flowkit.runtime.ground.ground_mask``); median nearest-neighbour
spacing at 0-10, 10-20 and 20-35 m; the local shape of the non-ground points from their 16
nearest neighbours (median planarity, share "scattered": smallest / largest eigenvalue > 0.1,
as foliage and noise are); ground roughness (the spread of ground points around a plane
fitted per 2 m cell); and, where boxes exist (the AV2 sweep and every sim frame), points per
vehicle at 0-10, 10-20 and 20-35 m and how far vehicle points lie inside their box (distance to
the nearest side, end or top face: the box world's cars are their boxes).

Part 2, the shipped model on both worlds (``--pairs`` VAL streets x 3 frames, av2 preset): mean
Dynamic Normalized EPE, per class, the median predicted / true speed of moving vehicles and
pedestrians, and phantom motion on static points, for the network alone and for the default
``predict``. The real figures to compare with come from ``benchmarks/real_check.py``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

RIGS = (("AV2", "av2", ("av2_detection_frame.npz", None)),
        ("KITTI HDL-64E", "hdl64", ("kitti_hdl64_6frames.npz", "points_0"), ("kitti_raw_0002_3frames.npz", "points_0")),
        ("Ouster OS-1-128", "os1_128", ("ouster_os1_128_3frames.npz", "points_0")))
VEHICLES = ("REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "BOX_TRUCK", "TRUCK", "VEHICULAR_TRAILER", "ARTICULATED_BUS",
            "TRUCK_CAB", "SCHOOL_BUS")
BINS = ((0, 10), (10, 20), (20, 35))


def _shape(xyz, k=16):
    """Planarity and scattering per point from its k nearest neighbours."""
    from flowkit.eval.real_checks import local_shape

    if len(xyz) <= k:
        return np.zeros(0), np.zeros(0)
    w = np.clip(local_shape(xyz, k)[1], 0, None)  # ascending
    top = np.maximum(w[:, 2], 1e-12)
    return (w[:, 1] - w[:, 0]) / top, w[:, 0] / top


def _box_gap(xyz, box):
    """Distance of each point to the nearest side, end or top face of its box. The box world's
    cars are their boxes (gap ~ 0); real bodies are rounded and inset from the label."""
    x, y, z, length, width, h, yaw = box[:7]
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = xyz[:, 0] - x, xyz[:, 1] - y
    u, v, w = c * dx + s * dy, -s * dx + c * dy, xyz[:, 2] - z
    return np.minimum.reduce([length / 2 - np.abs(u), width / 2 - np.abs(v), h / 2 - w])


def _roughness(ground_xyz, cell=2.0):
    """Median over 2 m cells (>= 10 points) of the RMS distance to the cell's fitted plane."""
    key = np.floor(ground_xyz[:, :2] / cell).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    out = []
    for c in np.flatnonzero(np.bincount(inv) >= 10):
        p = ground_xyz[inv == c]
        q = p - p.mean(axis=0)
        out.append(np.sqrt(np.linalg.eigvalsh(q.T @ q / len(q))[0]))
    return float(np.median(out)) if out else float("nan")


def sweep_stats(points, boxes=None, vehicle=None) -> dict:
    """``boxes`` (M, >=7) x y z l w h yaw (box centre), ``vehicle`` (M,) bool."""
    from scipy.spatial import cKDTree

    from flowkit.runtime.ground import ground_mask
    from flowkit.trackflow.boxes import Boxes

    xyz = np.asarray(points[:, :3], np.float64)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    inb = r < 35.0
    xyz, r = xyz[inb], r[inb]
    g = ground_mask(xyz)
    nn = cKDTree(xyz).query(xyz, k=2)[0][:, 1]
    planarity, scatter = _shape(xyz[~g])
    out = {"points": len(xyz), "ground": float(g.mean()),
           "spacing": [float(np.median(nn[(r >= a) & (r < b)])) if ((r >= a) & (r < b)).any() else np.nan
                       for a, b in BINS],
           "planarity": float(np.median(planarity)), "scattered": float((scatter > 0.1).mean()),
           "roughness": _roughness(xyz[g])}
    if boxes is not None and len(boxes):
        counts = {b: [] for b in BINS}
        veh_pts = []
        members = Boxes.from_params(np.asarray(boxes)[:, :7]).contains(xyz)
        for m, (box, is_vehicle) in enumerate(zip(boxes, vehicle)):
            if not is_vehicle:
                continue
            d = np.hypot(box[0], box[1])
            inside = members[:, m] & ~g
            for a, b in BINS:
                if a <= d < b:
                    counts[(a, b)].append(int(inside.sum()))
            if inside.sum() >= 20:
                veh_pts.append((box, _box_gap(xyz[inside], box)))
        out["vehicle_points"] = [float(np.median(counts[b])) if counts[b] else np.nan for b in BINS]
        out["vehicles"] = sum(len(v) for v in counts.values())
        d = np.concatenate([gap for _, gap in veh_pts]) if veh_pts else np.zeros(0)
        out["box_gap"] = float(np.median(d)) if len(d) else np.nan
        out["on_box"] = float((d < 0.03).mean()) if len(d) else np.nan
    return out


def real_sweeps(rig):
    from flowkit.data.locations import real_clips_dir

    clips = real_clips_dir()
    for file, key in rig[2:]:
        path = clips / file
        if not path.exists():
            continue
        with np.load(path) as d:
            if key is None:
                names = [str(c) for c in d["box_category"]]
                yield file, d["points"], d["boxes"], np.array([n in VEHICLES for n in names])
            else:
                yield file, d[key], None, None


def sim_sweeps(preset, style, seeds, cpu_s=None):
    """Frame 0 of ``seeds`` VAL streets; ``cpu_s`` (a list) collects each one's rendering CPU seconds."""
    import time

    from flowkit.sim import CLASS_NAMES, make_sequence, split_seeds

    for seed in split_seeds("val", seeds):
        t0 = time.process_time()
        f = make_sequence(seed, frames=1, sensor=preset, style=style)[0]
        if cpu_s is not None:
            cpu_s.append(time.process_time() - t0)
        boxes = f.boxes  # x y z (box centre) l w h yaw class track, ego frame
        vehicle = np.array([CLASS_NAMES[int(c)] in VEHICLES for c in boxes[:, 7]])
        yield f"seed {seed}", f.points, boxes, vehicle


def _fmt(v, digits=2):
    return "-" if v is None or v != v else f"{v:.{digits}f}"


def part1(seeds):
    print("## Sweep statistics (inside 35 m)\n")
    print("| rig | data | points | ground | NN spacing 0-10 / 10-20 / 20-35 m (cm) | planarity | scattered | "
          "ground roughness (cm) | vehicles | points per vehicle 0-10 / 10-20 / 20-35 m | vehicle point to box face, "
          "median (cm) | vehicle points within 3 cm of a box face |")
    print("|---|---|---:|---:|---|---:|---:|---:|---:|---|---:|---:|")
    render_cpu = []
    for rig in RIGS:
        groups = [("real", list(real_sweeps(rig)))]
        cpu = {style: [] for style in ("boxes", "mesh")}
        groups += [(f"sim {style}", list(sim_sweeps(rig[1], style, seeds, cpu[style]))) for style in cpu]
        render_cpu.append((rig[0], {style: float(np.median(v)) for style, v in cpu.items()}))
        for label, sweeps in groups:
            if not sweeps:
                print(f"| {rig[0]} | {label} | (not found) |" + " |" * 9)
                continue
            stats = [sweep_stats(p, b, v) for _, p, b, v in sweeps]

            def mean(key, i=None):
                vals = [s[key] if i is None else s[key][i] for s in stats if key in s]
                vals = [v for v in vals if v == v]
                return float(np.mean(vals)) if vals else float("nan")

            spacing = " / ".join(_fmt(100 * mean("spacing", i), 1) for i in range(3))
            veh = " / ".join(_fmt(mean("vehicle_points", i), 0) for i in range(3)) if "vehicle_points" in stats[0] else "-"
            n_veh = sum(s.get("vehicles", 0) for s in stats) if "vehicles" in stats[0] else "-"
            print(f"| {rig[0]} | {label} ({len(sweeps)}) | {mean('points'):.0f} | {100 * mean('ground'):.0f} % | "
                  f"{spacing} | {_fmt(mean('planarity'))} | {100 * mean('scattered'):.0f} % | "
                  f"{_fmt(100 * mean('roughness'), 1)} | {n_veh} | {veh} | {_fmt(100 * mean('box_gap'), 1)} | "
                  f"{_fmt(100 * mean('on_box'), 0)} % |", flush=True)
    print("\nRendering one frame, median CPU seconds (one sequence of one frame per VAL street): "
          + "; ".join(f"{rig} boxes {c['boxes']:.2f}, mesh {c['mesh']:.2f}" for rig, c in render_cpu))


def part2(model, pairs, frames):
    import flowkit
    from flowkit.eval.evaluation import compensate, evaluate, pairs_from_sim
    from flowkit.eval.real_checks import speed_table

    shown = Path(model).name if Path(model).is_absolute() else model
    print(f"\n## {shown} on both worlds ({pairs} VAL streets x {frames} frames, av2 preset)\n")
    print("| world | run | mean Dyn. Norm. EPE | per class | vehicle speed ratio (cos) | pedestrian speed ratio (cos) | "
          "phantom on static points |")
    print("|---|---|---:|---|---|---|---:|")
    for style in ("boxes", "mesh"):
        data = list(pairs_from_sim("val", pairs, frames=frames, sensor="av2", style=style))
        for run, kw in (("network only", {"refine": False, "static_gate": False}), ("default predict", {})):
            predict = flowkit.Estimator(model, num_threads=2, **kw).predict
            r = evaluate(predict, data, name=run).bucketed
            classes = ", ".join(f"{k} {v[1]:.3f}" for k, v in r.per_class.items() if k != "BACKGROUND")
            rows = {row["category"]: row for row in speed_table(predict, data)}

            def speed(name):
                row = rows.get(name)
                return "-" if row is None else f"{row['speed_ratio']:.2f} ({row['cosine']:.2f})"

            phantom, static = 0, 0
            for p in data:
                gt = p.compensated_gt()
                still = p.eval_mask() & (np.linalg.norm(gt, axis=1) < 0.05)
                pred = compensate(predict(p.pc_t, p.pc_t1, ego_motion=p.ego_motion), p.pc_t, p.ego_motion)
                phantom += int((np.linalg.norm(pred[still], axis=1) > 0.1).sum())
                static += int(still.sum())
            print(f"| {style} | {run} | {r.mean_dynamic_norm_epe:.3f} | {classes} | {speed('REGULAR_VEHICLE')} | "
                  f"{speed('PEDESTRIAN')} | {100 * phantom / max(static, 1):.1f} % |", flush=True)


def main(argv=None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from flowkit.bench import cpu_description
    from flowkit.runtime.paths import default_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2, help="VAL streets per preset and style")
    ap.add_argument("--model", default=str(default_model()))
    ap.add_argument("--pairs", type=int, default=3, help="VAL streets for the model section")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--no-model", action="store_true", help="sweep statistics only")
    args = ap.parse_args(argv)
    print(f"CPU: {cpu_description()}\n")
    part1(args.seeds)
    if not args.no_model:
        part2(args.model, args.pairs, args.frames)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
