"""AB3DMOT-style multi-object tracker: a filterpy Kalman filter per track.

State (10-D): x, y, z, yaw, l, w, h, vx, vy, vz, with a constant-velocity
model in units per frame; the 7-D measurement is the detected box. The noise
settings follow AB3DMOT (Weng et al., 2020): P = 10 I with a 1e4 velocity
block (a new track's velocity is unknown), Q = I with a 0.01 velocity block,
R = I. Detections are associated to predicted tracks by 3D GIoU (or centre
distance) with a per-label threshold, using the Hungarian method (or greedy).
A track is born from every unmatched detection, is reported once it has
``min_hits`` matches and is deleted after ``max_age`` frames without one.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from .boxes import CAR, CYCLIST, LARGE_VEHICLE, PEDESTRIAN, UNKNOWN, Boxes, wrap_angle

# AB3DMOT's GIoU thresholds: cars -0.2, pedestrians -0.4 (a pedestrian's box is
# small, so any detection noise drives its overlap down faster).
DEFAULT_GIOU = {PEDESTRIAN: -0.4, CYCLIST: -0.4, CAR: -0.2, LARGE_VEHICLE: -0.2, UNKNOWN: -0.4}
# Maximum centre distance (m) per frame for the distance metric: about the
# distance each class can travel in one 10 Hz frame plus detector noise.
DEFAULT_DISTANCE = {PEDESTRIAN: 1.0, CYCLIST: 1.5, CAR: 2.5, LARGE_VEHICLE: 2.5, UNKNOWN: 1.5}


@dataclass
class TrackerConfig:
    """Tracker options (all accepted as keywords by :class:`Tracker` and TrackFlow).

    metric: "distance" (BEV centre distance in metres, lower is better; the
    default, chosen on the sim val split with the geometric detector, whose
    partial-view boxes change shape from frame to frame; on SIM_VERSION 10
    the two metrics score about the same, see docs/trackflow.md) or
    "giou" (3D generalized IoU, higher is better; AB3DMOT's choice for
    learned detectors). thresholds: {label: value}
    overriding the defaults for that metric. A detection and a track match
    when their score passes the threshold of the detection's label.
    algorithm: "hungarian" or "greedy". match_labels: only match equal labels
    (off by default: size-based labels of one object can change between
    frames as its visible part changes). min_hits: matches a track needs before
    it is reported (the first ``min_hits`` frames of a stream report every
    track, as AB3DMOT does). max_age: frames a track survives without a match.
    """

    metric: str = "distance"
    thresholds: dict = field(default_factory=dict)
    algorithm: str = "hungarian"
    match_labels: bool = False
    min_hits: int = 1
    max_age: int = 2

    def __post_init__(self):
        if self.metric not in ("giou", "distance"):
            raise ValueError(f"metric must be 'giou' or 'distance', got {self.metric!r}")
        if self.algorithm not in ("hungarian", "greedy"):
            raise ValueError(f"algorithm must be 'hungarian' or 'greedy', got {self.algorithm!r}")
        if int(self.min_hits) < 1 or int(self.max_age) < 0:
            raise ValueError(f"min_hits must be >= 1 and max_age >= 0, got {self.min_hits}, {self.max_age}")
        if not isinstance(self.thresholds, dict):
            raise TypeError(f"thresholds must be a dict {{label: value}}, got {type(self.thresholds).__name__}")

    def threshold(self, label: int) -> float:
        default = DEFAULT_GIOU if self.metric == "giou" else DEFAULT_DISTANCE
        return float(self.thresholds.get(int(label), default.get(int(label), default[UNKNOWN])))


# --------------------------------------------------------------------- GIoU
def _clip(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: intersection of two convex CCW polygons (K, 2)."""
    out = subject
    for i in range(len(clip)):
        if len(out) == 0:
            break
        a, b = clip[i], clip[(i + 1) % len(clip)]
        e = b - a
        side = e[0] * (out[:, 1] - a[1]) - e[1] * (out[:, 0] - a[0])  # >= 0: inside (left of edge)
        # The next vertex of each vertex, by slicing (cheaper than np.roll on 4-8 rows).
        nxt = np.concatenate([out[1:], out[:1]])
        side_n = np.concatenate([side[1:], side[:1]])
        pts = []
        for p, q, sp, sq in zip(out, nxt, side, side_n):
            if sp >= 0:
                pts.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                pts.append(p + t * (q - p))
        out = np.array(pts).reshape(-1, 2)
    return out


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    # Shoelace formula; the wrap-around term is added explicitly instead of rolling the arrays.
    return 0.5 * abs(np.dot(x[:-1], y[1:]) - np.dot(y[:-1], x[1:]) + x[-1] * y[0] - y[-1] * x[0])


def _hull_area(pts: np.ndarray) -> float:
    """Area of the convex hull of a few 2D points (monotone chain)."""
    pts = pts[np.lexsort((pts[:, 1], pts[:, 0]))]

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def half(seq):
        h = []
        for p in seq:
            while len(h) >= 2 and cross(h[-2], h[-1], p) <= 0:
                h.pop()
            h.append(p)
        return h

    lower, upper = half(pts), half(pts[::-1])
    return _area(np.array(lower[:-1] + upper[:-1]))


def giou_matrix(a: Boxes, b: Boxes) -> np.ndarray:
    """(len(a), len(b)) 3D generalized IoU (in [-1, 1]).

    GIoU = IoU - (C - U) / C with C the volume of the smallest enclosing
    prism (convex hull of both footprints times the joint height span). Pairs
    farther apart than 1.5 x the sum of their bounding radii plus 0.5 m are
    set to -1 without the polygon work: that is a miss of the predicted
    position by more than a box length, which no threshold should accept
    even where GIoU (it only tends to -1 with distance) would.
    """
    out = np.full((len(a), len(b)), -1.0)
    if len(a) == 0 or len(b) == 0:
        return out
    ca, cb = a.bev_corners(), b.bev_corners()
    ra = 0.5 * np.hypot(a.size[:, 0], a.size[:, 1])
    rb = 0.5 * np.hypot(b.size[:, 0], b.size[:, 1])
    d = np.linalg.norm(a.center[:, None, :2] - b.center[None, :, :2], axis=2)
    near = d < 1.5 * (ra[:, None] + rb[None, :]) + 0.5
    za0, za1 = a.center[:, 2] - a.size[:, 2] / 2, a.center[:, 2] + a.size[:, 2] / 2
    zb0, zb1 = b.center[:, 2] - b.size[:, 2] / 2, b.center[:, 2] + b.size[:, 2] / 2
    # Footprints lie inside their bounding circles: farther apart than ra + rb they cannot
    # overlap, so the polygon clipping (the costly part) is skipped and only the hull is needed.
    overlap = d < ra[:, None] + rb[None, :]
    va, vb = a.volume, b.volume
    for i, j in zip(*np.nonzero(near)):
        inter_h = max(0.0, min(za1[i], zb1[j]) - max(za0[i], zb0[j]))
        inter = _area(_clip(ca[i], cb[j])) * inter_h if overlap[i, j] and inter_h > 0 else 0.0
        union = va[i] + vb[j] - inter
        hull = _hull_area(np.concatenate([ca[i], cb[j]])) * (max(za1[i], zb1[j]) - min(za0[i], zb0[j]))
        out[i, j] = inter / union - (hull - union) / hull
    return out


def distance_matrix(a: Boxes, b: Boxes) -> np.ndarray:
    """(len(a), len(b)) BEV centre distances in metres."""
    return np.linalg.norm(a.center[:, None, :2] - b.center[None, :, :2], axis=2)


def associate(tracks: Boxes, dets: Boxes, cfg: TrackerConfig):
    """Match predicted track boxes to detections.

    Returns ``(pairs, unmatched_tracks, unmatched_dets)``; ``pairs`` is a
    (K, 2) int array of (track index, detection index).
    """
    nt, nd = len(tracks), len(dets)
    if nt == 0 or nd == 0:
        return np.zeros((0, 2), np.int64), np.arange(nt), np.arange(nd)
    if cfg.metric == "giou":
        score = giou_matrix(tracks, dets)  # higher is better
    else:
        score = -distance_matrix(tracks, dets)
    thr = np.array([cfg.threshold(lbl) for lbl in dets.label])
    thr = thr if cfg.metric == "giou" else -thr
    ok = score >= thr[None, :]
    if cfg.match_labels:
        ok &= tracks.label[:, None] == dets.label[None, :]
    if cfg.algorithm == "hungarian":
        cost = np.where(ok, -score, 1e6)
        rows, cols = linear_sum_assignment(cost)
        keep = ok[rows, cols]
        pairs = np.stack([rows[keep], cols[keep]], axis=1)
    else:
        order = np.argsort(-np.where(ok, score, -np.inf), axis=None)
        used_t, used_d, pairs = set(), set(), []
        for flat in order:
            i, j = divmod(int(flat), nd)
            if not ok[i, j]:
                break
            if i not in used_t and j not in used_d:
                pairs.append((i, j))
                used_t.add(i)
                used_d.add(j)
        pairs = np.array(pairs, np.int64).reshape(-1, 2)
    return pairs, np.setdiff1d(np.arange(nt), pairs[:, 0]), np.setdiff1d(np.arange(nd), pairs[:, 1])


# -------------------------------------------------------------------- tracks
def _state_to_params(x: np.ndarray) -> np.ndarray:
    """Kalman state (x, y, z, yaw, l, w, h, ...) -> box params (x, y, z, l, w, h, yaw)."""
    return np.array([x[0], x[1], x[2], x[4], x[5], x[6], x[3]], dtype=np.float64)


def _params_to_z(p: np.ndarray) -> np.ndarray:
    return np.array([p[0], p[1], p[2], p[6], p[3], p[4], p[5]], dtype=np.float64)


class Track:
    """One Kalman-filtered object."""

    def __init__(self, track_id: int, params: np.ndarray, score: float, label: int):
        kf = KalmanFilter(dim_x=10, dim_z=7)
        kf.F = np.eye(10)
        kf.F[0, 7] = kf.F[1, 8] = kf.F[2, 9] = 1.0  # constant velocity, one frame per step
        kf.H = np.eye(7, 10)
        kf.P = np.eye(10) * 10.0
        kf.P[7:, 7:] *= 1000.0  # unknown initial velocity (1e4)
        kf.Q = np.eye(10)
        kf.Q[7:, 7:] *= 0.01
        kf.R = np.eye(7)
        kf.x[:7, 0] = _params_to_z(params)
        self.kf = kf
        self.id = int(track_id)
        self.score = float(score)
        self.label = int(label)
        self.hits = 1
        self.age = 1  # frames since birth
        self.time_since_update = 0

    def predict(self) -> None:
        self.kf.predict()
        self.kf.x[3, 0] = wrap_angle(self.kf.x[3, 0])
        self.age += 1
        self.time_since_update += 1

    def update(self, params: np.ndarray, score: float, label: int) -> None:
        z = _params_to_z(params)
        z[3] = _fix_orientation(self.kf.x[3, 0], z[3])
        self.kf.update(z)
        self.kf.x[3, 0] = wrap_angle(self.kf.x[3, 0])
        self.hits += 1
        self.time_since_update = 0
        self.score, self.label = float(score), int(label)

    @property
    def params(self) -> np.ndarray:
        return _state_to_params(self.kf.x[:, 0])

    @property
    def velocity(self) -> np.ndarray:
        return self.kf.x[7:, 0].copy()


def _fix_orientation(pred_yaw: float, det_yaw: float) -> float:
    """Bring a detected heading within 90 deg of the predicted one.

    Detectors (and every box fit from points) confuse front and back; a
    difference of 90-270 deg is a flip, so turn the detection by pi. What
    remains is expressed next to the prediction so the filter never sees a
    2 pi jump.
    """
    diff = wrap_angle(det_yaw - pred_yaw)
    if abs(diff) > np.pi / 2:
        diff = wrap_angle(diff + np.pi)
    return float(pred_yaw + diff)


class Tracker:
    """Online tracker. Feed :meth:`update` one frame of detections at a time.

    Boxes must be in one fixed (world) frame across calls for the constant
    velocity model to mean anything; TrackFlow does that conversion.
    """

    def __init__(self, config: TrackerConfig | None = None, **options):
        if config is not None and options:
            raise TypeError("pass either config or keyword options, not both")
        self.config = config if config is not None else TrackerConfig(**options)
        self.tracks: list[Track] = []
        self.frame_count = 0
        self._next_id = 0

    def reset(self) -> None:
        self.tracks, self.frame_count, self._next_id = [], 0, 0

    def update(self, detections: Boxes) -> Boxes:
        """Advance one frame; returns the reported tracks' boxes (with ids).

        Reported: tracks matched in this frame with ``hits >= min_hits`` (or
        any matched track during the first ``min_hits`` frames), and tracks
        that missed this frame but are still alive and were confirmed: their
        predicted box bridges the gap, with ``score`` set to 0.
        """
        if not isinstance(detections, Boxes):
            raise TypeError(f"detections must be a Boxes, got {type(detections).__name__}")
        cfg = self.config
        self.frame_count += 1
        for t in self.tracks:
            t.predict()
        predicted = Boxes.from_params(
            np.array([t.params for t in self.tracks]).reshape(-1, 7),
            label=np.array([t.label for t in self.tracks], np.int64),
        )
        pairs, _, free_dets = associate(predicted, detections, cfg)
        for ti, di in pairs:
            self.tracks[ti].update(detections.params[di], detections.score[di], detections.label[di])
        for di in free_dets:
            self.tracks.append(Track(self._next_id, detections.params[di], detections.score[di], detections.label[di]))
            self._next_id += 1
        self.tracks = [t for t in self.tracks if t.time_since_update <= cfg.max_age]
        return self.reported()

    def reported(self) -> Boxes:
        cfg = self.config
        rows, scores, labels, ids = [], [], [], []
        early = self.frame_count <= cfg.min_hits
        for t in self.tracks:
            confirmed = t.hits >= cfg.min_hits or early
            if not confirmed:
                continue
            if t.time_since_update > 0 and t.hits < 2:
                continue  # coasting needs a velocity, i.e. two matches
            rows.append(t.params)
            scores.append(t.score if t.time_since_update == 0 else 0.0)
            labels.append(t.label)
            ids.append(t.id)
        return Boxes.from_params(np.array(rows).reshape(-1, 7), scores, labels, ids)
