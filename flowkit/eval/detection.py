"""Detection quality: bird's-eye-view average precision by centre distance.

A detection is a true positive when its box centre lies within a distance threshold of a
ground-truth centre in the x, y plane (the nuScenes matching rule, not box overlap: flow from a
detector needs the object found and placed, and a centre distance treats a pedestrian and a bus
alike). Detections are matched in falling score order over all frames, each to the nearest
unmatched ground-truth box of its class within the threshold. A detection that matches no
ground-truth box but lies within the threshold of an *ignored* one (a category no detector is
asked to find, such as a sign or a bollard, or a box with too few points to see) counts neither
way. AP is the mean, over the recall levels 0, 0.01, ..., 1, of the best precision at that
recall or above (101-point interpolation); the AP of a class is its mean over the thresholds.

Boxes are :class:`flowkit.trackflow.Boxes` (``params`` x, y, z, l, w, h, yaw, ``score``,
``label``); labels are TrackFlow's (``flowkit.trackflow.boxes.LABEL_NAMES``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

THRESHOLDS_M = (0.5, 1.0, 2.0, 4.0)
RECALL_LEVELS = np.linspace(0.0, 1.0, 101)


@dataclass
class Frame:
    """One frame's detections and ground truth. ``gt_ignore`` (K,) bool marks ground-truth boxes
    that count neither way (all False when omitted)."""

    pred: object
    gt: object
    gt_ignore: np.ndarray | None = None

    def ignore(self) -> np.ndarray:
        return np.zeros(len(self.gt), bool) if self.gt_ignore is None else np.asarray(self.gt_ignore, bool)


@dataclass
class ClassAP:
    """AP of one class (or group of labels): mean over the thresholds, and per threshold."""

    name: str
    ap: float
    per_threshold: dict = field(default_factory=dict)
    num_gt: int = 0
    num_pred: int = 0


def average_precision(frames: list[Frame], labels, threshold: float, *, pred_labels=None) -> tuple[float, int, int]:
    """``(AP, ground-truth count, detection count)`` of the boxes whose label is in ``labels``
    (detections: in ``pred_labels``, by default the same set) at one centre-distance threshold.
    AP is NaN when there is no ground truth to find."""
    labels = np.atleast_1d(labels)
    pred_labels = labels if pred_labels is None else np.atleast_1d(pred_labels)
    scores, frame_of, rows = [], [], []
    ignore = [fr.ignore() for fr in frames]
    wanted = [np.isin(fr.gt.label, labels) & ~ig for fr, ig in zip(frames, ignore)]
    for f, fr in enumerate(frames):
        keep = np.isin(fr.pred.label, pred_labels)
        rows.append(np.flatnonzero(keep))
        scores.append(np.asarray(fr.pred.score)[keep])
        frame_of.append(np.full(int(keep.sum()), f))
    num_gt = int(sum(w.sum() for w in wanted))
    score = np.concatenate(scores) if scores else np.zeros(0)
    frame_of = np.concatenate(frame_of) if frame_of else np.zeros(0, np.int64)
    row = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    order = np.argsort(-score, kind="stable")
    tp = np.zeros(len(order), bool)
    counted = np.ones(len(order), bool)
    taken = [np.zeros(len(fr.gt), bool) for fr in frames]
    for rank, i in enumerate(order):
        f = frame_of[i]
        fr = frames[f]
        d = np.linalg.norm(fr.gt.params[:, :2] - fr.pred.params[row[i], :2], axis=1)
        free = wanted[f] & ~taken[f] & (d <= threshold)
        if free.any():
            taken[f][np.flatnonzero(free)[np.argmin(d[free])]] = True
            tp[rank] = True
        elif (ignore[f] & (d <= threshold)).any():
            counted[rank] = False
    if num_gt == 0:
        return float("nan"), 0, int(counted.sum())
    tp, fp = np.cumsum(tp[counted]), np.cumsum(~tp[counted])
    recall = tp / num_gt
    precision = tp / np.maximum(tp + fp, 1)
    # Best precision at each recall or above, then read at the 101 recall levels.
    best = np.maximum.accumulate(precision[::-1])[::-1] if len(precision) else precision
    at = np.searchsorted(recall, RECALL_LEVELS, side="left")
    values = np.where(at < len(best), best[np.minimum(at, len(best) - 1)], 0.0) if len(best) else np.zeros(101)
    return float(values.mean()), num_gt, int(counted.sum())


def class_ap(frames: list[Frame], name: str, labels, *, pred_labels=None, thresholds=THRESHOLDS_M) -> ClassAP:
    """:class:`ClassAP` of one class or group of labels, averaged over ``thresholds``."""
    per = {}
    num_gt = num_pred = 0
    for t in thresholds:
        per[t], num_gt, num_pred = average_precision(frames, labels, t, pred_labels=pred_labels)
    return ClassAP(name, float(np.mean(list(per.values()))), per, num_gt, num_pred)
