"""Evaluation harness: run a scene flow method over frame pairs and score it.

Every quality table of the project comes from here, so all methods are scored
the same way:

1. A method is any callable ``method(pc_t, pc_t1, ego_motion=T) -> (N, 3)``
   returning flow in the Argoverse 2 convention (ego motion included), e.g.
   :func:`flowkit.eval.baselines.zero_flow`, ``flowkit.Estimator(path).predict`` or
   ``flowkit.TrackFlow().predict``. It receives read-only views of the raw
   clouds (ground included where the data has ground) and the true ego motion.
2. Prediction and ground truth are converted to motion-compensated flow the
   same way: ``flow - (T p - p)`` (object motion, in frame t+1's axes).
3. Only points that are valid (``Pair.mask``), not ground (``Pair.is_ground``)
   and inside the 35 m box (measured on ``T p``, frame t+1's ego frame, as the
   reference does) are scored, with :class:`flowkit.eval.metrics.BucketedEPE`,
   :class:`flowkit.eval.metrics.ThreewayEPE` and, when boxes are known, the
   size-based Bucket Normalized EPE.
4. Prediction rows that are NaN/inf, or a prediction of the wrong shape, are
   not silently dropped: non-finite rows among the scored points are scored as
   zero object motion (what a caller falling back to ego motion would get) and
   counted in ``EvalReport.nan_rows``; a wrong shape raises ``ValueError``.
5. The method's wall time per pair is recorded (``time.perf_counter``).

Data sources: :func:`pairs_from_frames` (lists of :class:`flowkit.data.frame.Frame`,
e.g. from :func:`flowkit.sim.make_sequence` or ``flowkit.data.io.read_sequence``),
:func:`pairs_from_sim` (named sim splits) and :func:`pairs_from_real` (the
labelled Argoverse 2 pair).
"""
from __future__ import annotations

import inspect
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

from flowkit.data.locations import labelled_pair
from flowkit.eval import metrics as M
from flowkit.runtime.geometry import as_points, as_rigid, describe, rigid_flow, transform

# The labelled real pair (flowkit.data.locations; $FLOWKIT_REAL_DATA names another folder).
DEFAULT_REAL_PAIR = labelled_pair()
DYNAMIC_COLUMNS = M.DYNAMIC_META_CLASSES


@dataclass
class Pair:
    """One labelled frame pair.

    ``pc_t`` (N, 3+) and ``pc_t1`` (M, 3+) are each in their own ego frame;
    ``ego_motion`` (4, 4) maps frame t into frame t+1; ``gt_flow`` (N, 3) is in
    the AV2 convention; ``classes`` (N,) index ``class_names`` (-1 background);
    ``is_ground`` (N,) marks ground (None: the cloud is already ground-removed);
    ``mask`` (N,) marks points with valid ground truth; ``box_volume_m3`` (N,)
    is the volume of each object point's box (NaN on background; None when
    unknown) for the size-based metric. ``ground_removed=True`` says the
    clouds hold no ground at all (like the real pair a): :func:`evaluate` then
    calls methods that take a ``remove_ground`` keyword with
    ``remove_ground=False``, so no ground filter eats into the objects.
    """

    pc_t: np.ndarray
    pc_t1: np.ndarray
    ego_motion: np.ndarray
    gt_flow: np.ndarray
    classes: np.ndarray
    class_names: tuple
    is_ground: np.ndarray | None = None
    mask: np.ndarray | None = None
    box_volume_m3: np.ndarray | None = None
    name: str = ""
    dt_s: float = 0.1
    ground_removed: bool = False

    def __post_init__(self):
        self.pc_t = as_points(self.pc_t, "pc_t")
        self.pc_t1 = as_points(self.pc_t1, "pc_t1")
        self.ego_motion = as_rigid(self.ego_motion, "ego_motion")
        n = len(self.pc_t)
        self.gt_flow = np.asarray(self.gt_flow)
        if self.gt_flow.shape != (n, 3):
            raise ValueError(f"gt_flow must have shape ({n}, 3) to match pc_t, got {describe(self.gt_flow)}")
        self.classes = _class_ids(self.classes, n)
        self.class_names = tuple(str(c) for c in self.class_names)
        for name in ("is_ground", "mask"):
            v = getattr(self, name)
            if v is not None:
                v = np.asarray(v)
                if v.shape != (n,) or v.dtype != bool:
                    raise ValueError(f"{name} must be a bool array of shape ({n},), got {describe(v)}")
                setattr(self, name, v)
        if self.mask is None:
            self.mask = np.ones(n, dtype=bool)
        if self.box_volume_m3 is not None:
            self.box_volume_m3 = np.asarray(self.box_volume_m3, dtype=np.float64)
            if self.box_volume_m3.shape != (n,):
                raise ValueError(f"box_volume_m3 must have shape ({n},), got {describe(self.box_volume_m3)}")
        if not (self.dt_s > 0):
            raise ValueError(f"dt_s must be > 0, got {self.dt_s!r}")

    def compensated_gt(self) -> np.ndarray:
        """Ground truth object motion (m/frame, frame t+1 axes)."""
        return compensate(self.gt_flow, self.pc_t, self.ego_motion)

    def eval_mask(self) -> np.ndarray:
        """Points that are scored before the distance box: valid, non-ground, finite."""
        m = self.mask & np.isfinite(self.pc_t[:, :3]).all(axis=1) & np.isfinite(self.gt_flow).all(axis=1)
        if self.is_ground is not None:
            m &= ~self.is_ground
        return m


def _class_ids(classes, n: int) -> np.ndarray:
    """``classes`` as int64; float ids are accepted only when every value is a whole number."""
    c = np.asarray(classes)
    if c.shape != (n,):
        raise ValueError(f"classes must have shape ({n},), got {describe(c)}")
    if c.dtype.kind in "iu":
        return c.astype(np.int64)
    # Truncating 2.7 to 2 would silently score points as another class.
    if c.dtype.kind != "f" or not (np.isfinite(c).all() and (c == np.round(c)).all()):
        raise ValueError(f"classes must be integer class ids (or floats with whole values), got {describe(c)}")
    return c.astype(np.int64)


def compensate(flow, pc_t, ego_motion) -> np.ndarray:
    """AV2-convention flow -> motion-compensated flow: ``flow - (T p - p)``, float64."""
    xyz = np.asarray(pc_t)[:, :3].astype(np.float64)
    return np.asarray(flow, dtype=np.float64) - rigid_flow(np.asarray(ego_motion, dtype=np.float64), xyz)


# ----------------------------------------------------------------------------- data sources

def _box_volumes(frame) -> np.ndarray | None:
    if frame.boxes is None or frame.instance is None:
        return None
    vol = np.full(len(frame.points), np.nan)
    if len(frame.boxes):
        track = frame.boxes[:, 8].astype(np.int64)
        volume = frame.boxes[:, 3] * frame.boxes[:, 4] * frame.boxes[:, 5]
        order = np.argsort(track)
        inst = np.asarray(frame.instance).astype(np.int64)
        pos = np.clip(np.searchsorted(track[order], inst), 0, len(track) - 1)
        found = (inst > 0) & (track[order][pos] == inst)
        vol[found] = volume[order][pos[found]]
    return vol


def pairs_from_frames(frames: Sequence, name: str = "seq") -> Iterable[Pair]:
    """Consecutive labelled pairs of one sequence of :class:`flowkit.data.frame.Frame`.

    The ego motion is ``inv(pose_t1) @ pose_t``; frames without flow labels are
    skipped. Pair names are ``<name>/<index of frame t>``.
    """
    frames = list(frames)
    for i in range(len(frames) - 1):
        a, b = frames[i], frames[i + 1]
        if a.flow is None or a.classes is None:
            continue
        dt = b.timestamp - a.timestamp
        if not dt > 0:
            warnings.warn(f"{name}: frame {i + 1} has timestamp {b.timestamp!r}, not after frame {i}'s "
                          f"{a.timestamp!r}; assuming 0.1 s (10 Hz) between them", stacklevel=2)
        yield Pair(
            pc_t=a.points, pc_t1=b.points, ego_motion=a.ego_motion_to(b),
            gt_flow=a.flow, classes=a.classes, class_names=a.class_names or M.AV2_CATEGORIES,
            is_ground=None if a.is_ground is None else np.asarray(a.is_ground, dtype=bool),
            box_volume_m3=_box_volumes(a), name=f"{name}/{i:06d}", dt_s=dt if dt > 0 else 0.1,
        )


def pairs_from_sim(split: str = "test", sequences: int = 2, frames: int = 5, **options) -> Iterable[Pair]:
    """Pairs of a named synthetic split (``flowkit.sim``), generated on the fly."""
    from flowkit.sim import make_split

    for seed, seq in make_split(split, sequences, frames=frames, **options):
        yield from pairs_from_frames(seq, name=f"sim-{split}-{seed}")


def pairs_from_real(path: str | Path = DEFAULT_REAL_PAIR) -> Iterable[Pair]:
    """The labelled Argoverse 2 pair (``av2_pair_a.npz``).

    Its clouds are already ego-compensated into one frame (ego motion =
    identity) and ground-removed; its ``is_ground0`` does not match the
    geometry, so it is not used. ``flow_valid`` is the evaluation mask. The
    pair is marked ``ground_removed``. A file without flow labels, or not a
    readable pair, raises ``ValueError`` naming it.
    """
    from flowkit.data.io import load_real_pair

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"real pair not found: {path}")
    d = load_real_pair(path)
    missing = [k for k in ("flow", "classes", "category_names", "flow_valid") if k not in d]
    if missing:
        raise ValueError(f"{path}: not a labelled pair (missing {', '.join(missing)}); "
                         "evaluation needs flow, flow_valid, classes and category_names")
    yield Pair(pc_t=d["pc0"], pc_t1=d["pc1"], ego_motion=np.eye(4), gt_flow=d["flow"],
               classes=d["classes"], class_names=d["category_names"], is_ground=None,
               mask=np.asarray(d["flow_valid"]).astype(bool), name=path.stem, ground_removed=True)


# ----------------------------------------------------------------------------- report

@dataclass
class EvalReport:
    """Scores of one method over a set of pairs."""

    method: str
    bucketed: M.BucketedResult
    threeway: M.ThreewayResult
    size: M.BucketedResult | None
    pairs: int
    scored_points: int
    nan_rows: int                 # non-finite prediction rows among the scored points
    nan_rows_total: int           # non-finite prediction rows anywhere
    seconds: list = field(default_factory=list)

    @property
    def median_ms(self) -> float:
        return float(np.median(self.seconds) * 1000) if self.seconds else math.nan

    def to_markdown(self) -> str:
        parts = [f"### {self.method}: {self.pairs} pairs, {self.scored_points} scored points, "
                 f"{self.nan_rows} NaN prediction rows scored as zero motion, median {self.median_ms:.1f} ms/pair",
                 "", "Bucket Normalized EPE", "", self.bucketed.to_markdown(),
                 "", "Threeway EPE", "", self.threeway.to_markdown()]
        if self.size is not None:
            parts += ["", "Bucket Normalized EPE by box volume", "", self.size.to_markdown()]
        return "\n".join(parts)

    @classmethod
    def from_json(cls, doc: dict) -> "EvalReport":
        """Rebuild a report from :meth:`to_json` output (``flowkit eval --resume`` uses this)."""
        return cls(method=doc["method"], bucketed=M.BucketedResult.from_json(doc["bucketed_epe"]),
                   threeway=M.ThreewayResult.from_json(doc["threeway_epe"]),
                   size=None if doc.get("size_bucketed_epe") is None else M.BucketedResult.from_json(doc["size_bucketed_epe"]),
                   pairs=doc["pairs"], scored_points=doc["scored_points"], nan_rows=doc["nan_rows"],
                   nan_rows_total=doc["nan_rows_total"], seconds=list(doc["seconds_per_pair"]))

    def to_json(self) -> dict:
        return {
            "method": self.method, "pairs": self.pairs, "scored_points": self.scored_points,
            "nan_rows": self.nan_rows, "nan_rows_total": self.nan_rows_total,
            "seconds_per_pair": [float(s) for s in self.seconds],
            "median_ms_per_pair": None if not self.seconds else self.median_ms,
            "bucketed_epe": self.bucketed.to_json(), "threeway_epe": self.threeway.to_json(),
            "size_bucketed_epe": None if self.size is None else self.size.to_json(),
        }


def evaluate(method: Callable, pairs: Iterable[Pair], *, name: str | None = None,
             frame_rate_hz: float | None = None, max_distance_m: float = 35.0,
             progress: bool = False, on_prediction: Callable | None = None,
             give_ego_motion: bool = True) -> EvalReport:
    """Run ``method`` on every pair and score it (see the module docstring).

    ``frame_rate_hz`` defaults to ``1 / dt_s`` of the first pair; every pair
    must share it. ``progress=True`` shows a tqdm bar when tqdm is installed.
    ``on_prediction(pair, pred_compensated, scored)`` is called per pair with
    the compensated prediction (NaN rows already zeroed) and the scored-point
    mask, e.g. to collect residuals for plots without running the method twice.
    ``give_ego_motion=False`` calls ``method(pc_t, pc_t1, ego_motion=None)``:
    the method must then find the ego motion itself (scoring still uses the
    true one), which measures the pose-free path users ask for.
    On a pair marked ``ground_removed``, a method that takes a
    ``remove_ground`` keyword (the baselines) is called with
    ``remove_ground=False``.
    """
    name = name or getattr(method, "__name__", type(method).__name__)
    takes_ground = _accepts_remove_ground(method)
    it = iter(pairs)
    if progress:
        try:
            from tqdm import tqdm
            it = tqdm(it, desc=f"eval {name}", unit="pair", total=len(pairs) if hasattr(pairs, "__len__") else None)
        except ImportError:
            pass
    bucketed = threeway = size = None
    class_names = None
    n_pairs = scored = nan_scored = nan_total = 0
    seconds = []
    for pair in it:
        # Timestamps differ by 0.1 only up to float rounding; 6 digits keep the bucket edges exact.
        rate = frame_rate_hz or float(f"{1.0 / pair.dt_s:.6g}")
        if bucketed is None:
            class_names, rate0 = pair.class_names, rate
            bucketed = M.BucketedEPE(class_names, frame_rate_hz=rate, max_distance_m=max_distance_m)
            threeway = M.ThreewayEPE(class_names, frame_rate_hz=rate, max_distance_m=max_distance_m)
        elif pair.class_names != class_names:
            raise ValueError(f"pair {pair.name!r} has different class_names from the first pair")
        elif abs(rate - rate0) > 0.01 * rate0:
            raise ValueError(f"pair {pair.name!r} has frame rate {rate:.3g} Hz, the first pair {rate0:.3g} Hz")

        # Read-only views: a method that edits its inputs in place cannot corrupt the scoring.
        args = [a.view() for a in (pair.pc_t, pair.pc_t1, pair.ego_motion)]
        for a in args:
            a.flags.writeable = False
        start = time.perf_counter()
        extra = {"remove_ground": False} if pair.ground_removed and takes_ground else {}
        pred = method(args[0], args[1], ego_motion=args[2] if give_ego_motion else None, **extra)
        seconds.append(time.perf_counter() - start)
        pred = np.asarray(pred)
        if pred.shape != (len(pair.pc_t), 3) or pred.dtype.kind != "f":
            raise ValueError(f"{name} returned flow {describe(pred)} for pair {pair.name!r}; "
                             f"expected a float array of shape ({len(pair.pc_t)}, 3)")

        keep = pair.eval_mask()
        gt = pair.compensated_gt()
        comp = compensate(pred, pair.pc_t, pair.ego_motion)
        bad = ~np.isfinite(comp).all(axis=1)
        nan_total += int(bad.sum())
        nan_scored += int((bad & keep).sum())
        comp[bad] = 0.0  # scored as "no object motion" and reported, never dropped
        gt[~keep] = 0.0  # unscored rows may hold NaN; the metrics check every row they score
        points = transform(pair.ego_motion, np.where(keep[:, None], pair.pc_t[:, :3].astype(np.float64), 0.0))
        scored += bucketed.update(points, gt, comp, pair.classes, mask=keep)
        threeway.update(points, gt, comp, pair.classes, mask=keep)
        if on_prediction is not None:
            on_prediction(pair, comp, keep & (np.abs(points[:, :2]).max(axis=1) < max_distance_m))
        if pair.box_volume_m3 is not None:
            if size is None:
                size = M.BucketedEPE.size_based(frame_rate_hz=rate, max_distance_m=max_distance_m)
            ids = M.size_class_ids(pair.classes, pair.box_volume_m3)
            # Ignored AV2 categories stay out of the size variant too, as in the reference.
            ignored = np.isin(np.asarray(class_names, dtype=object)[np.maximum(pair.classes, 0)],
                              M.IGNORED_CATEGORIES) & (pair.classes >= 0)
            size.update(points, gt, comp, np.where(ignored | (ids < -1), -1, ids),
                        mask=keep & ~ignored & (ids >= -1))
        n_pairs += 1
    if bucketed is None:
        raise ValueError("no pairs to evaluate")
    return EvalReport(method=name, bucketed=bucketed.result(), threeway=threeway.result(),
                      size=None if size is None else size.result(), pairs=n_pairs, scored_points=scored,
                      nan_rows=nan_scored, nan_rows_total=nan_total, seconds=seconds)


def _accepts_remove_ground(method) -> bool:
    try:
        params = inspect.signature(method).parameters
    except (TypeError, ValueError):  # builtins and some callables have no signature
        return False
    p = params.get("remove_ground")
    return p is not None and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)


def evaluate_many(methods: Mapping[str, Callable], pairs: Iterable[Pair], **kwargs) -> list[EvalReport]:
    """Evaluate several methods on the same pairs (materialized once)."""
    pairs = list(pairs)
    return [evaluate(fn, pairs, name=n, **kwargs) for n, fn in methods.items()]


def _cell(x: float, digits: int = 3) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def comparison_table(reports: Sequence[EvalReport], *, sort: bool = False) -> str:
    """Markdown table: one row per method, per-class Dynamic Normalized EPE and the means.

    Columns: the dynamic meta-classes, mean Dynamic Normalized EPE (the
    ranking metric; lower is better), mean Static EPE (m), Threeway EPE (m),
    NaN prediction rows, and median method time per pair. ``sort=True`` orders
    rows by mean Dynamic Normalized EPE.
    """
    rows = sorted(reports, key=lambda r: (math.isnan(r.bucketed.mean_dynamic_norm_epe),
                                          r.bucketed.mean_dynamic_norm_epe)) if sort else list(reports)
    classes = [c for c in DYNAMIC_COLUMNS if any(c in r.bucketed.per_class for r in rows)]
    extra = [c for r in rows for c in r.bucketed.per_class if c not in classes and c != M.BACKGROUND]
    classes += list(dict.fromkeys(extra))
    head = ["method", *classes, "mean Dyn. Norm. EPE", "mean Static EPE", "Threeway EPE", "NaN rows", "ms/pair"]
    lines = ["| " + " | ".join(head) + " |", "| --- |" + " ---: |" * (len(head) - 1)]
    for r in rows:
        cells = [_cell(r.bucketed.per_class.get(c, (math.nan, math.nan))[1]) for c in classes]
        cells += [f"**{_cell(r.bucketed.mean_dynamic_norm_epe)}**", _cell(r.bucketed.mean_static_epe, 4),
                  _cell(r.threeway.threeway_epe, 4), str(r.nan_rows), _cell(r.median_ms, 0)]
        lines.append("| " + " | ".join([r.method, *cells]) + " |")
    return "\n".join(lines)
