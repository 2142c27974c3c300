"""Label-free checks of a scene-flow method on real lidar, plus vehicle speeds on the labelled pair.

Real sweeps with flow labels are scarce, so most real-domain checks here need no labels:

- **phantom motion**: the share of points whose object motion (flow minus ego
  motion) exceeds ``threshold_m`` per frame. In ordinary street scenes only a
  few percent of the points truly move, so a method that calls many more
  "moving" is wrong on most of them (walls, vegetation, the ground behind a car).
  Points are counted inside the evaluation's 35 m box around the sensor, on all
  finite rows of ``pc_t`` (ground included: a method that moves the ground is wrong).
- **Chamfer after warping**: the mean distance from ``pc_t + flow`` to its nearest
  neighbour in ``pc_t1`` (both in the 35 m box), beside the same with ego motion only;
  a method that moves static structure without making the match better shows up as
  phantom motion with no Chamfer gain.
- **ground** (:func:`ground_check`): how much of the road a ground filter finds, against
  points that lie on a horizontal surface at the bottom of their 4 m column, and how much
  vertical structure (walls, trunks, car sides) it calls ground.
- **vehicle speeds** on the labelled pair (:func:`speed_table`): median predicted /
  true speed and cosine of moving points per category.

Clips without poses get their ego motion from :func:`flowkit.runtime.egomotion.estimate`; clips
with poses use them. Every method sees the same ego motion.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from flowkit.data.locations import real_clips_dir, real_data_dir

PHANTOM_THRESHOLD_M = 0.1     # object motion per frame (1 m/s at 10 Hz)
BOX_M = 35.0                  # the evaluation's box around the sensor, metres
MOVING_M_PER_FRAME = 0.05     # labelled points faster than this count as moving in speed_table
# (file, sensor); each clip contributes one pair of consecutive frames (0 -> 1 by default).
CLIPS = (
    ("kitti_hdl64_6frames.npz", "KITTI HDL-64E"),
    ("kitti_raw_0002_3frames.npz", "KITTI raw HDL-64E"),
    ("ouster_os1_128_3frames.npz", "Ouster OS-1-128"),
)


@dataclass
class RawPair:
    """Two consecutive raw sweeps in their own sensor frames and the ego motion between them."""

    name: str
    sensor: str
    pc_t: np.ndarray
    pc_t1: np.ndarray
    ego_motion: np.ndarray | None  # None: not known (estimate it)
    ego_source: str = "poses"


def raw_pairs(clips_dir: Path | None = None, real_dir: Path | None = None, *, frames=(0, 1)) -> list[RawPair]:
    """The real raw pairs that are present: AV2 pair b (a pair of its own, with ``frames=(0, 1)``
    only), then frames ``frames`` of every clip that has them.

    Missing files and clips without those frames are skipped; an empty list means no real data.
    """
    clips_dir = Path(clips_dir) if clips_dir is not None else real_clips_dir()
    real_dir = Path(real_dir) if real_dir is not None else real_data_dir()
    out = []
    b = real_dir / "av2_pair_b_unlabeled.npz"
    if b.exists() and tuple(frames) == (0, 1):
        with np.load(b, allow_pickle=False) as d:
            out.append(RawPair("av2_pair_b", "AV2 (2x VLP-32C)", d["pc0"], d["pc1"], None, "estimated"))
    i, j = frames
    for file, sensor in CLIPS:
        path = clips_dir / file
        if not path.exists():
            continue
        with np.load(path, allow_pickle=False) as d:
            if f"points_{i}" not in d.files or f"points_{j}" not in d.files:
                continue
            T = None
            if "poses" in d.files:
                poses = d["poses"].astype(np.float64)
                T = np.linalg.solve(poses[j], poses[i])  # frame j <- frame i
            out.append(RawPair(f"{Path(file).stem}:{i}-{j}", sensor, d[f"points_{i}"], d[f"points_{j}"], T,
                               "poses" if T is not None else "estimated"))
    return out


def with_ego_motion(pair: RawPair) -> RawPair:
    """``pair`` with its ego motion filled in by ICP when the data has no poses."""
    if pair.ego_motion is not None:
        return pair
    from flowkit.runtime.egomotion import estimate

    T = estimate(pair.pc_t[:, :3], pair.pc_t1[:, :3])
    return RawPair(pair.name, pair.sensor, pair.pc_t, pair.pc_t1, T, "estimated")


def _in_box(xyz: np.ndarray) -> np.ndarray:
    return (np.abs(xyz[:, 0]) < BOX_M) & (np.abs(xyz[:, 1]) < BOX_M) & np.isfinite(xyz).all(axis=1)


def phantom_check(flow: np.ndarray, pair: RawPair, *, threshold_m: float = PHANTOM_THRESHOLD_M) -> dict:
    """Label-free figures of one method's ``flow`` on ``pair`` (ego motion known or estimated).

    Returns ``moving_share`` (the phantom-motion share, see the module docstring),
    ``chamfer_m`` (mean nearest-neighbour distance of ``pc_t + flow`` to ``pc_t1``) and
    ``chamfer_ego_m`` (the same with the ego motion alone).
    """
    from scipy.spatial import cKDTree

    T = pair.ego_motion
    if T is None:
        raise ValueError(f"{pair.name}: no ego motion; call with_ego_motion(pair) first")
    p = np.asarray(pair.pc_t[:, :3], dtype=np.float64)
    q = np.asarray(pair.pc_t1[:, :3], dtype=np.float64)
    flow = np.asarray(flow, dtype=np.float64)
    if flow.shape != p.shape:
        raise ValueError(f"flow has shape {flow.shape}, expected {p.shape} for {pair.name}")
    ego = p @ T[:3, :3].T + T[:3, 3]
    obj = flow - (ego - p)
    box = _in_box(ego) & np.isfinite(flow).all(axis=1)
    moving = np.linalg.norm(obj, axis=1) > threshold_m
    tree = cKDTree(q[_in_box(q)])
    d_flow, _ = tree.query((p + flow)[box], workers=-1)
    d_ego, _ = tree.query(ego[box], workers=-1)
    return {"points": int(box.sum()), "moving_share": float(moving[box].mean()),
            "chamfer_m": float(d_flow.mean()), "chamfer_ego_m": float(d_ego.mean())}


def local_shape(xyz: np.ndarray, k: int, radius: float = np.inf):
    """Principal axes of each point's ``k`` nearest neighbours (needs scipy): ``(rows, values,
    vectors)`` for the rows whose neighbours all lie within ``radius``; ``values`` (R, 3) ascending,
    ``vectors`` (R, 3, 3) with the matching axes in columns (column 0 is the surface normal)."""
    from scipy.spatial import cKDTree

    d, i = cKDTree(xyz).query(xyz, k=k, distance_upper_bound=radius)
    rows = np.flatnonzero(np.isfinite(d).all(axis=1))
    nb = xyz[i[rows]] - xyz[i[rows]].mean(axis=1, keepdims=True)
    values, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return rows, values, vectors


def surface_shape(xyz: np.ndarray, *, radius: float = 0.5, k: int = 12, column_m: float = 4.0):
    """Label-free ground reference of a raw street sweep (needs scipy).

    Returns ``(road, vertical)`` bool masks: ``road`` = points whose ``k`` nearest neighbours all
    lie within ``radius`` and form a horizontal surface (normal within 14 degrees of z) no more
    than 0.3 m above the lowest point of their ``column_m`` column; ``vertical`` = points with the
    same neighbourhood test whose surface normal is within 30 degrees of horizontal and which
    stand 0.3 m or more above that lowest point. Sparse points (far rings) are in neither.
    """
    xyz = np.asarray(xyz[:, :3], np.float64)
    road = np.zeros(len(xyz), bool)
    vertical = np.zeros(len(xyz), bool)
    if len(xyz) <= k:
        return road, vertical
    ok, _, vectors = local_shape(xyz, k, radius)
    normal_z = np.abs(vectors[:, 2, 0])
    _, col = np.unique(np.floor(xyz[:, :2] / column_m).astype(np.int64), axis=0, return_inverse=True)
    col = col.ravel()
    low = np.full(col.max() + 1, np.inf)
    np.minimum.at(low, col, xyz[:, 2])
    height = xyz[ok, 2] - low[col[ok]]
    road[ok] = (normal_z > np.cos(np.radians(14))) & (height < 0.3)
    vertical[ok] = (normal_z < np.sin(np.radians(30))) & (height >= 0.3)
    return road, vertical


def ground_check(mask_fn: Callable, xyz: np.ndarray) -> dict:
    """``mask_fn(xyz) -> bool ground mask`` on one raw sweep, inside the 35 m box: the share of
    points flagged, the share of the road reference flagged (recall) and the share of vertical
    structure flagged (ideal 0); see :func:`surface_shape`."""
    xyz = np.asarray(xyz[:, :3], np.float64)
    xyz = xyz[np.isfinite(xyz).all(axis=1) & _in_box(xyz)]
    m = np.asarray(mask_fn(xyz), bool)
    road, vertical = surface_shape(xyz)
    return {"points": len(xyz), "flagged": float(m.mean()), "road": int(road.sum()),
            "road_recall": float(m[road].mean()) if road.any() else float("nan"),
            "vertical_flagged": float(m[vertical].mean()) if vertical.any() else float("nan")}


def speed_table(method: Callable, pairs: Iterable) -> list[dict]:
    """One row per category of moving labelled points (true object motion > 0.05 m/frame):
    points, median true speed (m/s at 10 Hz), median ratio |predicted| / |true| of the object
    motion and median cosine between the two. A ratio well below 1 with a cosine near 1 is a
    method that points the right way and under-predicts the speed."""
    from flowkit.eval.evaluation import compensate

    pred_all, true_all, names_all = [], [], []
    for pair in pairs:
        true = pair.compensated_gt()
        moving = pair.eval_mask() & (np.linalg.norm(true, axis=1) > MOVING_M_PER_FRAME)
        pred = compensate(method(pair.pc_t, pair.pc_t1, ego_motion=pair.ego_motion), pair.pc_t, pair.ego_motion)
        names = np.array(["BACKGROUND" if c < 0 else pair.class_names[c] for c in pair.classes[moving]], dtype=object)
        pred_all.append(pred[moving])
        true_all.append(true[moving])
        names_all.append(names)
    pred, true, names = np.concatenate(pred_all), np.concatenate(true_all), np.concatenate(names_all)
    rows = []
    for name in sorted(set(names)):
        m = names == name
        p, t = pred[m], true[m]
        sp, st = np.linalg.norm(p, axis=1), np.linalg.norm(t, axis=1)
        cos = (p * t).sum(axis=1) / np.maximum(sp * st, 1e-9)
        rows.append({"category": name, "points": int(m.sum()), "true_speed_mps": float(10 * np.median(st)),
                     "speed_ratio": float(np.median(sp / st)), "cosine": float(np.median(cos))})
    return rows


def check_method(build: Callable, raw: list[RawPair], labelled: list | None = None) -> dict:
    """Every real-data figure of one method: ``{"raw": {pair name: phantom_check(...)}, "pair_a": ...}``.

    ``build(ground_removed)`` returns the method's ``predict`` (``ground_removed=True`` for the
    labelled pair, whose ground is already removed, so no ground filter eats into its objects).
    ``raw``: pairs with their ego motion (:func:`with_ego_motion`). ``labelled``: the labelled
    pair's :class:`flowkit.eval.evaluation.Pair` list, or None; its entry holds the mean Dynamic
    Normalized EPE, the per-class figures and :func:`speed_table` by category.
    """
    from flowkit.eval.evaluation import evaluate

    method = build(False)
    out = {"raw": {p.name: phantom_check(method(p.pc_t, p.pc_t1, ego_motion=p.ego_motion), p) for p in raw},
           "pair_a": None}
    if labelled:
        method = build(True)
        rep = evaluate(method, labelled, name="real check")
        out["pair_a"] = {"mean_dynamic_norm_epe": rep.bucketed.mean_dynamic_norm_epe,
                         "per_class": {k: v[1] for k, v in rep.bucketed.per_class.items()},
                         "speeds": {r["category"]: r for r in speed_table(method, labelled)}}
    return out


VEHICLES = ("REGULAR_VEHICLE", "LARGE_VEHICLE")


def markdown(results: dict) -> str:
    """The tables of ``{method: check_method(...)}``: phantom motion per raw pair, Chamfer after
    warping, and the labelled pair's score and vehicle speed ratios (when it was checked)."""
    rows = list(results.items())
    if not rows:
        return ""
    names = list(rows[0][1]["raw"])
    L = ["Phantom motion: % of points in the 35 m box moving > 0.1 m/frame", "",
         "| method | " + " | ".join(names) + " |", "| --- |" + " ---: |" * len(names)]
    L += [f"| {m} | " + " | ".join(f"{100 * r['raw'][n]['moving_share']:.1f}" for n in names) + " |" for m, r in rows]
    L += ["", "Mean distance to pc_t1 after warping, m (ego motion alone in brackets)", "",
          "| method | " + " | ".join(names) + " |", "| --- |" + " ---: |" * len(names)]
    L += [f"| {m} | " + " | ".join(f"{r['raw'][n]['chamfer_m']:.3f} ({r['raw'][n]['chamfer_ego_m']:.3f})"
                                   for n in names) + " |" for m, r in rows]
    if all(r["pair_a"] is not None for _, r in rows):
        L += ["", "Labelled pair: mean Dynamic Normalized EPE and median speed ratio (cosine) of moving vehicles", "",
              "| method | mean Dyn. Norm. EPE | " + " | ".join(VEHICLES) + " |", "| --- | ---: |" + " ---: |" * len(VEHICLES)]
        for m, r in rows:
            a = r["pair_a"]
            cells = [f"{a['speeds'][v]['speed_ratio']:.2f} ({a['speeds'][v]['cosine']:.2f})" if v in a["speeds"] else "-"
                     for v in VEHICLES]
            L.append(f"| {m} | {a['mean_dynamic_norm_epe']:.3f} | " + " | ".join(cells) + " |")
    return "\n".join(L)
