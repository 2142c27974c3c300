"""Scene flow metrics: EPE, Threeway EPE and Bucket Normalized EPE (numpy only).

The numbers equal the field's reference evaluation (``bucketed-scene-flow-eval``,
checked to 1e-6 by ``scripts/compare_reference.py``):

- Every point falls into a (meta-class, speed bucket) cell by its ground-truth
  class and ground-truth speed. A cell keeps the point count, the summed EPE and
  the summed ground-truth speed, so frames accumulate weighted by their counts.
- Speed buckets are given in meters per second and applied in meters per frame:
  51 edges from 0 to 20 m/s (0.4 m/s wide) plus a last bucket up to infinity; a
  point with speed ``s`` lies in the bucket ``[lo, hi)`` with ``lo <= s < hi``.
- Only points strictly inside a ``max_distance_m`` box (L-infinity norm of x, y)
  count. The reference measures this on the first cloud brought into the second
  cloud's ego frame; :mod:`flowkit.eval.evaluation` passes points that way.
- Per meta-class: Static EPE = mean EPE of the first bucket; Dynamic Normalized
  EPE = nanmean over the other non-empty buckets of ``mean EPE / mean speed``.
  The summary means are nanmeans over meta-classes, so an empty class does not
  pull the mean either way.

All flows given to ``update`` are motion-compensated (object motion only; zero
on static points) and in meters per frame. :mod:`flowkit.eval.evaluation` converts
raw, ego-motion-including flows before they reach these classes.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from flowkit.runtime.geometry import as_points, describe

# Argoverse 2 Sensor categories, alphabetical: the index is the class id AV2 labels use.
AV2_CATEGORIES = (
    "ANIMAL", "ARTICULATED_BUS", "BICYCLE", "BICYCLIST", "BOLLARD", "BOX_TRUCK", "BUS",
    "CONSTRUCTION_BARREL", "CONSTRUCTION_CONE", "DOG", "LARGE_VEHICLE", "MESSAGE_BOARD_TRAILER",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MOTORCYCLE", "MOTORCYCLIST", "OFFICIAL_SIGNALER",
    "PEDESTRIAN", "RAILED_VEHICLE", "REGULAR_VEHICLE", "SCHOOL_BUS", "SIGN", "STOP_SIGN",
    "STROLLER", "TRAFFIC_LIGHT_TRAILER", "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER", "WHEELCHAIR",
    "WHEELED_DEVICE", "WHEELED_RIDER",
)
BACKGROUND = "BACKGROUND"

# Categories left out of every meta-class: their labels are unreliable (for example
# the stop sign on a moving school bus). ANIMAL and DOG belong to no meta-class either.
IGNORED_CATEGORIES = (
    "BOLLARD", "CONSTRUCTION_BARREL", "CONSTRUCTION_CONE", "MOBILE_PEDESTRIAN_CROSSING_SIGN",
    "SIGN", "STOP_SIGN", "MESSAGE_BOARD_TRAILER", "TRAFFIC_LIGHT_TRAILER",
)

_CAR = ("REGULAR_VEHICLE",)
_OTHER_VEHICLES = ("BOX_TRUCK", "LARGE_VEHICLE", "RAILED_VEHICLE", "TRUCK", "TRUCK_CAB",
                   "VEHICULAR_TRAILER", "ARTICULATED_BUS", "BUS", "SCHOOL_BUS")
_PEDESTRIAN = ("PEDESTRIAN", "STROLLER", "WHEELCHAIR", "OFFICIAL_SIGNALER")
_WHEELED_VRU = ("BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_DEVICE", "WHEELED_RIDER")

AV2_META_CLASSES = {
    BACKGROUND: (BACKGROUND,),
    "CAR": _CAR,
    "OTHER_VEHICLES": _OTHER_VEHICLES,
    "PEDESTRIAN": _PEDESTRIAN,
    "WHEELED_VRU": _WHEELED_VRU,
}
# The meta-classes that move: the per-class columns of every comparison table and plot.
DYNAMIC_META_CLASSES = tuple(k for k in AV2_META_CLASSES if k != BACKGROUND)
THREEWAY_META_CLASSES = {
    BACKGROUND: (BACKGROUND,),
    "FOREGROUND": _PEDESTRIAN + _WHEELED_VRU + _CAR + _OTHER_VEHICLES,
}

# Size-based variant: classes by the volume of the point's labelled box.
SIZE_CLASS_NAMES = ("SMALL", "MEDIUM", "LARGE")
SIZE_META_CLASSES = {BACKGROUND: (BACKGROUND,), "SMALL": ("SMALL",), "MEDIUM": ("MEDIUM",), "LARGE": ("LARGE",)}
SIZE_EDGES_M3 = (9.5, 40.0)  # SMALL < 9.5 <= MEDIUM < 40 <= LARGE

BUCKET_MAX_SPEED_MPS = 20.0
NUM_BUCKET_EDGES = 51
DYNAMIC_THRESHOLD_MPS = 0.5


# ----------------------------------------------------------------------------- plain EPE

def epe(pred, gt) -> np.ndarray:
    """Per-point end-point error: the L2 norm of ``pred - gt``, as float64 (N,)."""
    p = as_points(pred, "pred")
    g = as_points(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred and gt must have the same shape, got pred {describe(p)} and gt {describe(g)}")
    return np.linalg.norm(p[:, :3].astype(np.float64) - g[:, :3].astype(np.float64), axis=1)


def average_epe(pred, gt) -> float:
    """Mean EPE over all points (NaN for zero points)."""
    e = epe(pred, gt)
    return float(e.mean()) if len(e) else math.nan


def _positive(value, name: str, *, allow_inf: bool = False) -> float:
    """``value`` as a float > 0 (finite unless ``allow_inf``); numpy scalars are fine, bools and strings are not."""
    kind = "positive number (inf allowed)" if allow_inf else "positive finite number"
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise ValueError(f"{name} must be a {kind}, got {value!r}")
    try:
        r = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a {kind}, got {value!r}") from None
    if not ((math.isfinite(r) or (allow_inf and r == math.inf)) and r > 0):
        raise ValueError(f"{name} must be a {kind}, got {value!r}")
    return r


def speed_bucket_edges(frame_rate_hz: float = 10.0) -> np.ndarray:
    """Bucket edges in meters per frame: linspace(0, 20 m/s, 51) / rate, then +inf."""
    rate = _positive(frame_rate_hz, "frame_rate_hz")
    return np.concatenate([np.linspace(0.0, BUCKET_MAX_SPEED_MPS / rate, NUM_BUCKET_EDGES), [np.inf]])


def size_class_ids(class_ids, box_volume_m3) -> np.ndarray:
    """Class ids for the size-based variant, indexing :data:`SIZE_CLASS_NAMES`.

    ``class_ids`` (N,) marks background with -1 (any other value is an object);
    ``box_volume_m3`` (N,) is the volume of the box each object point belongs to
    (ignored on background rows). Objects with a non-finite volume get -2 and are
    left out of the evaluation.
    """
    cls = np.asarray(class_ids)
    vol = np.asarray(box_volume_m3, dtype=np.float64)
    if cls.ndim != 1 or vol.shape != cls.shape:
        raise ValueError(f"class_ids and box_volume_m3 must be matching (N,) arrays, got class_ids "
                         f"{describe(cls)} and box_volume_m3 {describe(vol)}")
    out = np.digitize(vol, SIZE_EDGES_M3).astype(np.int64)  # 0 small, 1 medium, 2 large
    out[~np.isfinite(vol)] = -2
    out[cls == -1] = -1
    return out


# ----------------------------------------------------------------------------- accumulation

class _CellAccumulator:
    """Count, summed EPE and summed speed per (meta-class, speed bucket) cell.

    Sums (rather than running means) make accumulation order-free and exact up
    to float64 rounding; the reference's count-weighted averages of per-frame
    means are the same quantity.
    """

    def __init__(self, class_names, meta_classes, edges, max_distance_m):
        names = [str(c) for c in class_names]
        if len(set(names)) != len(names):
            raise ValueError("class_names must be unique")
        if not isinstance(meta_classes, Mapping) or not meta_classes:
            raise ValueError("meta_classes must be a non-empty mapping {meta-class: [class names]}")
        self.class_names = tuple(names)
        self.meta_names = tuple(meta_classes)
        self.edges = np.asarray(edges, dtype=np.float64)
        # inf is the one non-finite value that means something here: no distance box.
        self.max_distance_m = _positive(max_distance_m, "max_distance_m", allow_inf=True)
        member = {}
        for row, (meta, children) in enumerate(meta_classes.items()):
            if isinstance(children, str):
                raise TypeError(f"meta_classes[{meta!r}] must be a list of class names, not a string")
            for child in children:
                if child in member:
                    raise ValueError(f"class {child!r} is in two meta-classes")
                member[child] = row
        # Row per input id; slot 0 is id -1 (BACKGROUND). -1 = not evaluated (ignored class).
        self._row_of_id = np.array([member.get(BACKGROUND, -1)] + [member.get(n, -1) for n in names],
                                   dtype=np.int64)
        shape = (len(self.meta_names), len(self.edges) - 1)
        self.count = np.zeros(shape, dtype=np.int64)
        self.sum_epe = np.zeros(shape, dtype=np.float64)
        self.sum_speed = np.zeros(shape, dtype=np.float64)

    def update(self, points, gt_flow, pred_flow, class_ids, mask=None) -> int:
        pts = as_points(points, "points")
        gt = as_points(gt_flow, "gt_flow")
        pred = as_points(pred_flow, "pred_flow")
        n = len(pts)
        for name, a in (("gt_flow", gt), ("pred_flow", pred)):
            if a.shape != (n, 3):
                raise ValueError(f"{name} must have shape ({n}, 3) to match points, got {describe(a)}")
        cls = np.asarray(class_ids)
        if cls.shape != (n,) or cls.dtype.kind not in "iu":
            raise ValueError(f"class_ids must be an integer array of shape ({n},), got {describe(cls)}")
        if len(cls) and (cls.min() < -1 or cls.max() >= len(self.class_names)):
            raise ValueError(f"class_ids must lie in [-1, {len(self.class_names) - 1}] "
                             f"(index into class_names, -1 = BACKGROUND), got [{cls.min()}, {cls.max()}]")
        sel = np.ones(n, dtype=bool)
        if mask is not None:
            m = np.asarray(mask)
            if m.shape != (n,) or m.dtype != bool:
                raise ValueError(f"mask must be a bool array of shape ({n},), got {describe(m)}")
            sel &= m
        rows = self._row_of_id[cls.astype(np.int64) + 1]
        sel &= rows >= 0
        # Finiteness is checked on the scored rows only (mask, class, distance box):
        # a NaN row outside the box or of an ignored class is never read. A point
        # whose x or y is not finite cannot be placed in the box, so it counts as scored.
        xy = pts[:, :2].astype(np.float64)
        xy_ok = np.isfinite(xy[:, 0]) & np.isfinite(xy[:, 1])
        with np.errstate(invalid="ignore"):
            inside = np.abs(xy).max(axis=1) < self.max_distance_m
        _check_finite("points", pts[:, :3], sel & (inside | ~xy_ok))
        sel &= inside
        _check_finite("gt_flow", gt, sel)
        _check_finite("pred_flow", pred, sel)
        g = gt[sel].astype(np.float64)
        speed = np.linalg.norm(g, axis=1)
        err = np.linalg.norm(g - pred[sel].astype(np.float64), axis=1)
        bucket = np.searchsorted(self.edges, speed, side="right") - 1
        flat = rows[sel] * self.count.shape[1] + bucket
        size = self.count.size
        self.count += np.bincount(flat, minlength=size).reshape(self.count.shape)
        self.sum_epe += np.bincount(flat, weights=err, minlength=size).reshape(self.count.shape)
        self.sum_speed += np.bincount(flat, weights=speed, minlength=size).reshape(self.count.shape)
        return int(sel.sum())

    def merge(self, other: "_CellAccumulator") -> None:
        if (other.meta_names != self.meta_names or other.edges.shape != self.edges.shape
                or not np.array_equal(other.edges, self.edges)):
            raise ValueError("can only merge metrics built with the same meta-classes and buckets")
        self.count += other.count
        self.sum_epe += other.sum_epe
        self.sum_speed += other.sum_speed

    def means(self):
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_epe = np.where(self.count > 0, self.sum_epe / np.maximum(self.count, 1), np.nan)
            mean_speed = np.where(self.count > 0, self.sum_speed / np.maximum(self.count, 1), np.nan)
        return mean_epe, mean_speed


def _check_finite(name: str, a: np.ndarray, scored: np.ndarray) -> None:
    bad = ~np.isfinite(a[scored]).all(axis=1)
    if bad.any():
        raise ValueError(f"{name} has {int(bad.sum())} non-finite rows among the evaluated points; "
                         "replace or mask them (flowkit.eval.evaluation counts and fills NaN predictions)")


def _nanmean(values) -> float:
    a = np.asarray(values, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=RuntimeWarning)  # all-NaN -> NaN is intended
        return float(np.nanmean(a)) if a.size else math.nan


def _num(x: float):
    """JSON-safe float: NaN becomes None."""
    return None if x is None or not math.isfinite(x) else float(x)


def _fmt(x: float, digits: int = 4) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}f}"


# ----------------------------------------------------------------------------- Bucket Normalized EPE

@dataclass(frozen=True)
class BucketedResult:
    """Bucket Normalized EPE result.

    ``per_class`` maps each meta-class to ``(static_epe, dynamic_norm_epe)``
    (NaN where the class has no points of that kind).
    """

    class_names: tuple
    bucket_edges: np.ndarray = field(repr=False)
    counts: np.ndarray = field(repr=False)       # (classes, buckets) point counts
    mean_epe: np.ndarray = field(repr=False)     # (classes, buckets) mean EPE, m/frame
    mean_speed: np.ndarray = field(repr=False)   # (classes, buckets) mean gt speed, m/frame
    per_class: dict
    mean_static_epe: float
    mean_dynamic_norm_epe: float

    @classmethod
    def _from_cells(cls, acc: _CellAccumulator) -> "BucketedResult":
        mean_epe, mean_speed = acc.means()
        return cls._from_arrays(acc.meta_names, acc.edges.copy(), acc.count.copy(), mean_epe, mean_speed)

    @classmethod
    def from_json(cls, doc: dict) -> "BucketedResult":
        """Rebuild a result from :meth:`to_json` output (e.g. to resume an evaluation)."""
        nan = lambda rows: np.array([[np.nan if v is None else v for v in r] for r in rows], dtype=np.float64)  # noqa: E731
        edges = np.array([np.inf if e == "inf" else e for e in doc["bucket_edges_m_per_frame"]], dtype=np.float64)
        return cls._from_arrays(tuple(doc["per_class"]), edges, np.array(doc["counts"], dtype=np.int64),
                                nan(doc["mean_epe"]), nan(doc["mean_speed"]))

    @classmethod
    def pool(cls, results: Sequence["BucketedResult"]) -> "BucketedResult":
        """One result over all the points of several results, as if one accumulator had seen them all.

        The metric is not a mean of per-result scores (each cell is a ratio of
        pooled means), so per-sequence results are pooled here from their counts;
        a bootstrap over sequences resamples them this way.
        """
        results = list(results)
        if not results:
            raise ValueError("pool() needs at least one result")
        first = results[0]
        for r in results[1:]:
            if r.class_names != first.class_names or not np.array_equal(r.bucket_edges, first.bucket_edges):
                raise ValueError("can only pool results with the same classes and speed buckets")
        counts = sum(r.counts for r in results)
        with np.errstate(invalid="ignore", divide="ignore"):
            means = [np.where(counts > 0, sum(np.where(r.counts > 0, r.counts * getattr(r, key), 0.0) for r in results)
                              / np.maximum(counts, 1), np.nan) for key in ("mean_epe", "mean_speed")]
        return cls._from_arrays(first.class_names, first.bucket_edges.copy(), counts, *means)

    @classmethod
    def _from_arrays(cls, names, edges, counts, mean_epe, mean_speed) -> "BucketedResult":
        norm = mean_epe.copy()
        norm[:, 1:] = mean_epe[:, 1:] / mean_speed[:, 1:]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", category=RuntimeWarning)
            dynamic = np.nanmean(norm[:, 1:], axis=1) if norm.shape[1] > 1 else np.full(len(norm), np.nan)
        per_class = {name: (float(norm[i, 0]), float(dynamic[i])) for i, name in enumerate(names)}
        return cls(
            class_names=tuple(names), bucket_edges=edges, counts=counts,
            mean_epe=mean_epe, mean_speed=mean_speed, per_class=per_class,
            mean_static_epe=_nanmean([v[0] for v in per_class.values()]),
            mean_dynamic_norm_epe=_nanmean([v[1] for v in per_class.values()]),
        )

    def normalized_matrix(self) -> np.ndarray:
        """(classes, buckets): first column mean EPE, the others mean EPE / mean speed."""
        out = self.mean_epe.copy()
        out[:, 1:] = self.mean_epe[:, 1:] / self.mean_speed[:, 1:]
        return out

    def static_counts(self) -> dict:
        return {n: int(self.counts[i, 0]) for i, n in enumerate(self.class_names)}

    def dynamic_counts(self) -> dict:
        return {n: int(self.counts[i, 1:].sum()) for i, n in enumerate(self.class_names)}

    def to_markdown(self) -> str:
        st, dy = self.static_counts(), self.dynamic_counts()
        lines = ["| class | Static EPE (m) | Dynamic Normalized EPE | static points | dynamic points |",
                 "| --- | ---: | ---: | ---: | ---: |"]
        for name, (s, d) in self.per_class.items():
            lines.append(f"| {name} | {_fmt(s)} | {_fmt(d)} | {st[name]} | {dy[name]} |")
        lines.append(f"| **mean** | **{_fmt(self.mean_static_epe)}** | **{_fmt(self.mean_dynamic_norm_epe)}** | "
                     f"{sum(st.values())} | {sum(dy.values())} |")
        return "\n".join(lines)

    def to_json(self) -> dict:
        st, dy = self.static_counts(), self.dynamic_counts()
        return {
            "metric": "bucket_normalized_epe",
            "per_class": {n: {"static_epe": _num(s), "dynamic_norm_epe": _num(d),
                              "static_points": st[n], "dynamic_points": dy[n]}
                          for n, (s, d) in self.per_class.items()},
            "mean_static_epe": _num(self.mean_static_epe),
            "mean_dynamic_norm_epe": _num(self.mean_dynamic_norm_epe),
            "bucket_edges_m_per_frame": [_num(e) if math.isfinite(e) else "inf" for e in self.bucket_edges],
            "counts": self.counts.tolist(),
            "mean_epe": [[_num(v) for v in row] for row in self.mean_epe],
            "mean_speed": [[_num(v) for v in row] for row in self.mean_speed],
        }


class BucketedEPE:
    """Bucket Normalized EPE accumulated over any number of frames.

    Args:
        class_names: names that ``class_ids`` index (e.g. :data:`AV2_CATEGORIES`);
            id -1 always means BACKGROUND.
        meta_classes: ``{meta-class: [class names]}``; classes in no meta-class
            are not evaluated. ``None`` means :data:`AV2_META_CLASSES`.
        frame_rate_hz: converts the m/s bucket edges into m/frame.
        max_distance_m: only points with ``max(|x|, |y|) < max_distance_m`` count
            (a number > 0; ``inf`` turns the box off).
    """

    def __init__(self, class_names: Sequence[str], meta_classes: Mapping | None = None,
                 frame_rate_hz: float = 10.0, max_distance_m: float = 35.0):
        self.frame_rate_hz = _positive(frame_rate_hz, "frame_rate_hz")
        self._cells = _CellAccumulator(class_names, AV2_META_CLASSES if meta_classes is None else meta_classes,
                                       speed_bucket_edges(frame_rate_hz), max_distance_m)

    @classmethod
    def size_based(cls, frame_rate_hz: float = 10.0, max_distance_m: float = 35.0) -> "BucketedEPE":
        """The SMALL / MEDIUM / LARGE variant; feed it ids from :func:`size_class_ids`."""
        return cls(SIZE_CLASS_NAMES, SIZE_META_CLASSES, frame_rate_hz, max_distance_m)

    @property
    def class_names(self) -> tuple:
        return self._cells.class_names

    def update(self, points, gt_flow, pred_flow, class_ids, mask=None) -> int:
        """Add one frame; returns how many points were counted.

        ``points`` (N, >=3) are the first cloud, ego-compensated into the second
        cloud's frame (only used for the distance box); ``gt_flow`` and ``pred_flow`` (N, 3) are motion-compensated,
        m/frame; ``class_ids`` (N,) int index ``class_names`` (-1 = BACKGROUND);
        ``mask`` (N,) bool optionally restricts the points. A non-finite row among
        the scored points (in ``mask``, of an evaluated class, inside the box;
        a point with a non-finite x or y counts as inside) raises ``ValueError``;
        other rows are not read and may hold NaN.
        """
        return self._cells.update(points, gt_flow, pred_flow, class_ids, mask)

    def merge(self, other: "BucketedEPE") -> "BucketedEPE":
        """Add another accumulator's cells (e.g. from a parallel worker) into this one."""
        self._cells.merge(other._cells)
        return self

    def result(self) -> BucketedResult:
        return BucketedResult._from_cells(self._cells)


# ----------------------------------------------------------------------------- Threeway EPE

@dataclass(frozen=True)
class ThreewayResult:
    """Threeway EPE result.

    ``per_class`` maps BACKGROUND and FOREGROUND to ``(static_epe, dynamic_epe)``:
    plain mean EPE (m/frame) below and above the dynamic threshold. Threeway EPE
    is the mean of background static, foreground static and foreground dynamic.
    """

    class_names: tuple
    counts: np.ndarray = field(repr=False)   # (2, 2): rows as class_names, columns static/dynamic
    per_class: dict
    background_epe: float
    foreground_static_epe: float
    foreground_dynamic_epe: float
    threeway_epe: float
    mean_static_epe: float
    mean_dynamic_epe: float

    @classmethod
    def _from_arrays(cls, names, counts, mean_epe) -> "ThreewayResult":
        per_class = {n: (float(mean_epe[i, 0]), float(mean_epe[i, 1])) for i, n in enumerate(names)}
        fg = next(n for n in names if n != BACKGROUND)
        bg_static, fg_static, fg_dynamic = per_class[BACKGROUND][0], per_class[fg][0], per_class[fg][1]
        return cls(
            class_names=tuple(names), counts=counts, per_class=per_class,
            background_epe=bg_static, foreground_static_epe=fg_static, foreground_dynamic_epe=fg_dynamic,
            threeway_epe=_nanmean([bg_static, fg_static, fg_dynamic]),
            mean_static_epe=_nanmean([v[0] for v in per_class.values()]),
            mean_dynamic_epe=_nanmean([v[1] for v in per_class.values()]),
        )

    @classmethod
    def from_json(cls, doc: dict) -> "ThreewayResult":
        """Rebuild a result from :meth:`to_json` output."""
        names = tuple(doc["per_class"])
        val = lambda v: np.nan if v is None else v  # noqa: E731
        pc = doc["per_class"]
        counts = np.array([[pc[n]["static_points"], pc[n]["dynamic_points"]] for n in names], dtype=np.int64)
        mean_epe = np.array([[val(pc[n]["static_epe"]), val(pc[n]["dynamic_epe"])] for n in names], dtype=np.float64)
        return cls._from_arrays(names, counts, mean_epe)

    def to_markdown(self) -> str:
        lines = ["| class | Static EPE (m) | Dynamic EPE (m) | static points | dynamic points |",
                 "| --- | ---: | ---: | ---: | ---: |"]
        for i, (name, (s, d)) in enumerate(self.per_class.items()):
            lines.append(f"| {name} | {_fmt(s)} | {_fmt(d)} | {self.counts[i, 0]} | {self.counts[i, 1]} |")
        lines.append(f"| **Threeway EPE** | **{_fmt(self.threeway_epe)}** | | | |")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {
            "metric": "threeway_epe",
            "per_class": {n: {"static_epe": _num(s), "dynamic_epe": _num(d),
                              "static_points": int(self.counts[i, 0]), "dynamic_points": int(self.counts[i, 1])}
                          for i, (n, (s, d)) in enumerate(self.per_class.items())},
            "background_epe": _num(self.background_epe),
            "foreground_static_epe": _num(self.foreground_static_epe),
            "foreground_dynamic_epe": _num(self.foreground_dynamic_epe),
            "threeway_epe": _num(self.threeway_epe),
        }


class ThreewayEPE:
    """Threeway EPE (Chodosh et al.) with the reference's class and speed split.

    Same constructor and ``update`` as :class:`BucketedEPE`; the speed split is
    ``dynamic_threshold_mps`` (0.5 m/s, i.e. 0.05 m/frame at 10 Hz). The default
    meta-classes are :data:`THREEWAY_META_CLASSES`; a custom mapping must have
    BACKGROUND and exactly one other key.
    """

    def __init__(self, class_names: Sequence[str], meta_classes: Mapping | None = None,
                 frame_rate_hz: float = 10.0, max_distance_m: float = 35.0,
                 dynamic_threshold_mps: float = DYNAMIC_THRESHOLD_MPS):
        meta = THREEWAY_META_CLASSES if meta_classes is None else meta_classes
        if len(meta) != 2 or BACKGROUND not in meta:
            raise ValueError(f"ThreewayEPE meta_classes need BACKGROUND and one foreground key, got {list(meta)}")
        rate = _positive(frame_rate_hz, "frame_rate_hz")
        # A threshold <= 0 or NaN would silently put every point in one cell.
        threshold = _positive(dynamic_threshold_mps, "dynamic_threshold_mps")
        edges = [0.0, threshold / rate, np.inf]
        self._cells = _CellAccumulator(class_names, meta, edges, max_distance_m)

    def update(self, points, gt_flow, pred_flow, class_ids, mask=None) -> int:
        """Add one frame (see :meth:`BucketedEPE.update`)."""
        return self._cells.update(points, gt_flow, pred_flow, class_ids, mask)

    def merge(self, other: "ThreewayEPE") -> "ThreewayEPE":
        self._cells.merge(other._cells)
        return self

    def result(self) -> ThreewayResult:
        mean_epe, _ = self._cells.means()
        return ThreewayResult._from_arrays(self._cells.meta_names, self._cells.count.copy(), mean_epe)

