"""benchmarks/realism.py, benchmarks/teacher_table.py and benchmarks/teachers.py: their statistics on small inputs."""
from __future__ import annotations

import numpy as np
import pytest

from scripts import load_script

pytest.importorskip("scipy")

pytestmark = pytest.mark.runtime


def _frame(style):
    from flowkit.sim import make_sequence

    return make_sequence(3, frames=1, sensor="vlp32", style=style)[0]


def test_vehicle_points_sit_on_box_faces_in_the_box_world_and_inside_them_in_the_mesh_world():
    pytest.importorskip("trimesh")
    pytest.importorskip("embreex")
    realism = load_script("benchmarks/realism.py")
    from flowkit.sim import CLASS_NAMES

    stats = {}
    for style in ("boxes", "mesh"):
        f = _frame(style)
        vehicle = np.array([CLASS_NAMES[int(c)] in realism.VEHICLES for c in f.boxes[:, 7]])
        stats[style] = realism.sweep_stats(f.points, f.boxes, vehicle)
    for s in stats.values():
        assert s["points"] > 1000 and 0.2 < s["ground"] < 0.7 and s["vehicles"] > 3
        assert all(0 < v < 0.5 for v in s["spacing"])
    assert stats["boxes"]["on_box"] > 0.2          # box-world cars are their labels
    assert stats["mesh"]["on_box"] < 0.05          # mesh bodies sit inside them
    assert stats["mesh"]["roughness"] > stats["boxes"]["roughness"]


def test_box_gap_is_the_distance_to_the_nearest_face():
    realism = load_script("benchmarks/realism.py")
    box = np.array([0.0, 0.0, 1.0, 4.0, 2.0, 2.0, 0.0])
    pts = np.array([[1.9, 0.0, 1.0], [0.0, 0.7, 1.0], [0.0, 0.0, 1.8]])
    np.testing.assert_allclose(realism._box_gap(pts, box), [0.1, 0.3, 0.2], atol=1e-12)


def test_teacher_table_runs_and_prints_every_row(capsys):
    pytest.importorskip("torch")
    load_script("benchmarks/teacher_table.py").main(
        ["--split", "val", "--start", "0", "--sequences", "1", "--frames", "3", "--nsfp-every", "2",
         "--config", "nsfp", '{"max_iters": 3, "sample": 256, "width": 16, "depth": 2}',
         "--config", "eulerflow", '{"max_epochs": 1, "sample": 256, "width": 16, "depth": 2}', "--pipeline"])
    out = capsys.readouterr().out
    for row in ("| NSFP | 1 |", "| NSFP + steps | 1 |", "| EulerFlow | 1 |", "| EulerFlow + steps | 1 |",
                "| nearest neighbour | 1 |", "| EulerFlow | 2 |", "| zero flow | 2 |",
                "| EulerFlow, as the pipeline labels | 1 |", "| EulerFlow, as the pipeline labels | 2 |",
                "| NSFP, as the pipeline labels | 1 |"):
        assert row in out, row


@pytest.mark.parametrize("teacher, cfg", [
    ("nsfp", {"max_iters": 3, "sample": 256, "width": 16, "depth": 2}),
    ("eulerflow", {"max_epochs": 1, "sample": 256, "width": 16, "depth": 2, "steps": True}),
])
def test_teacher_on_a_raw_pair_gives_ground_the_ego_motion_alone(teacher, cfg):
    pytest.importorskip("torch")
    from flowkit.data.frame import ego_motion
    from flowkit.runtime.geometry import transform
    from flowkit.runtime.ground import ground_mask
    from flowkit.sim import make_sequence

    f0, f1 = make_sequence(4, frames=2)
    T = ego_motion(f0, f1)
    predict = load_script("benchmarks/teachers.py").teacher_predict(teacher, cfg)(False)
    flow = predict(f0.xyz, f1.xyz, ego_motion=T)
    ground = ground_mask(f0.xyz.astype(np.float64))
    assert flow.shape == f0.xyz.shape and flow.dtype == np.float32 and np.isfinite(flow).all()
    ego = transform(T, f0.xyz.astype(np.float64)) - f0.xyz
    np.testing.assert_allclose(flow[ground], ego[ground], atol=1e-5)
