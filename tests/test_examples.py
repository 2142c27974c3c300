"""The examples run, made short through their command-line arguments."""
from __future__ import annotations

import re

import pytest
from random_models import cpu_model

from scripts import load_script


def _load(name):
    return load_script(f"examples/{name}.py")


def test_robotics_loop_counts_every_sweep(capsys):
    rc = _load("robotics_loop").main(["--frames", "5", "--rate", "10", "--model", str(cpu_model()), "--threads", "1"])
    out = capsys.readouterr().out
    assert rc == 0, out
    m = re.search(r"sensor: (\d+) sweeps .* processed (\d+), dropped as late (\d+)", out)
    produced, processed, dropped = map(int, m.groups())
    assert produced == 5 and processed + dropped == produced and processed >= 2
    assert "predict: median" in out


def test_robotics_loop_drops_late_frames_when_the_worker_is_slow(monkeypatch):
    loop = _load("robotics_loop")
    slot = loop.LatestSlot()
    for k in range(4):
        slot.put(k)
    assert slot.dropped == 3 and slot.get(timeout=0.1) == 3


def test_flow_pictures(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    rc = _load("flow_pictures").main(["--model", str(cpu_model()), "--out", str(tmp_path)])
    assert rc == 0
    for name in ("bev_pred.png", "bev_true.png", "residuals.png", "classes.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    assert "| model |" in capsys.readouterr().out


def test_examples_report_a_missing_model(tmp_path):
    for name in ("robotics_loop", "flow_pictures"):
        assert _load(name).main(["--model", str(tmp_path / "none.onnx")]) == 1


def test_robotics_loop_with_the_stream(capsys):
    rc = _load("robotics_loop").main(["--frames", "4", "--model", str(cpu_model()), "--threads", "1", "--stream"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "FlowStream" in out
    m = re.search(r"sensor: (\d+) sweeps .* processed (\d+), dropped as late (\d+)", out)
    produced, processed, dropped = map(int, m.groups())
    assert produced == 4 and processed + dropped == 4 and processed >= 2
