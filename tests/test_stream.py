"""FlowStream: the split encoder/decoder graphs give the one-graph Estimator's flow."""
from __future__ import annotations

import re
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


def test_stream_over_a_sequence_equals_each_pair(model):
    from flowkit.sim.pairs import common_frame_sequence

    frames = common_frame_sequence(4, seed=3)
    est = flowkit.Estimator(model, num_threads=2)
    stream = FlowStream(model, num_threads=2)
    outs = [stream.push(pc) for pc in frames]
    assert outs[0] is None and stream.frames == 4
    for k in range(1, 4):
        want = est.predict(frames[k - 1], frames[k])
        assert outs[k].shape == (len(frames[k - 1]), 3)
        assert np.nanmax(np.abs(outs[k] - want)) <= 1e-5
    # reset: the next frame starts a new stream
    stream.reset()
    assert stream.push(frames[0]) is None


def test_empty_frame_is_refused_and_the_stream_keeps_its_state(model, real_pair_a):
    stream = FlowStream(model, num_threads=1)
    stream.push(real_pair_a["pc0"])
    with pytest.raises(ValueError, match="empty"):
        stream.push(np.zeros((0, 3), np.float32))
    flow = stream.push(real_pair_a["pc1"])
    assert flow.shape == (len(real_pair_a["pc0"]), 3)


def test_bad_input_names_the_argument(model):
    stream = FlowStream(model, num_threads=1)
    with pytest.raises(ValueError, match="pc"):
        stream.push(np.zeros((10, 2), np.float32))
    with pytest.raises(TypeError, match="pc"):
        stream.push(np.array([["a", "b", "c"]]))


def test_missing_or_mismatched_stream_files(model, tmp_path):
    lone = tmp_path / "lone.onnx"
    shutil.copy(model, lone)
    with pytest.raises(FileNotFoundError, match="export_stream"):
        FlowStream(lone)
    # A decoder from other weights: same graph, different fingerprint.
    onnx = pytest.importorskip("onnx")
    enc, dec = stream_paths(model)
    proto = onnx.load(str(dec))
    for p in proto.metadata_props:
        if p.key == "flowkit.stream":
            p.value = p.value.replace('"weights": "', '"weights": "0')
    other = tmp_path / "other.decoder.onnx"
    onnx.save(proto, str(other))
    with pytest.raises(ValueError, match="different weights"):
        FlowStream(encoder=enc, decoder=other)
    with pytest.raises(ValueError, match="encoder and a decoder"):
        FlowStream(encoder=dec, decoder=dec)
    # The one-graph Estimator refuses a streaming graph with a clear message.
    with pytest.raises(ValueError, match="inputs"):
        flowkit.Estimator(enc)


def test_stream_pair_from_an_exported_file_alone(model, tmp_path, real_pair_a):
    """The weights of a shipped .onnx are carried into the stream graphs without its checkpoint."""
    pytest.importorskip("torch")
    from flowkit.train.export_stream import export_from_onnx

    copy = tmp_path / "shipped.onnx"
    shutil.copy(model, copy)
    enc, dec = export_from_onnx(copy)
    assert (enc, dec) == stream_paths(copy)
    stream = FlowStream(copy, num_threads=2)
    stream.push(real_pair_a["pc0"])
    got = stream.push(real_pair_a["pc1"])
    want = flowkit.Estimator(copy, num_threads=2).predict(real_pair_a["pc0"], real_pair_a["pc1"])
    assert np.nanmax(np.abs(got - want)) <= 1e-5


def test_estimator_stream_gives_the_same_flow_as_predict(model):
    from flowkit.sim.pairs import common_frame_sequence

    frames = common_frame_sequence(3, seed=5)
    est = flowkit.Estimator(model, num_threads=1)
    stream = est.stream()
    assert isinstance(stream, FlowStream) and stream.push(frames[0]) is None
    for k in (1, 2):
        assert np.nanmax(np.abs(stream.push(frames[k]) - est.predict(frames[k - 1], frames[k]))) <= 1e-5


def test_sessions_do_not_spin_unless_asked():
    from flowkit.runtime.session import session_options

    assert session_options(2).get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert session_options(2, allow_spinning=True).get_session_config_entry("session.intra_op.allow_spinning") == "1"


def test_a_reused_input_buffer_does_not_change_the_kept_frame(model):
    # A driver that refills one buffer per sweep: the previous frame must be what was pushed.
    from flowkit.runtime import preprocess as pp

    rng = np.random.default_rng(7)
    f0 = np.c_[rng.uniform(-40, 40, (5000, 2)), rng.uniform(-1.5, 2.0, 5000)].astype(np.float32)
    f1 = f0 + np.float32([30.0, 0.0, 0.0])  # many rows leave the grid: a different in_range
    buf = np.empty_like(f0)
    reused, fresh = FlowStream(model, num_threads=1), FlowStream(model, num_threads=1)
    buf[:] = f0
    reused.push(buf)
    fresh.push(f0.copy())
    buf[:] = f1
    got = reused.push_details(buf)
    want = fresh.push_details(f1.copy())
    assert np.array_equal(got.in_range, pp.in_range(f0, reused.grid))
    assert not np.array_equal(got.in_range, pp.in_range(f1, reused.grid))
    assert np.array_equal(got.in_range, want.in_range) and np.array_equal(got.flow, want.flow, equal_nan=True)


@pytest.mark.parametrize("bad", [-1, 0, "2", 2.7, True, np.float64(2.0)])
def test_num_threads_is_validated(model, bad):
    # ValueError for every bad value, as the Estimator raises for its num_threads.
    with pytest.raises(ValueError, match=r"num_threads.*" + re.escape(repr(bad))):
        FlowStream(model, num_threads=bad)


def test_num_threads_accepts_none_and_integers(model):
    for n in (None, 1, np.int64(2)):
        assert FlowStream(model, num_threads=n).frames == 0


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
