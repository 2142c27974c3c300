"""rerun logging: a recording file per run, one frame per pair, from the API, predict and the demo."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")
pytest.importorskip("matplotlib")

from flowkit.eval.rerun_log import FlowRecording  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "zeroflow.onnx"


def test_a_recording_grows_by_frame_and_checks_its_input(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (500, 3))
    flow = np.zeros((500, 3))
    flow[:50, 0] = 0.5
    flow[3] = np.nan  # NaN rows are left out, not logged
    path = tmp_path / "a.rrd"
    rec = FlowRecording(path)
    T = np.eye(4)
    T[0, 3] = 1.0
    rec.log(frame=0, points=pts, flow=flow + [1.0, 0, 0], ego_motion=T, timestamp_s=12.5)
    with pytest.raises(ValueError, match="flow must have shape"):
        rec.log(frame=1, points=pts, flow=flow[:10])
    rec.close()
    one = path.stat().st_size
    assert path.read_bytes()[:4] == b"RRF2" and one > 0
    path2 = tmp_path / "b.rrd"
    rec = FlowRecording(path2)
    for k in range(3):
        rec.log(frame=k, points=rng.uniform(-10, 10, (500, 3)), flow=flow)
    rec.close()
    assert path2.stat().st_size > 1.3 * one  # three frames of new points and arrows (after a fixed header)


def test_predict_and_demo_write_recordings(tmp_path):
    from flowkit.cli import main

    rng = np.random.default_rng(0)
    np.save(tmp_path / "a.npy", rng.uniform(-20, 20, (800, 3)).astype(np.float32))
    np.save(tmp_path / "b.npy", rng.uniform(-20, 20, (800, 3)).astype(np.float32))
    assert main(["predict", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "-o", str(tmp_path / "f.npy"),
                 "--model", str(MODEL), "--rerun", str(tmp_path / "p.rrd")]) == 0
    assert (tmp_path / "p.rrd").read_bytes()[:4] == b"RRF2"
    rc = main(["demo", "--frames", "2", "--no-trackflow", "--model", str(MODEL), "--out", str(tmp_path / "d"),
               "--rerun", str(tmp_path / "d.rrd")])
    assert rc == 0 and (tmp_path / "d.rrd").read_bytes()[:4] == b"RRF2"
