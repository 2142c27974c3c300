"""TrackFlow: detector + Kalman tracking -> rigid per-point scene flow.

Flow convention (the same as ``flowkit.Estimator.predict`` and the Argoverse 2
labels): ``pc_t + flow`` is where each point of ``pc_t`` is at t+1, in
``pc_t1``'s coordinates. ``ego_motion`` is the 4x4 rigid transform frame t+1
<- frame t; ``None`` means both clouds are already in one common frame.

How a single pair gets box motion: :meth:`TrackFlow.predict` runs a fresh
tracker over the two frames. Every detection at t starts a track; at t+1 the
tracks (predicted with zero velocity) are associated with the new detections
by the tracker's own metric and thresholds, and the Kalman update with
AB3DMOT's large initial velocity variance (1e4) puts the posterior on the
t+1 detection (within 0.01 %), so the pair motion is the matched detections'
relative pose. In a stream (:meth:`step`, :meth:`predict_sequence`) the same
filter carries velocity from earlier frames, which is what bridges missed
detections and rejects one-frame false positives (``min_hits``).
With the geometric detector the box motion is then refined by ICP of the
box's points onto the next cloud (``refine``), because a box fitted to a
partial view jumps when more of the object comes into view. A box's points
are the rest of its 3D cluster too (``cluster_members``), in both sweeps, and
the shift of their mean is one more start of that ICP.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from flowkit.runtime.geometry import as_points, as_rigid, finite_rows, invert_rigid, xyz32
from flowkit.runtime.ground import ground_mask
from flowkit.runtime.neighbours import PointTree
from flowkit.runtime.refine import clusters

from .boxes import CAR, CYCLIST, LARGE_VEHICLE, PEDESTRIAN, UNKNOWN, Boxes, wrap_angle
from .detection import GeometricDetector, as_boxes
from .learned import LearnedDetector
from .rigid import alignment_costs, box_motion, refine_motions, rigid_point_flow
from .tracking import Tracker, TrackerConfig

# Fastest plausible motion per label, m/frame at 10 Hz (pedestrians 4 m/s,
# cyclists 12 m/s, vehicles 30-40 m/s); faster box jumps are association
# errors. UNKNOWN allows 20 m/s: the visible rear of a car is UNKNOWN-sized.
MAX_SPEED = {PEDESTRIAN: 0.4, CYCLIST: 1.2, CAR: 4.0, LARGE_VEHICLE: 3.0, UNKNOWN: 2.0}
# The learned detector's boxes are smaller than the objects they find (its centres are off, and a
# large vehicle's box holds about a third of its points), so its points are gathered from farther out.
LEARNED_BOX_MARGIN = 1.0
# Cluster membership (``cluster_members``): non-ground points link within CLUSTER_RADIUS_M, and a
# cluster joins its box only when its extent along the box's length and width is at most the box's
# (grown by the margin) plus CLUSTER_SLACK_M, so a car parked against a hedge, or beside another
# car, does not take it along.
CLUSTER_RADIUS_M = 0.5
CLUSTER_SLACK_M = 1.5


@dataclass
class _Frame:
    xyz: np.ndarray          # (N, 3) float64, ego frame, NaN rows kept
    pose: np.ndarray         # world <- ego
    tracks: Boxes            # reported tracks, world frame
    _clusters: np.ndarray | None = None

    def clusters(self) -> np.ndarray:
        """:func:`cloud_clusters` of the frame, computed once (a stream's frame is in two pairs)."""
        if self._clusters is None:
            self._clusters = cloud_clusters(self.xyz)
        return self._clusters


class TrackFlow:
    """Scene flow from tracked boxes: detect, track, and move each box's points rigidly.

    Parameters
    ----------
    detector : callable, optional
        Any ``callable(points) -> Boxes``; None is the geometric detector.
    box_margin : float, optional
        Metres added to each box's length and width for the point-membership test. None: 0.2 (as
        Argoverse 2 grows its label boxes), and 1.0 for the learned detector, whose boxes hold
        only part of each object's points (docs/trackflow.md).
    refine : bool, optional
        ICP-refine each box motion on the box's points, choosing between the box motion and
        "static" by how well each aligns the points. None: on for the geometric detector, whose
        boxes follow the visible part of an object, and for the learned one, whose box centres
        are off by tens of centimetres, differently in each sweep (docs/trackflow.md); off for other detectors
        (with exact boxes ICP only adds the sampling noise of two sweeps).
    static_margin : float
        Metres of mean alignment gain a motion needs to beat "static" in the refinement.
    cluster_members : bool, optional
        A box's points are also the rest of the 3D cluster its points belong to (non-ground points
        linked within 0.5 m), when that cluster is not much larger than the box, in both sweeps;
        and with ``refine`` the ICP also starts from the shift of those points' mean between the
        sweeps. None: on for the geometric and the learned detector, whose boxes follow what the
        sensor sees of an object or sit off it; off for other detectors (docs/trackflow.md).
    static_speed : float
        Motions below this translation (m/frame) and below 1 degree of rotation are set to zero,
        which keeps detector jitter off static objects (0 disables).
    max_speed : dict, optional
        ``{label: m/frame}``: faster box motions are refused.
    max_yaw_rate, max_climb : float
        Box motions turning faster (rad/frame) are refused; the vertical part of a motion above
        ``max_climb`` (m/frame) is dropped.
    **tracker_options
        Fields of :class:`~flowkit.trackflow.tracking.TrackerConfig` (metric, thresholds,
        algorithm, match_labels, min_hits, max_age).

    After each ``predict``/``step``, ``last_info`` holds the boxes at t (ego frame of t, with
    track ids), their motions, the box index of each point and the time per stage.
    """

    # Refinement constants (m): a box motion below _small counts as "barely
    # moved"; if its points then already overlap the next sweep within
    # _settled on average, it is static. A motion must also cost less than
    # _ratio x the static cost to win.
    _small, _settled, _ratio = 0.05, 0.05, 0.8
    # A box is "steady" when its length and width change by at most
    # _steady_tol[0] x size + _steady_tol[1] while its centre moves more than
    # _steady_shift (m): jitter on static objects stays below that (sim val).
    _steady_tol, _steady_shift = (0.05, 0.1), 0.3
    _translate_only = frozenset({PEDESTRIAN})  # a 0.5 m object: the ICP yaw of its few points is noise

    def __init__(self, detector=None, *, box_margin: float | None = None, refine: bool | None = None,
                 cluster_members: bool | None = None, static_speed: float = 0.0, static_margin: float = 0.01,
                 max_speed: dict | None = None,
                 max_yaw_rate: float = 0.2, max_climb: float = 0.1, **tracker_options):
        if detector is None:
            detector = GeometricDetector()
        if refine is None:
            refine = isinstance(detector, (GeometricDetector, LearnedDetector))
        if box_margin is None:
            box_margin = LEARNED_BOX_MARGIN if isinstance(detector, LearnedDetector) else 0.2
        if cluster_members is None:
            cluster_members = isinstance(detector, (GeometricDetector, LearnedDetector))
        if not callable(detector):
            raise TypeError(f"detector must be callable as detector(points) -> Boxes, got {type(detector).__name__}")
        if box_margin < 0 or static_speed < 0:
            raise ValueError(f"box_margin and static_speed must be >= 0, got {box_margin}, {static_speed}")
        self.detector = detector
        self.box_margin = float(box_margin)
        self.refine = bool(refine)
        self.cluster_members = bool(cluster_members)
        self.static_margin = float(static_margin)
        self.max_speed = {**MAX_SPEED, **(max_speed or {})}
        self.max_yaw_rate = float(max_yaw_rate)
        self.max_climb = float(max_climb)
        self.static_speed = float(static_speed)
        self.tracker_config = TrackerConfig(**tracker_options)
        self.last_info: dict = {}
        self.reset()

    # ---------------------------------------------------------------- stream
    def reset(self) -> None:
        """Forget the stream (tracks, last frame, accumulated pose)."""
        self._tracker = Tracker(self.tracker_config)
        self._prev: _Frame | None = None

    def step(self, points, ego_motion=None, *, pose=None):
        """Feed the next frame of a stream; returns the flow of the previous frame.

        ``ego_motion``: 4x4, this frame <- previous frame. ``pose``: 4x4,
        world <- this frame (give one or the other; neither means all frames
        share one frame). Returns None for the first frame, else an (N_prev, 3)
        float32 flow in the convention of :meth:`predict`.
        """
        timings = {}
        t0 = time.perf_counter()
        pts = as_points(points, "points")
        if ego_motion is not None and pose is not None:
            raise ValueError("give ego_motion or pose, not both")
        xyz = pts[:, :3].astype(np.float64)
        # The runtime's rule for valid rows: x, y, z finite in float32 (the flow's type). Rows beyond
        # float32's range are NaN rows, here as in Estimator.predict.
        finite = finite_rows(xyz32(pts))
        if not finite.all():
            xyz[~finite] = np.nan
        if pose is not None:
            P = as_rigid(pose, "pose")
        elif self._prev is None:
            P = np.eye(4)
            if ego_motion is not None:
                as_rigid(ego_motion, "ego_motion")  # still validated
        else:
            E = np.eye(4) if ego_motion is None else as_rigid(ego_motion, "ego_motion")
            P = self._prev.pose @ invert_rigid(E)
        timings["validate"] = _ms(t0)

        t0 = time.perf_counter()
        sub = pts if finite.all() else pts[finite]
        dets = as_boxes(self.detector(sub) if len(sub) else Boxes.empty(), "detector output")
        timings["detect"] = _ms(t0)

        t0 = time.perf_counter()
        tracks = self._tracker.update(dets.transformed(P, "pose"))
        timings["track"] = _ms(t0)

        t0 = time.perf_counter()
        flow = None
        cur = _Frame(xyz, P, tracks)
        if self._prev is not None:
            flow, info = self._pair_flow(self._prev, cur)
            self.last_info = info
        timings["flow"] = _ms(t0)
        if flow is not None:
            self.last_info["timings_ms"] = timings
        self._prev = cur
        return flow

    def predict_sequence(self, clouds, *, ego_motions=None, poses=None, progress: bool = False):
        """Flows of a sequence: a list with one (N_i, 3) flow per cloud but the last.

        ``ego_motions``: one 4x4 per consecutive pair (frame i+1 <- frame i);
        ``poses``: one 4x4 world <- ego per cloud. The stream state is reset
        before and after.
        """
        clouds = list(clouds)
        if ego_motions is not None and poses is not None:
            raise ValueError("give ego_motions or poses, not both")
        if ego_motions is not None and len(ego_motions) != len(clouds) - 1:
            raise ValueError(f"ego_motions needs {len(clouds) - 1} transforms for {len(clouds)} clouds, got {len(ego_motions)}")
        if poses is not None and len(poses) != len(clouds):
            raise ValueError(f"poses needs one transform per cloud ({len(clouds)}), got {len(poses)}")
        it = range(len(clouds))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="trackflow", unit="frame")
        self.reset()
        out = []
        try:
            for i in it:
                if poses is not None:
                    f = self.step(clouds[i], pose=poses[i])
                else:
                    E = ego_motions[i - 1] if (ego_motions is not None and i > 0) else None
                    f = self.step(clouds[i], E)
                if f is not None:
                    out.append(f)
        finally:
            self.reset()
        return out

    # ------------------------------------------------------------------ pair
    def predict(self, pc_t, pc_t1, *, ego_motion=None) -> np.ndarray:
        """(len(pc_t), 3) float32 flow of ``pc_t``; NaN/inf rows give NaN rows.

        Inputs are (N, >=3) arrays (float16/32/64 or integer); extra columns
        are passed to the detector. Does not touch the stream state of
        :meth:`step`.
        """
        pc_t = as_points(pc_t, "pc_t")
        pc_t1 = as_points(pc_t1, "pc_t1")
        if ego_motion is not None:
            ego_motion = as_rigid(ego_motion, "ego_motion")
        saved = (self._tracker, self._prev)
        try:
            self.reset()
            t_first = time.perf_counter()
            self.step(pc_t)
            first_ms = _ms(t_first)
            flow = self.step(pc_t1, ego_motion)
            self.last_info["timings_ms"]["first_frame"] = first_ms
        finally:
            self._tracker, self._prev = saved
        return flow

    def __call__(self, pc_t, pc_t1, *, ego_motion=None) -> np.ndarray:
        return self.predict(pc_t, pc_t1, ego_motion=ego_motion)

    def _pair_flow(self, prev: _Frame, cur: _Frame):
        # Tracks present in both frames carry a motion; others are static.
        ids0 = {int(i): k for k, i in enumerate(prev.tracks.track_id)}
        k0, k1 = [], []
        for k, i in enumerate(cur.tracks.track_id):
            if int(i) in ids0:
                k0.append(ids0[int(i)])
                k1.append(k)
        b0, b1 = prev.tracks[np.array(k0, np.int64)], cur.tracks[np.array(k1, np.int64)]
        to_ego0 = invert_rigid(prev.pose)
        E = invert_rigid(cur.pose) @ prev.pose  # frame t+1 <- frame t
        boxes_t, boxes_t1 = b0.transformed(to_ego0), b1.transformed(to_ego0)
        M = self._plausible(boxes_t, boxes_t1, box_motion(boxes_t, boxes_t1)) if len(b0) else np.zeros((0, 4, 4))
        which = boxes_t.point_box_index(prev.xyz, margin=self.box_margin, margin_z=0.1)
        if self.cluster_members and len(b0):
            which = join_clusters(prev.clusters(), prev.xyz, which, boxes_t, self.box_margin)
        if self.refine and len(b0):
            M = self._refine(prev.xyz, which, cur, boxes_t, boxes_t1, M, E)
        if self.static_speed > 0 and len(M):
            ang = np.abs(np.arctan2(M[:, 1, 0], M[:, 0, 0]))
            shift = np.linalg.norm(M[:, :3, 3] - _rot_about_centres(M, boxes_t.center), axis=1)
            M[(shift < self.static_speed) & (ang < np.radians(1.0))] = np.eye(4)
        flow, which = rigid_point_flow(prev.xyz, boxes_t, M, ego_motion=E, which=which)
        return flow, {"boxes_t": boxes_t, "motions": M, "box_index": which}

    def _plausible(self, b0: Boxes, b1: Boxes, M: np.ndarray) -> np.ndarray:
        """Drop box motions no object of that label makes in one frame.

        A turn faster than ``max_yaw_rate`` is a re-fit of the heading (a
        near-square cluster swaps length and width), not a real turn: keep the
        centre's translation only. A centre jump above the label's
        ``max_speed`` is a wrong association or a merged cluster: static.
        """
        M = M.copy()
        dyaw = np.abs(wrap_angle(b1.yaw - b0.yaw))
        turn = dyaw > self.max_yaw_rate
        M[turn] = np.eye(4)
        M[turn, :3, 3] = b1.center[turn] - b0.center[turn]
        # Box heights follow what the sensor sees of an object; road vehicles
        # climb a few cm per frame at most, so a larger dz is fit noise.
        climb = np.abs(b1.center[:, 2] - b0.center[:, 2]) > self.max_climb
        M[climb, 2, 3] = 0.0
        M[np.linalg.norm(b1.center[:, :2] - b0.center[:, :2], axis=1) > self._speed_limit(b0.label)] = np.eye(4)
        return M

    def _speed_limit(self, labels) -> np.ndarray:
        """Each label's ``max_speed`` (m/frame); labels without one get UNKNOWN's."""
        return np.array([self.max_speed.get(int(lbl), self.max_speed[UNKNOWN]) for lbl in labels], dtype=np.float64)

    def _refine(self, xyz0, which0, frame1, boxes_t, boxes_t1, M, E):
        """ICP-refine each motion (all in the ego frame of t).

        Candidates per box: "static", the box motion, and ICP started from
        "static", from the box motion, from the motion of the box corner
        nearest to the sensor and (with ``cluster_members``) from the shift of
        the box's points between the sweeps. "Static" wins unless a moving candidate aligns
        the points clearly better: a jittering box on a parked car or a wall
        must not make it move.
        """
        finite1 = np.isfinite(frame1.xyz).all(axis=1)
        p1 = frame1.xyz[finite1]
        p1 = (p1 - E[:3, 3]) @ E[:3, :3]  # into the ego frame of t: E^-1 p
        grow = 2 * self.box_margin + 1.0
        dst = p1[Boxes.concatenate([boxes_t1, boxes_t]).enlarged(grow, grow, 0.2).inside_any(p1)]
        if len(dst) < 8:
            return M
        tree = PointTree(dst)
        # Each box's points at t (at most 120: plenty for a 4-DoF fit).
        rng = np.random.default_rng(0)
        order = np.argsort(which0, kind="stable")
        starts = np.searchsorted(which0[order], np.arange(len(boxes_t) + 1))
        picks = []
        for m in range(len(boxes_t)):
            idx = order[starts[m]:starts[m + 1]]
            picks.append(idx if len(idx) <= 120 else rng.choice(idx, 120, replace=False))
        seg = np.repeat(np.arange(len(boxes_t)), [len(p) for p in picks])
        src = xyz0[np.concatenate(picks)] if len(seg) else np.zeros((0, 3))
        n = len(boxes_t)
        eye = np.tile(np.eye(4), (n, 1, 1))
        static = alignment_costs(src, seg, tree, eye)
        small = np.abs(M[:, :3, 3] - _rot_about_centres(M, boxes_t.center)).max(axis=1) < self._small
        rotate = ~np.isin(boxes_t.label, list(self._translate_only))
        # Candidates: the box motion itself, and ICP from "static", from it and from the
        # nearest corner's motion. The nearest corner to the sensor is the same part of the object in
        # both sweeps even when the rest of the box grows as more comes into
        # view (a car driving away shows its rear first, then its side).
        anchor = np.tile(np.eye(4), (n, 1, 1))
        sensor1 = -E[:3, :3].T @ E[:3, 3]  # the t+1 sensor position in the frame of t
        anchor[:, :2, 3] = _nearest_corner(boxes_t1, sensor1[:2]) - _nearest_corner(boxes_t, np.zeros(2))
        anchor[:, 2, 3] = M[:, 2, 3]
        # ICP only where the answer is open: not for boxes that barely moved
        # and already overlap (most of them: static clutter), nor for boxes
        # with too few points to fit.
        settled = small & (static < self._settled)
        few = np.bincount(seg, minlength=n) < 8  # too few points to fit or to judge
        need = ~settled & ~few

        # Each box's fit and cost depend on its own points only, so both run on just the boxes whose
        # result can be used (a candidate's ``use``); the others keep the start, or cost inf.
        def subset(boxes):
            on = boxes[seg]
            return on, (np.cumsum(boxes) - 1)[seg[on]]

        def icp(start, use):
            R, ok = start.copy(), np.zeros(n, bool)
            run = need & use
            if run.any():
                on, sub = subset(run)
                # The translate-only objects (pedestrians) also move horizontally only, as the
                # runtime's search fits them (flowkit.runtime.refine, search_vertical).
                R[run], ok[run] = refine_motions(src[on], sub, tree, dst, start[run], rotate=rotate[run],
                                                 vertical=rotate[run])
            return R, ok

        def costs(R, use):
            cost = np.full(n, np.inf)
            if use.any():
                on, sub = subset(use)
                cost[use] = alignment_costs(src[on], sub, tree, R[use])
            return cost

        cands = [(M, ~small)]
        centre = boxes_t.center
        # Each start, the boxes it runs for, the motion its result may not stray far from, and whether
        # its result must keep to the label's speed limit.
        runs = [(eye, np.ones(n, bool), M, False), (M, ~small, M, False), (anchor, ~small, M, False)]
        if self.cluster_members:
            # From the shift of the box's cluster: with boxes whose centres are off by a different
            # amount in each sweep, the box motion can be wrong by more than ICP's reach.
            mean_shift, have = _cluster_shift(xyz0, which0, p1, frame1.clusters()[finite1], boxes_t1,
                                              self.box_margin, n)
            mean_shift[:, 2, 3] = M[:, 2, 3]
            # Unlike the box motion (held to the speed limits by _plausible), the shift was not.
            runs.append((mean_shift, have, mean_shift, True))
        for start, use, ref, capped in runs:
            R, ok = icp(start, use)
            # A result that moves the box centre far from where the box
            # motion (or its own start) takes it wandered onto another object.
            gap = np.einsum("nij,nj->ni", R[:, :3, :3] - ref[:, :3, :3], centre) + R[:, :3, 3] - ref[:, :3, 3]
            keep = use & ok & (np.linalg.norm(gap, axis=1) < 1.5)
            if capped:
                moved = np.einsum("nij,nj->ni", R[:, :3, :3], centre) + R[:, :3, 3] - centre
                keep &= np.linalg.norm(moved[:, :2], axis=1) <= self._speed_limit(boxes_t.label)
            cands.append((R, keep))
        best, best_cost = eye.copy(), static.copy()
        cand_costs = [costs(R, use) for R, use in cands]
        for (R, _), cost in zip(cands, cand_costs):
            better = cost < best_cost
            best[better], best_cost[better] = R[better], cost[better]
        # A motion must align the points clearly better than standing still
        # (by static_margin metres and by 20 %), or it is detector noise; a
        # box that barely moved and whose points already overlap is static.
        wins = (best_cost < static - self.static_margin) & (best_cost < self._ratio * static)
        wins &= ~settled
        out = np.where(wins[:, None, None], best, eye)
        # A box that keeps its size while it moves is a reliable fit. Along a
        # long flat side (a bus) ICP cannot see motion (the points slide on
        # the plane and match "static" as well), so there the box motion and
        # ICP started from it (or from the cluster's shift) are kept unless they align clearly worse.
        d0, d1 = boxes_t.size[:, :2], boxes_t1.size[:, :2]
        shift = np.linalg.norm(boxes_t1.center[:, :2] - boxes_t.center[:, :2], axis=1)
        steady = (np.abs(d1 - d0) <= self._steady_tol[0] * d0 + self._steady_tol[1]).all(axis=1)
        steady &= shift > self._steady_shift
        if steady.any():
            own, own_cost = M.copy(), cand_costs[0].copy()
            # ICP started from the box motion (cands[2]), and from the cluster's shift (cands[4]).
            for k in [2] + ([4] if len(cands) > 4 else []):
                R, cost = cands[k][0], cand_costs[k]
                better = cost < own_cost
                own[better], own_cost[better] = R[better], cost[better]
            keep = steady & (own_cost <= static + self.static_margin)
            out[keep] = own[keep]
        out[few] = M[few]  # too few points to judge: keep the box motion
        return out


def cloud_clusters(xyz: np.ndarray) -> np.ndarray:
    """Cluster label per row of ``xyz`` (-1 for non-finite and ground rows): the non-ground points
    (:func:`flowkit.runtime.ground.ground_mask`) clustered as the runtime's refinement clusters them
    (:func:`flowkit.runtime.refine.clusters` at :data:`CLUSTER_RADIUS_M`)."""
    out = np.full(len(xyz), -1, np.int64)
    keep = finite_rows(xyz)
    keep[keep] = ~ground_mask(xyz[keep])
    if keep.any():
        out[keep] = clusters(np.asarray(xyz, np.float64)[keep], CLUSTER_RADIUS_M)
    return out


def join_clusters(labels: np.ndarray, xyz: np.ndarray, which: np.ndarray, boxes: Boxes,
                  margin: float = 0.0) -> np.ndarray:
    """``which`` (the box index of each row of ``xyz``, -1 for none) with whole clusters joined to
    their boxes; ``labels`` is :func:`cloud_clusters` of ``xyz``.

    A cluster that holds points of some box joins the box that holds most of them, every one of its
    points outside a box included, unless its extent along the box's length or width exceeds the
    box's (grown by ``margin``) by more than :data:`CLUSTER_SLACK_M`. Why: a
    learned box sits off its object by tens of centimetres and is often shorter than it, and a
    geometric box follows the part of an object it was fitted to; the points a box misses would keep
    the ego motion alone while the rest of the object moves.
    """
    out = np.asarray(which, np.int64).copy()
    if len(boxes) == 0:
        return out
    # The clusters that hold a box's points, and for each the box holding most of them.
    voter = (labels >= 0) & (out >= 0)
    if not voter.any():
        return out
    nb = len(boxes)
    pair, count = np.unique(labels[voter] * nb + out[voter], return_counts=True)
    lab, box = np.divmod(pair, nb)
    best = np.lexsort((-count, lab))  # per cluster, the most points first (the lowest box on ties)
    first = np.r_[True, lab[best][1:] != lab[best][:-1]]
    voted, major = lab[best][first], box[best][first]
    # Their extents along the axes of the box each would join (a turned object's x, y bounds grow).
    rows = np.flatnonzero(np.isin(labels, voted))
    order = np.argsort(labels[rows], kind="stable")
    rows = rows[order]
    starts = np.flatnonzero(np.r_[True, np.diff(labels[rows]) != 0])
    sizes = np.diff(np.r_[starts, len(rows)])
    yaw = np.repeat(boxes.yaw[major], sizes)  # voted is sorted as labels[rows] are
    p = np.asarray(xyz, np.float64)[rows, :2]
    u = p[:, 0] * np.cos(yaw) + p[:, 1] * np.sin(yaw)
    v = p[:, 1] * np.cos(yaw) - p[:, 0] * np.sin(yaw)
    length = np.maximum.reduceat(u, starts) - np.minimum.reduceat(u, starts)
    width = np.maximum.reduceat(v, starts) - np.minimum.reduceat(v, starts)
    # Each side at most CLUSTER_SLACK_M longer than the box grown by the margin: two cars side by
    # side, bridged by a few road points, are twice as wide as either box.
    joins = ((length <= boxes.size[major, 0] + margin + CLUSTER_SLACK_M)
             & (width <= boxes.size[major, 1] + margin + CLUSTER_SLACK_M))
    target = np.repeat(np.where(joins, major, -1), sizes)
    take = (out[rows] < 0) & (target >= 0)
    out[rows[take]] = target[take]
    return out


def _cluster_shift(xyz0, which0, p1, labels1, boxes_t1, margin, n):
    """``(M, have)``: per box, the translation from the mean of its points at t to the mean of its
    points at t+1 (``p1`` in the frame of t, joined to ``boxes_t1`` by :func:`join_clusters` with
    their cluster labels ``labels1``), and whether both hold at least 8 points."""
    which1 = boxes_t1.point_box_index(p1, margin=margin, margin_z=0.1)
    which1 = join_clusters(labels1, p1, which1, boxes_t1, margin)
    means, counts = [], []
    for xyz, which in ((xyz0, which0), (p1, which1)):
        on = which >= 0
        c = np.bincount(which[on], minlength=n)
        means.append(np.stack([np.bincount(which[on], xyz[on, k], minlength=n) for k in range(3)], axis=1)
                     / np.maximum(c, 1)[:, None])
        counts.append(c)
    M = np.tile(np.eye(4), (n, 1, 1))
    M[:, :3, 3] = means[1] - means[0]
    return M, (counts[0] >= 8) & (counts[1] >= 8)


def _nearest_corner(boxes: Boxes, origin: np.ndarray) -> np.ndarray:
    """(M, 2) BEV corner of each box nearest to ``origin``."""
    c = boxes.bev_corners()
    k = np.argmin(((c - origin) ** 2).sum(axis=2), axis=1)
    return c[np.arange(len(c)), k]


def _rot_about_centres(M: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Translation part that is only the rotation about each box centre."""
    return centres - np.einsum("mij,mj->mi", M[:, :3, :3], centres)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0
