"""flowkit.eval.real_checks.speed_table (behind benchmarks/object_speed.py and real_check.py): speed ratio and heading."""
import numpy as np
import pytest

pytestmark = pytest.mark.runtime


def test_speed_table_reports_ratio_and_cosine_of_moving_points_per_category():
    from flowkit.eval.evaluation import Pair
    from flowkit.eval.real_checks import speed_table

    rng = np.random.default_rng(0)
    pc = rng.uniform(-10, 10, (300, 3)).astype(np.float32)
    true = np.zeros((300, 3), np.float32)
    true[:100] = [1.0, 0.0, 0.0]        # a car at 10 m/s
    true[100:150] = [0.0, 0.2, 0.0]     # a pedestrian at 2 m/s
    classes = np.full(300, -1)
    classes[:100], classes[100:150] = 0, 1
    pair = Pair(pc_t=pc, pc_t1=pc + true, ego_motion=np.eye(4), gt_flow=true, classes=classes,
                class_names=("REGULAR_VEHICLE", "PEDESTRIAN"))

    def method(pc_t, pc_t1, ego_motion=None):
        out = 0.5 * true
        out[100:150] = -true[100:150]   # the pedestrian the wrong way round, at full speed
        return out

    rows = {r["category"]: r for r in speed_table(method, [pair])}
    assert set(rows) == {"REGULAR_VEHICLE", "PEDESTRIAN"}  # static points are not listed
    car, ped = rows["REGULAR_VEHICLE"], rows["PEDESTRIAN"]
    assert car["points"] == 100 and abs(car["true_speed_mps"] - 10) < 1e-4
    assert abs(car["speed_ratio"] - 0.5) < 1e-6 and abs(car["cosine"] - 1) < 1e-6
    assert abs(ped["speed_ratio"] - 1) < 1e-6 and abs(ped["cosine"] + 1) < 1e-6
