"""Oriented 3D boxes as one compact array type.

Convention (the Argoverse 2 one): a box is centred at (x, y, z), has length
``l`` along its heading, width ``w`` across it and height ``h``; ``yaw`` is the
heading angle about +z, measured from the frame's +x axis. Boxes only rotate
about z (ground vehicles, people), which is what every driving detector emits.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowkit.eval.metrics import AV2_META_CLASSES
from flowkit.runtime.geometry import as_points, as_rigid, describe, finite_rows

# Size-based labels shared by the geometric detector, the tracker's per-label
# thresholds and the evaluation. ``label_of_class_name`` maps dataset classes.
PEDESTRIAN, CYCLIST, CAR, LARGE_VEHICLE, UNKNOWN = range(5)
LABEL_NAMES = ("PEDESTRIAN", "CYCLIST", "CAR", "LARGE_VEHICLE", "UNKNOWN")

# AV2 categories by meta-class (the evaluation's table), mapped to TrackFlow labels.
_LABEL_OF_META = {"CAR": CAR, "OTHER_VEHICLES": LARGE_VEHICLE, "PEDESTRIAN": PEDESTRIAN, "WHEELED_VRU": CYCLIST}
_AV2_LABELS = {name: label for meta, label in _LABEL_OF_META.items() for name in AV2_META_CLASSES[meta]}

# Larger boxes are not objects but broken input; the point lookup's cell grid would not fit in memory.
MAX_BOX_SIZE_M = 1000.0


def check_box_params(params: np.ndarray, name: str) -> None:
    """ValueError unless every box is finite with 0 < l, w, h <= :data:`MAX_BOX_SIZE_M`."""
    if not np.isfinite(params).all():
        raise ValueError(f"{name} contains NaN or inf")
    if (params[:, 3:6] <= 0).any():
        raise ValueError(f"{name} has non-positive l, w or h")
    if (params[:, 3:6] > MAX_BOX_SIZE_M).any():
        raise ValueError(f"{name} has a box with l, w or h above {MAX_BOX_SIZE_M:g} m "
                         f"(largest {params[:, 3:6].max():.3g} m)")


def label_of_class_name(name: str) -> int:
    """TrackFlow label for an Argoverse 2 category name (UNKNOWN otherwise)."""
    return _AV2_LABELS.get(str(name).upper(), UNKNOWN)


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Boxes:
    """M oriented boxes.

    ``params`` (M, 7) float64 holds x, y, z, l, w, h, yaw; ``score`` (M,)
    float32 the detector confidence; ``label`` (M,) int64 a label index (see
    ``LABEL_NAMES``); ``track_id`` (M,) int64, -1 where the box is not tracked.
    Build boxes with :meth:`from_array` or :meth:`from_params`; the constructor
    checks that the fields agree.
    """

    params: np.ndarray
    score: np.ndarray
    label: np.ndarray
    track_id: np.ndarray

    def __post_init__(self):
        p = self.params
        if not isinstance(p, np.ndarray) or p.ndim != 2 or p.shape[1] != 7:
            raise ValueError(f"Boxes.params must be (M, 7) x,y,z,l,w,h,yaw, got {describe(p)}")
        m = len(p)
        for name in ("score", "label", "track_id"):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.shape != (m,):
                raise ValueError(f"Boxes.{name} must have shape ({m},), got {describe(a)}")

    # ------------------------------------------------------------------ build
    @classmethod
    def empty(cls) -> "Boxes":
        return cls.from_params(np.zeros((0, 7)))

    @classmethod
    def from_params(cls, params, score=None, label=None, track_id=None) -> "Boxes":
        params = np.asarray(params, dtype=np.float64).reshape(-1, 7)
        m = len(params)
        score = np.ones(m, np.float32) if score is None else np.asarray(score, np.float32).reshape(m)
        label = np.full(m, UNKNOWN, np.int64) if label is None else np.asarray(label, np.int64).reshape(m)
        track_id = np.full(m, -1, np.int64) if track_id is None else np.asarray(track_id, np.int64).reshape(m)
        params = params.copy()
        params[:, 6] = wrap_angle(params[:, 6])
        return cls(params, score, label, track_id)

    @classmethod
    def from_array(cls, boxes, name: str = "boxes", layout: str = "xyzlwhyaw,score,label,track") -> "Boxes":
        """Boxes from an (M, 7..10) array.

        Columns beyond the first seven follow ``layout``: the default reads
        score, label and track id (any trailing subset may be missing). Use
        ``layout="xyzlwhyaw,label,track"`` for arrays without a score, such as
        the sim world's ``Frame.boxes`` (see :meth:`from_sim`).
        """
        arr = np.asarray(boxes)
        if arr.size == 0 and arr.ndim <= 2:
            return cls.empty()
        if arr.dtype.kind not in "fiu":
            raise TypeError(f"{name} must be numeric, got {describe(arr)}")
        extra = layout.split(",")[1:]
        if arr.ndim != 2 or not (7 <= arr.shape[1] <= 7 + len(extra)):
            raise ValueError(f"{name} must have shape (M, 7..{7 + len(extra)}) for layout {layout!r}, got {describe(arr)}")
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} contains NaN or inf")
        check_box_params(arr[:, :7].astype(np.float64), name)
        cols = {key: arr[:, 7 + i] for i, key in enumerate(extra) if 7 + i < arr.shape[1]}
        return cls.from_params(arr[:, :7], cols.get("score"), cols.get("label"), cols.get("track"))

    @classmethod
    def from_sim(cls, boxes, class_names=None) -> "Boxes":
        """Boxes from ``Frame.boxes`` (M, 9): x,y,z,l,w,h,yaw,class_index,track_id.

        With ``class_names`` the class index is mapped to TrackFlow labels.
        """
        b = cls.from_array(boxes, "boxes", layout="xyzlwhyaw,label,track")
        if class_names is not None and len(b):
            names = np.asarray(class_names)
            label = np.array([label_of_class_name(names[int(c)]) for c in b.label], np.int64)
            b = cls(b.params, b.score, label, b.track_id)
        return b

    def to_array(self) -> np.ndarray:
        """(M, 10) float64: x, y, z, l, w, h, yaw, score, label, track id."""
        return np.concatenate(
            [self.params, self.score[:, None], self.label[:, None], self.track_id[:, None]], axis=1
        ).astype(np.float64)

    # ----------------------------------------------------------- conveniences
    def __len__(self) -> int:
        return len(self.params)

    def __getitem__(self, idx) -> "Boxes":
        idx = np.atleast_1d(np.arange(len(self))[idx])
        return Boxes(self.params[idx], self.score[idx], self.label[idx], self.track_id[idx])

    def __repr__(self) -> str:
        return f"Boxes(M={len(self)})"

    @staticmethod
    def concatenate(items) -> "Boxes":
        items = [b for b in items if len(b)]
        if not items:
            return Boxes.empty()
        return Boxes(*(np.concatenate([getattr(b, f) for b in items]) for f in ("params", "score", "label", "track_id")))

    @property
    def center(self) -> np.ndarray:
        return self.params[:, :3]

    @property
    def size(self) -> np.ndarray:
        return self.params[:, 3:6]

    @property
    def yaw(self) -> np.ndarray:
        return self.params[:, 6]

    @property
    def volume(self) -> np.ndarray:
        return self.size.prod(axis=1)

    def replace(self, **fields) -> "Boxes":
        d = {f: getattr(self, f) for f in ("params", "score", "label", "track_id")}
        d.update(fields)
        return Boxes(**d)

    def enlarged(self, dl: float = 0.0, dw: float = 0.0, dh: float = 0.0) -> "Boxes":
        """Boxes grown by ``dl``/``dw``/``dh`` metres in total length/width/height."""
        p = self.params.copy()
        p[:, 3:6] += [dl, dw, dh]
        return self.replace(params=p)

    # --------------------------------------------------------------- geometry
    def poses(self) -> np.ndarray:
        """(M, 4, 4) transforms frame <- box (box origin at its centre)."""
        m = len(self)
        T = np.zeros((m, 4, 4))
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
        T[:, 2, 2] = T[:, 3, 3] = 1.0
        T[:, :3, 3] = self.center
        return T

    def corners(self) -> np.ndarray:
        """(M, 8, 3) corners: 0-3 the bottom face counter-clockwise from the
        front-left corner (seen from above), 4-7 the top face in the same order."""
        sx = np.array([1, -1, -1, 1, 1, -1, -1, 1], float) * 0.5
        sy = np.array([1, 1, -1, -1, 1, 1, -1, -1], float) * 0.5
        sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1], float) * 0.5
        local = np.stack([sx[None] * self.size[:, :1], sy[None] * self.size[:, 1:2], sz[None] * self.size[:, 2:3]], -1)
        P = self.poses()
        return np.einsum("mij,mkj->mki", P[:, :3, :3], local) + self.center[:, None, :]

    def bev_corners(self) -> np.ndarray:
        """(M, 4, 2) BEV footprint, counter-clockwise."""
        return self.corners()[:, :4, :2]

    def transformed(self, T, name: str = "T") -> "Boxes":
        """The same boxes expressed in another frame; ``T`` is new <- current.

        Exact for transforms about z; with roll or pitch the boxes are kept
        upright (a small approximation for vehicle poses)."""
        T = as_rigid(T, name)
        p = self.params.copy()
        p[:, :3] = self.center @ T[:3, :3].T + T[:3, 3]
        # Boxes stay upright: a transform with some roll/pitch (real vehicle
        # poses) turns the heading vector, whose BEV angle is the new yaw.
        heading = np.stack([np.cos(p[:, 6]), np.sin(p[:, 6]), np.zeros(len(p))], 1) @ T[:3, :3].T
        p[:, 6] = np.arctan2(heading[:, 1], heading[:, 0])
        return self.replace(params=p)

    def point_box_index(self, points, *, margin: float = 0.0, margin_z: float = 0.0,
                        name: str = "points") -> np.ndarray:
        """For each point, the index of a box containing it, or -1.

        ``margin`` grows every box by that many metres in total length and
        width for the test, as the Argoverse 2 flow labels do; ``margin_z``
        does the same for the height. Where boxes overlap, the box whose
        centre is nearest in BEV wins. Non-finite points are in no box.
        Cost: O(N + point-box candidate pairs), no tree: a 1 m BEV grid pairs
        each point with the boxes whose bounding rectangle covers its cell,
        and only those pairs get the exact test.
        """
        xyz = as_points(points, name)[:, :3].astype(np.float64, copy=False)
        out = np.full(len(xyz), -1, np.int64)
        found = self._inside_pairs(xyz, margin, margin_z)
        if found is None:
            return out
        rows, pt, bx, rel = found
        d2 = rel[:, 0] ** 2 + rel[:, 1] ** 2
        pick = np.lexsort((d2, pt))  # by point, nearest centre first
        pt, bx = pt[pick], bx[pick]
        nearest = np.ones(len(pt), bool)  # the first pair of each point holds its nearest box
        nearest[1:] = pt[1:] != pt[:-1]
        out[rows[pt[nearest]]] = bx[nearest]
        return out

    def inside_any(self, points, *, margin: float = 0.0, margin_z: float = 0.0, name: str = "points") -> np.ndarray:
        """(N,) bool: the point lies in at least one box (grown as in :meth:`point_box_index`)."""
        xyz = as_points(points, name)[:, :3].astype(np.float64, copy=False)
        out = np.zeros(len(xyz), bool)
        found = self._inside_pairs(xyz, margin, margin_z)
        if found is not None:
            rows, pt = found[:2]
            out[rows[pt]] = True
        return out

    def _inside_pairs(self, xyz, margin, margin_z):
        """The (point, box) pairs with the point inside the grown box: ``(rows, pt, bx, rel)``, where
        ``rows[pt]`` is the point's row, ``bx`` the box and ``rel`` the point minus the box centre;
        pairs are ordered by point. None when there are none."""
        n = len(xyz)
        if n == 0 or len(self) == 0:
            return None
        cell = 1.0
        check_box_params(self.params, "boxes")
        rows = np.flatnonzero(finite_rows(xyz))
        half = (self.size + [margin, margin, margin_z]) * 0.5
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        ext = np.stack([np.abs(c) * half[:, 0] + np.abs(s) * half[:, 1],
                        np.abs(s) * half[:, 0] + np.abs(c) * half[:, 1]], axis=1)  # BEV half-extent, axis-aligned
        lo = np.floor((self.center[:, :2] - ext) / cell).astype(np.int64)
        hi = np.floor((self.center[:, :2] + ext) / cell).astype(np.int64)
        # Rows whose cell floor(v) lies in the boxes' span of cells, tested before the integer cast
        # (a finite 3e38 has no int64 cell): floor(v) >= lo is v >= lo, floor(v) <= hi is v < hi + 1.
        # Per column: a reduction over 2-element rows is slow.
        vx, vy = xyz[rows, 0] / cell, xyz[rows, 1] / cell
        base, top = lo.min(axis=0), hi.max(axis=0) + 1
        keep = np.flatnonzero((vx >= base[0]) & (vx < top[0]) & (vy >= base[1]) & (vy < top[1]))
        if len(keep) == 0:
            return None
        rows = rows[keep]
        width = int(hi[:, 1].max() - base[1] + 1)
        pkey = (np.floor(vx[keep]).astype(np.int64) - base[0]) * width + (np.floor(vy[keep]).astype(np.int64) - base[1])
        # (cell key, box) pairs covering every box's rectangle of cells, sorted by key; where a
        # point's cell's pairs start is one lookup in a table of every cell when the grid is small.
        nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
        box_of = np.repeat(np.arange(len(self)), nx * ny)
        k = np.arange(len(box_of)) - np.repeat(np.cumsum(nx * ny) - nx * ny, nx * ny)
        gx = lo[box_of, 0] + k // ny[box_of] - base[0]
        gy = lo[box_of, 1] + k % ny[box_of] - base[1]
        keys = gx * width + gy
        order = np.argsort(keys, kind="stable")
        keys, box_of = keys[order], box_of[order]
        cells = int(top[0] - base[0]) * width
        if 0 < cells <= 4 * len(rows) + 4096:  # (cells wraps negative only for centres near 1e19 m)
            start = np.searchsorted(keys, np.arange(cells + 1))
            first, count = start[pkey], start[pkey + 1] - start[pkey]
        else:  # boxes spread far apart: a table of every cell would outweigh the points
            first = np.searchsorted(keys, pkey, "left")
            count = np.searchsorted(keys, pkey, "right") - first
        pt = np.repeat(np.arange(len(rows)), count)
        if len(pt) == 0:
            return None
        offs = np.arange(len(pt)) - np.repeat(np.cumsum(count) - count, count)
        bx = box_of[first[pt] + offs]
        rel = xyz[rows[pt]] - self.center[bx]
        lx = c[bx] * rel[:, 0] + s[bx] * rel[:, 1]
        ly = -s[bx] * rel[:, 0] + c[bx] * rel[:, 1]
        ok = (np.abs(lx) <= half[bx, 0]) & (np.abs(ly) <= half[bx, 1]) & (np.abs(rel[:, 2]) <= half[bx, 2])
        if not ok.any():
            return None
        return rows, pt[ok], bx[ok], rel[ok]

    def contains(self, points, *, margin: float = 0.0) -> np.ndarray:
        """(N, M) bool: point n lies inside box m (exact, no nearest-box rule)."""
        xyz = as_points(points, "points")[:, :3].astype(np.float64)
        d = xyz[:, None, :] - self.center[None]
        c, s = np.cos(self.yaw)[None], np.sin(self.yaw)[None]
        lx = c * d[..., 0] + s * d[..., 1]
        ly = -s * d[..., 0] + c * d[..., 1]
        half = (self.size + [margin, margin, 0.0]) * 0.5
        with np.errstate(invalid="ignore"):
            return (np.abs(lx) <= half[:, 0]) & (np.abs(ly) <= half[:, 1]) & (np.abs(d[..., 2]) <= half[:, 2])
