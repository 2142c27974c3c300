"""The custom-data example runs end to end on files written like a logger's (no poses)."""
from __future__ import annotations

import numpy as np
import pytest

from flowkit.runtime.geometry import invert_rigid, rigid_flow
from scripts import load_script

pytestmark = pytest.mark.runtime


def _load():
    return load_script("examples/custom_data_no_poses.py")


def test_kitti_bin_drive_with_baseline(tmp_path, capsys):
    ex = _load()
    sweeps = tmp_path / "sweeps"
    sweeps.mkdir()
    poses = ex.write_synthetic_drive(sweeps, frames=3, fmt="bin")
    summary = ex.run(sweeps, tmp_path / "out", true_poses=poses)
    assert len(summary["pairs"]) == 2
    for row in summary["pairs"]:
        assert row["ego_error_cm"] <= 5.0
        assert 0.05 <= row["ground_share"] <= 0.6
    flows = sorted((tmp_path / "out").glob("flow_*.npy"))
    assert len(flows) == 2
    first = np.fromfile(sweeps / "000000.bin", dtype=np.float32).reshape(-1, 4)
    assert np.load(flows[0]).shape == (len(first), 3)
    # The chained odometry matches the true trajectory (relative to sweep 0).
    est = np.load(tmp_path / "out" / "poses.npy")
    true_rel = invert_rigid(poses[0]) @ poses[2]
    assert np.linalg.norm(est[2][:3, 3] - true_rel[:3, 3]) <= 0.08
    assert "ego err" in capsys.readouterr().out


def test_pcd_drive_with_model_and_cli(tmp_path):
    pytest.importorskip("torch")
    from model_fixtures import export_tiny

    ex = _load()
    model = tmp_path / "zero.onnx"
    export_tiny(model, constant_flow=(0.0, 0.0, 0.0))  # no object motion: flow is the ego part
    sweeps = tmp_path / "sweeps"
    sweeps.mkdir()
    poses = ex.write_synthetic_drive(sweeps, frames=2, fmt="pcd")
    assert ex.main([str(sweeps), "--model", str(model), "--out", str(tmp_path / "out")]) == 0
    flow = np.load(tmp_path / "out" / "flow_000000.npy")
    from flowkit.data.io import read_points

    pc0 = read_points(sweeps / "000000.pcd")
    truth = invert_rigid(poses[1]) @ poses[0]
    err = np.linalg.norm(flow - rigid_flow(truth, pc0[:, :3].astype(np.float64)), axis=1)
    assert np.median(err) <= 0.05
    assert ex.main([str(sweeps), "--model", str(tmp_path / "missing.onnx")]) == 2
