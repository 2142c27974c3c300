"""A learned BEV detector for TrackFlow: the pre- and post-processing around its ONNX network.

The network (trained by ``flowkit.train.detector``) is CenterPoint-style: it reads a bird's-eye
raster of the non-ground points and writes, per output cell, one heat map per class and the box
of an object centred there. Both sides of it are plain numpy, here, shared by training and
inference:

- :func:`bev_input`: ground removal and heights above the ground
  (:func:`flowkit.runtime.ground.ground_height`), then per raster cell: occupancy, log point
  count, and the highest, mean and lowest height above the ground. Heights above the ground,
  not raw z, so the sensor's mounting height does not matter (the simulator's and a car's
  lidar differ by a metre);
- :func:`decode`: peaks of the heat maps (the graph already keeps only local maxima) above
  ``min_score``, each with its regressed offset, height above the ground, size and heading, less
  the weaker of two peaks of a class closer than ``NMS_RADIUS_M`` (:func:`circle_nms`).

:class:`LearnedDetector` runs the ONNX file through :class:`OnnxDetector`. The file's metadata
(``flowkit_detector``, JSON) holds the :class:`BevConfig` it was trained with.
"""
from __future__ import annotations

import json
import threading
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from flowkit.runtime.geometry import finite_rows
from flowkit.runtime.ground import ground_height, mask_from_height
from flowkit.trackflow.boxes import CAR, CYCLIST, LARGE_VEHICLE, PEDESTRIAN, Boxes

CLASSES = (CAR, LARGE_VEHICLE, PEDESTRIAN, CYCLIST)  # heat-map channel -> TrackFlow label
NUM_FEATURES = 5
# Regression channels per output cell: offset x, y within the cell (cells), box centre height
# above the ground (m), log length, width, height (m), sin and cos of twice the heading. Twice:
# one sweep does not tell a box's front from its back, so the heading is known up to 180 degrees,
# and sin/cos of the angle itself would average to nothing between the two.
NUM_REGRESSION = 8
METADATA_KEY = "flowkit_detector"
# Circle suppression (CenterPoint's): a peak closer than this (m) to a stronger one of its class is
# the same object seen twice; the graph's 3 x 3 maximum only removes neighbouring cells.
NMS_RADIUS_M = {CAR: 2.0, LARGE_VEHICLE: 3.0, PEDESTRIAN: 0.4, CYCLIST: 0.8}


@dataclass(frozen=True)
class BevConfig:
    """The raster: a square of ``2 * half_range_m`` around the sensor, ``cell_m`` input cells,
    output cells ``stride`` times larger."""

    half_range_m: float = 51.2
    cell_m: float = 0.4
    stride: int = 2
    max_height_m: float = 4.0   # points higher above the ground are left out (canopies, signs)

    @property
    def size(self) -> int:
        return int(round(2 * self.half_range_m / self.cell_m))

    @property
    def out_cell_m(self) -> float:
        return self.cell_m * self.stride

    @property
    def out_size(self) -> int:
        return self.size // self.stride

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "BevConfig":
        return cls(**json.loads(text))


def heights_above_ground(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(height, ground, is_ground)`` per point: height above the ground, the ground height under
    it, and the ground filter's mask (:func:`flowkit.runtime.ground.ground_mask`).

    Where the ground filter found no ground under a point, the median ground height of the cloud
    stands in (the 5th percentile of z when it found none at all)."""
    ground, own = ground_height(xyz)
    is_ground = mask_from_height(xyz[:, 2], ground, own)
    known = np.isfinite(ground)
    if known.any():
        fallback = float(np.median(ground[known]))
    else:
        fallback = float(np.percentile(xyz[:, 2], 5)) if len(xyz) else 0.0
    ground = np.where(known, ground, fallback)
    return xyz[:, 2] - ground, ground, is_ground


def bev_input(points, cfg: BevConfig = BevConfig()) -> tuple[np.ndarray, np.ndarray]:
    """``(features (1, 5, S, S) float32, ground map (S/stride, S/stride) float64)`` of a cloud.

    The ground map is the mean ground height under the points of each output cell (the cloud's
    median ground height where a cell has none); :func:`decode` adds it to the regressed heights.
    """
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    xyz = xyz[finite_rows(xyz)]
    s, so = cfg.size, cfg.out_size
    feats = np.zeros((NUM_FEATURES, s * s), np.float32)
    ground_map = np.zeros(so * so)
    if len(xyz) == 0:
        return feats.reshape(1, NUM_FEATURES, s, s), ground_map.reshape(so, so)
    height, ground, is_ground = heights_above_ground(xyz)
    ij = np.floor((xyz[:, :2] + cfg.half_range_m) / cfg.cell_m).astype(np.int64)
    inside = (ij >= 0).all(axis=1) & (ij < s).all(axis=1)
    # The ground map from every point inside (ground points included: they are the ground).
    oi = ij[inside] // cfg.stride
    ocell = oi[:, 0] * so + oi[:, 1]
    n = np.bincount(ocell, minlength=so * so)
    ground_map = np.bincount(ocell, weights=ground[inside], minlength=so * so)
    fallback = float(np.median(ground))
    ground_map = np.where(n > 0, ground_map / np.maximum(n, 1), fallback)
    keep = inside & ~is_ground & (height > 0.0) & (height <= cfg.max_height_m)
    if keep.any():
        cell = ij[keep, 0] * s + ij[keep, 1]
        h = height[keep]
        count = np.bincount(cell, minlength=s * s)
        feats[0] = count > 0
        feats[1] = np.log1p(count) / 3.0
        hmax = np.zeros(s * s)
        np.maximum.at(hmax, cell, h)
        hmin = np.full(s * s, np.inf)
        np.minimum.at(hmin, cell, h)
        feats[2] = hmax / cfg.max_height_m
        feats[3] = np.bincount(cell, weights=h, minlength=s * s) / np.maximum(count, 1) / cfg.max_height_m
        feats[4] = np.where(count > 0, hmin, 0.0) / cfg.max_height_m
    return feats.reshape(1, NUM_FEATURES, s, s), ground_map.reshape(so, so)


def decode(heat: np.ndarray, reg: np.ndarray, ground_map: np.ndarray, cfg: BevConfig = BevConfig(), *,
           min_score: float = 0.1, max_boxes: int = 300) -> Boxes:
    """Boxes from the network's outputs for one cloud: ``heat`` (C, S', S') scores that are zero
    except at local maxima, ``reg`` (8, S', S')."""
    c, rows, cols = np.nonzero(heat >= min_score)
    score = heat[c, rows, cols]
    if len(score) > max_boxes:
        top = np.argsort(-score)[:max_boxes]
        c, rows, cols, score = c[top], rows[top], cols[top], score[top]
    r = reg[:, rows, cols]
    cell = cfg.out_cell_m
    x = (rows + r[0]) * cell - cfg.half_range_m
    y = (cols + r[1]) * cell - cfg.half_range_m
    z = ground_map[rows, cols] + r[2]
    size = np.exp(np.clip(r[3:6], -3.0, 3.5))
    yaw = 0.5 * np.arctan2(r[6], r[7])
    params = np.column_stack([x, y, z, size.T, yaw])
    label = np.asarray(CLASSES, np.int64)[c]
    keep = circle_nms(params[:, :2], score, label)
    return Boxes.from_params(params[keep].reshape(-1, 7), score[keep].astype(np.float32), label[keep])


def circle_nms(xy: np.ndarray, score: np.ndarray, label: np.ndarray) -> np.ndarray:
    """Rows to keep: greedily by falling score, each dropping the weaker peaks of its class within
    ``NMS_RADIUS_M``."""
    keep = np.zeros(len(score), bool)
    for lab, radius in NMS_RADIUS_M.items():
        rows = np.flatnonzero(label == lab)
        rows = rows[np.argsort(-score[rows], kind="stable")]
        alive = np.ones(len(rows), bool)
        for k in range(len(rows)):
            if not alive[k]:
                continue
            keep[rows[k]] = True
            alive[k + 1:] &= np.linalg.norm(xy[rows[k + 1:]] - xy[rows[k]], axis=1) >= radius
    return keep


def shipped_detector() -> Path:
    """The shipped detector, ``models/detector.onnx``: the checkout's, else the installed package's."""
    from flowkit.runtime.paths import CHECKOUT_MODEL, PACKAGED_MODEL

    if CHECKOUT_MODEL is not None and CHECKOUT_MODEL.with_name("detector.onnx").exists():
        return CHECKOUT_MODEL.with_name("detector.onnx")
    return PACKAGED_MODEL.with_name("detector.onnx")


class LearnedDetector:
    """TrackFlow's learned detector: ``LearnedDetector()(points) -> Boxes``.

    ``path``: an ONNX file made by ``flowkit.train.detector`` (None: :func:`shipped_detector`,
    whose card is models/detector.md). ``min_score`` drops weak boxes (TrackFlow prefers
    recall); ``num_threads`` as for :class:`flowkit.Estimator`.
    """

    def __init__(self, path=None, *, min_score: float = 0.2, num_threads: int | None = None):
        path = shipped_detector() if path is None else path
        from flowkit.runtime.session import custom_metadata
        from flowkit.trackflow.detection import OnnxDetector

        self._local = threading.local()  # the ground map passes from pre- to post-processing per thread
        self.onnx = OnnxDetector(path, self._pre, self._post, min_score=min_score, num_threads=num_threads)
        meta = custom_metadata(self.onnx.session)
        if METADATA_KEY not in meta:
            raise ValueError(f"{path} is not a flowkit learned detector (no {METADATA_KEY!r} metadata)")
        self.config = BevConfig.from_json(meta[METADATA_KEY])
        self.min_score = float(min_score)

    def _pre(self, points):
        feats, self._local.ground = bev_input(points, self.config)
        return feats

    def _post(self, outputs, points):
        heat, reg = outputs[0][0], outputs[1][0]
        return decode(heat, reg, self._local.ground, self.config, min_score=self.min_score)

    def __call__(self, points) -> Boxes:
        return self.onnx(points)
