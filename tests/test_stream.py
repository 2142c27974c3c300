"""FlowStream: the split encoder/decoder graphs give the one-graph Estimator's flow."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from random_models import cpu_model

import flowkit
from flowkit.runtime.stream import FlowStream, stream_paths


@pytest.fixture(scope="module")
def model():
    return cpu_model()


def test_stream_matches_pairwise_on_real_pair(model, real_pair_a):
    est = flowkit.Estimator(model, num_threads=2)
    stream = FlowStream(model, num_threads=2)
    pc0, pc1 = real_pair_a["pc0"].copy(), real_pair_a["pc1"]
    pc0[[5, 17]] = np.nan  # NaN rows in -> NaN rows out, as predict does
    assert stream.push(pc0) is None
    got = stream.push_details(pc1)
    want = est.predict_details(pc0, pc1)
    assert got.flow.shape == (len(pc0), 3) and got.flow.dtype == np.float32
    assert np.array_equal(np.isnan(got.flow), np.isnan(want.flow))
    assert np.isnan(got.flow[[5, 17]]).all()
    diff = np.nanmax(np.abs(got.flow - want.flow))
    assert diff <= 1e-5, diff
    assert np.nanmax(np.abs(want.flow)) > 0.01  # a non-trivial output, not zeros on both sides
    assert np.array_equal(got.predicted, want.predicted) and np.array_equal(got.ground, want.ground)
    assert {"ground", "voxelize", "encoder", "decoder", "total"} <= set(got.timings_ms)


def test_empty_frame_is_refused_and_the_stream_keeps_its_state(model, real_pair_a):
    stream = FlowStream(model, num_threads=1)
    stream.push(real_pair_a["pc0"])
    with pytest.raises(ValueError, match="empty"):
        stream.push(np.zeros((0, 3), np.float32))
    flow = stream.push(real_pair_a["pc1"])
    assert flow.shape == (len(real_pair_a["pc0"]), 3)


def test_stream_pair_from_an_exported_file_alone(model, tmp_path, real_pair_a):
    """The weights of a shipped .onnx are carried into the stream graphs without its checkpoint."""
    pytest.importorskip("torch")
    from flowkit.train.export import export_from_onnx

    copy = tmp_path / "shipped.onnx"
    shutil.copy(model, copy)
    enc, dec = export_from_onnx(copy)
    assert (enc, dec) == stream_paths(copy)
    stream = FlowStream(copy, num_threads=2)
    stream.push(real_pair_a["pc0"])
    got = stream.push(real_pair_a["pc1"])
    want = flowkit.Estimator(copy, num_threads=2).predict(real_pair_a["pc0"], real_pair_a["pc1"])
    assert np.nanmax(np.abs(got - want)) <= 1e-5


def test_pair_from_another_model_is_refused(model, tmp_path):
    root = Path(__file__).resolve().parents[1] / "models"
    other = root / "zeroflow.onnx"
    if not other.exists():
        pytest.skip(f"shipped model not found at {other}")
    # The cpu test model's pair next to a copy of the shipped model (and the other way round).
    for one_graph, pair_of in ((other, model), (model, other)):
        target = tmp_path / f"x_{one_graph.stem}.onnx"
        shutil.copy(one_graph, target)
        for src, dst in zip(stream_paths(pair_of), stream_paths(target)):
            shutil.copy(src, dst)
        enc, dec = stream_paths(target)
        with pytest.raises(ValueError, match="not exported from") as err:
            FlowStream(target, num_threads=1)
        assert str(enc) in str(err.value) and str(dec) in str(err.value) and str(target) in str(err.value)
        with pytest.raises(ValueError, match="not exported from"):
            flowkit.Estimator(target, num_threads=1).stream()
        # Naming the files explicitly next to a model path is checked the same way.
        with pytest.raises(ValueError, match="not exported from"):
            FlowStream(target, encoder=enc, decoder=dec, num_threads=1)


@pytest.mark.parametrize("name", ["zeroflow", "zeroflow_ensemble"])
def test_shipped_pairs_load_with_their_own_models(name):
    path = Path(__file__).resolve().parents[1] / "models" / f"{name}.onnx"
    if not all(p.exists() for p in (path, *stream_paths(path))):
        pytest.skip(f"shipped model or its streaming pair not found next to {path}")
    stream = flowkit.Estimator(path, num_threads=1).stream()
    assert isinstance(stream, FlowStream) and stream.meta.name == name


def test_shipped_ensemble_pair_is_refused_for_the_single_model(tmp_path):
    root = Path(__file__).resolve().parents[1] / "models"
    single, ensemble = root / "zeroflow.onnx", root / "zeroflow_ensemble.onnx"
    if not all(p.exists() for p in (single, *stream_paths(ensemble))):
        pytest.skip("shipped models not found")
    target = tmp_path / "zeroflow.onnx"
    shutil.copy(single, target)
    for src, dst in zip(stream_paths(ensemble), stream_paths(target)):
        shutil.copy(src, dst)
    with pytest.raises(ValueError, match=r"not exported from.*zeroflow_ensemble"):
        FlowStream(target, num_threads=1)


def _stream_vs_estimator(path, frames) -> float:
    """Max abs difference (m) between FlowStream and Estimator.predict over consecutive pairs of ``frames``."""
    stream = FlowStream(path, num_threads=1)
    est = flowkit.Estimator(path, num_threads=1)
    assert stream.push(frames[0]) is None
    return max(float(np.nanmax(np.abs(stream.push(frames[k]) - est.predict(frames[k - 1], frames[k]))))
               for k in range(1, len(frames)))


def test_cli_export_stream_from_an_exported_file(model, tmp_path, capsys):
    from flowkit.cli import main
    from flowkit.sim.pairs import common_frame_sequence

    copy = tmp_path / "random.onnx"
    shutil.copy(model, copy)  # the one-graph file alone: the pair is written next to it
    assert main(["export-stream", str(copy)]) == 0
    enc, dec = stream_paths(copy)
    assert enc.is_file() and dec.is_file()
    assert f"wrote {enc} and {dec}" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([copy.name, enc.name, dec.name])  # no temporary left
    assert _stream_vs_estimator(copy, common_frame_sequence(3, seed=4)) <= 1e-4


def test_cli_export_stream_from_a_checkpoint(tmp_path):
    torch = pytest.importorskip("torch")
    from model_fixtures import tiny_config

    from flowkit.cli import main
    from flowkit.sim.pairs import common_frame_sequence
    from flowkit.train.export import export
    from flowkit.train.student import FastFlow3D

    torch.manual_seed(3)
    student = FastFlow3D(tiny_config()).eval()
    ckpt = tmp_path / "student.pt"
    torch.save({"student": student.cfg.to_dict(), "model": student.state_dict()}, ckpt)  # as train_loop stores it
    path = tmp_path / "tiny.onnx"
    export(student, path)
    assert main(["export-stream", str(ckpt), "-o", str(path)]) == 0
    assert _stream_vs_estimator(path, common_frame_sequence(3, seed=8)) <= 1e-4


def test_cli_export_stream_bad_usage_exits_2_and_writes_nothing(model, tmp_path, capsys):
    pytest.importorskip("torch")
    from flowkit.cli import main

    copy = tmp_path / "m.onnx"
    shutil.copy(model, copy)
    cases = [
        ([str(copy), "-o", str(tmp_path / "other.onnx")], "leave out -o"),
        (["cpu"], "-o/--output is required"),
        ([str(tmp_path / "missing.onnx")], "not found"),
        ([str(tmp_path / "missing.pt"), "-o", str(tmp_path / "x.onnx")], "not a config name"),
        (["cpu", "-o", str(tmp_path)], "is a directory"),
    ]
    for argv, message in cases:
        assert main(["export-stream", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("flowkit export-stream: error:") and message in err, (argv, err)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["export-stream", str(bad), "-o", str(tmp_path / "y.onnx")]) == 2
    assert "not a flowkit checkpoint" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.pt", "m.onnx"]
