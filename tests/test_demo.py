"""flowkit demo: a shortened run end to end, and its behaviour without the default model."""
from __future__ import annotations

import pytest
from random_models import cpu_model

from flowkit.cli import main


def test_demo_short_run(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    rc = main(["demo", "--model", str(cpu_model()), "--frames", "2", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "[5/5]" in out and "demo finished" in out
    for row in ("| model (cpu) |", "| model (cpu) network only |", "| TrackFlow |", "| nearest neighbour |",
                "| zero (ego only) |"):
        assert row in out
    assert "untrained" in out  # a random-weight file says so
    for name in ("ground_truth.png", "model_cpu.png", "trackflow.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"


def test_demo_without_the_default_model_says_so_and_fails(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("FLOWKIT_MODEL", str(tmp_path / "models" / "zeroflow.onnx"))
    rc = main(["demo", "--frames", "2", "--no-trackflow", "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert rc == 1
    assert "MODEL MISSING" in out and "zeroflow.onnx" in out
    assert "| nearest neighbour |" in out  # the rest still runs


def test_demo_bad_arguments(tmp_path):
    assert main(["demo", "--frames", "1"]) == 2
    assert main(["demo", "--model", str(tmp_path / "nope.onnx")]) == 2


def test_demo_rejects_a_seed_outside_the_test_split(tmp_path, capsys):
    for seed in ("-1", "1000000"):
        assert main(["demo", "--seed", seed, "--no-trackflow", "--out", str(tmp_path)]) == 2
        assert "--seed" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing was rendered or written


def test_demo_real_sweeps_report_phantom_motion_and_draw_each_method(tmp_path, monkeypatch, capsys):
    """``flowkit demo --real``'s last step on a raw pair (a sim pair stands in for the real clips)."""
    pytest.importorskip("matplotlib")
    pytest.importorskip("scipy")
    import flowkit
    from flowkit.commands.demo import _real_sweeps
    from flowkit.data.frame import ego_motion
    from flowkit.eval import real_checks as rc
    from flowkit.sim import make_sequence

    f0, f1 = make_sequence(2, frames=2)
    pair = rc.RawPair("sim:0-1", "sim VLP-32", f0.points, f1.points, ego_motion(f0, f1))
    monkeypatch.setattr(rc, "raw_pairs", lambda: [pair])
    _real_sweeps({"model (cpu)": flowkit.Estimator(cpu_model(), num_threads=1).predict}, tmp_path)
    out = capsys.readouterr().out
    assert "| model (cpu) | " in out and "Phantom motion" in out and "Mean distance to pc_t1" in out
    assert (tmp_path / "real_sim_0_1_model_cpu.png").read_bytes()[:4] == b"\x89PNG"
    monkeypatch.setattr(rc, "raw_pairs", lambda: [])
    _real_sweeps({}, tmp_path)
    assert "no real sweeps found" in capsys.readouterr().out


def test_demo_without_optional_extras_skips_them_and_succeeds(tmp_path, monkeypatch, capsys):
    """A plain ``pip install .`` has no filterpy or matplotlib: the demo runs the model and says what it skipped."""
    import sys

    monkeypatch.setitem(sys.modules, "filterpy", None)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    for name in [m for m in sys.modules if m.startswith(("flowkit.trackflow", "flowkit.eval.viz"))]:
        monkeypatch.delitem(sys.modules, name)
    import flowkit

    monkeypatch.delattr(flowkit, "TrackFlow", raising=False)
    rc = main(["demo", "--model", str(cpu_model()), "--frames", "2", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "| model (cpu) |" in out and "TrackFlow skipped" in out
    assert "skipped, for want of an optional extra: TrackFlow (pip install 'flowkit[trackflow]'), pictures" in out
