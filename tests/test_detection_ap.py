"""BEV average precision by centre distance (flowkit.eval.detection)."""
import numpy as np
import pytest

pytest.importorskip("filterpy")  # flowkit.trackflow needs the trackflow extra

from flowkit.eval.detection import Frame, average_precision, class_ap  # noqa: E402
from flowkit.trackflow.boxes import CAR, PEDESTRIAN, Boxes  # noqa: E402


def boxes(xy, label, score=None):
    xy = np.asarray(xy, float).reshape(-1, 2)
    params = np.column_stack([xy, np.zeros(len(xy)), np.full((len(xy), 3), [4.0, 2.0, 1.5]), np.zeros(len(xy))])
    return Boxes.from_params(params, score=score if score is not None else np.ones(len(xy)),
                             label=np.full(len(xy), label))


def test_perfect_detections_score_one_and_none_score_zero():
    gt = boxes([[0, 0], [10, 5]], CAR)
    assert average_precision([Frame(boxes([[0.1, 0], [10, 5.2]], CAR), gt)], [CAR], 0.5)[0] == pytest.approx(1.0)
    ap, num_gt, num_pred = average_precision([Frame(Boxes.empty(), gt)], [CAR], 0.5)
    assert (ap, num_gt, num_pred) == (0.0, 2, 0)


def test_a_false_positive_above_the_true_one_halves_the_precision():
    gt = boxes([[0, 0]], CAR)
    pred = boxes([[20, 20], [0, 0]], CAR, score=[0.9, 0.8])
    assert average_precision([Frame(pred, gt)], [CAR], 1.0)[0] == pytest.approx(0.5)
    # Ranked below the true positive, the false positive costs nothing at full recall.
    pred = boxes([[20, 20], [0, 0]], CAR, score=[0.7, 0.8])
    assert average_precision([Frame(pred, gt)], [CAR], 1.0)[0] == pytest.approx(1.0)


def test_the_threshold_is_a_centre_distance():
    frames = [Frame(boxes([[0.7, 0]], CAR), boxes([[0, 0]], CAR))]
    result = class_ap(frames, "CAR", [CAR])
    assert result.per_threshold == {0.5: 0.0, 1.0: 1.0, 2.0: 1.0, 4.0: 1.0}
    assert result.ap == pytest.approx(0.75)


def test_detections_on_ignored_boxes_count_neither_way():
    gt = boxes([[0, 0], [30, 0]], CAR)
    pred = boxes([[30, 0.2], [0, 0]], CAR, score=[0.9, 0.8])
    ap, num_gt, num_pred = average_precision([Frame(pred, gt, np.array([False, True]))], [CAR], 1.0)
    assert (ap, num_gt, num_pred) == (pytest.approx(1.0), 1, 1)


def test_one_ground_truth_box_matches_one_detection_and_classes_stay_apart():
    gt = boxes([[0, 0]], PEDESTRIAN)
    pred = boxes([[0, 0], [0.1, 0]], PEDESTRIAN, score=[0.9, 0.8])  # the duplicate is a false positive
    assert average_precision([Frame(pred, gt)], [PEDESTRIAN], 1.0)[0] == pytest.approx(1.0)
    frames = [Frame(boxes([[0, 0]], CAR), gt)]
    assert average_precision(frames, [PEDESTRIAN], 1.0)[:2] == (0.0, 1)
    assert np.isnan(average_precision(frames, [CAR], 1.0)[0])  # nothing to find
    # A group of labels counts either label on both sides.
    assert average_precision(frames, [CAR, PEDESTRIAN], 1.0)[0] == pytest.approx(1.0)


def test_matching_stays_within_each_frame():
    a, b = boxes([[0, 0]], CAR), boxes([[50, 0]], CAR)
    frames = [Frame(boxes([[50, 0]], CAR), a), Frame(boxes([[0, 0]], CAR), b)]
    assert average_precision(frames, [CAR], 1.0)[0] == 0.0
    frames = [Frame(boxes([[0, 0]], CAR, [0.5]), a), Frame(boxes([[50, 0]], CAR, [0.9]), b)]
    assert average_precision(frames, [CAR], 1.0)[0] == pytest.approx(1.0)
