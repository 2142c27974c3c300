"""FlowStream on the committed tiny model and its streaming pair (tests/fixtures/random*.onnx): no torch.

tests/test_stream.py checks the same on a larger model it exports with torch; this module is what
the runtime-only install (make test-runtime) runs.
"""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import flowkit
from flowkit.runtime import preprocess as pp
from flowkit.runtime.stream import FlowStream, stream_paths

pytestmark = pytest.mark.runtime

MODEL = Path(__file__).resolve().parent / "fixtures" / "random.onnx"
NETWORK_ONLY = dict(static_gate=False, refine=False)  # the network's output as it is


def _frames(n=4, seed=0):
    """A static street (ground at z = -1.8, walls) and two boxes moving ~1 m per frame, in one frame."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-45, 45, (3000, 2)), rng.normal(-1.8, 0.01, 3000)]
    walls = np.c_[rng.uniform(-40, 40, 800), np.repeat([-12.0, 12.0], 400), rng.uniform(-1.8, 3.0, 800)]
    boxes = [np.c_[rng.uniform(-2, 2, (600, 2)), rng.uniform(-1.5, 0.2, 600)] + c for c in ([5, 3, 0], [-15, -4, 0])]
    out = []
    for k in range(n):
        moving = [b + [1.0 * k, 0.2 * k, 0.0] * np.array(s) for b, s in zip(boxes, ([1, 1, 1], [-1, 1, 1]))]
        cloud = np.concatenate([ground, walls, *moving]) + rng.normal(0, 0.01, (len(ground) + 800 + 1200, 3))
        out.append(cloud[rng.permutation(len(cloud))].astype(np.float32))
    return out


def test_the_fixture_pair_is_there():
    enc, dec = stream_paths(MODEL)
    assert MODEL.is_file() and enc.is_file() and dec.is_file()


@pytest.mark.parametrize("settings", [NETWORK_ONLY, {}], ids=["network", "defaults"])
def test_stream_over_a_sequence_equals_each_pair(settings):
    frames = _frames(4)
    est = flowkit.Estimator(MODEL, num_threads=1, **settings)
    stream = FlowStream(MODEL, num_threads=1, **settings)
    outs = [stream.push_details(pc) for pc in frames]
    assert outs[0] is None and stream.frames == 4
    for k in range(1, 4):
        want = est.predict_details(frames[k - 1], frames[k])
        got = outs[k]
        assert got.flow.shape == (len(frames[k - 1]), 3) and got.flow.dtype == np.float32
        assert np.abs(got.flow - want.flow).max() <= 1e-4
        assert np.array_equal(got.predicted, want.predicted) and np.array_equal(got.ground, want.ground)
        assert np.array_equal(got.in_range, want.in_range) and np.array_equal(got.valid, want.valid)
        if settings is NETWORK_ONLY:
            assert np.abs(want.flow).max() > 1e-3  # not zeros on both sides
    assert {"ground", "voxelize", "encoder", "decoder", "total"} <= set(outs[1].timings_ms)


def test_nan_rows_come_back_as_nan_as_in_predict():
    f0, f1 = _frames(2, seed=1)
    f0[[5, 17, 300]] = [[np.nan, 0, 0], [0, np.inf, 0], [np.nan] * 3]
    f1 = np.concatenate([f1, [[np.nan, np.nan, np.nan]]]).astype(np.float32)
    stream = FlowStream(MODEL, num_threads=1, **NETWORK_ONLY)
    assert stream.push(f0) is None
    got = stream.push_details(f1)
    want = flowkit.Estimator(MODEL, num_threads=1, **NETWORK_ONLY).predict_details(f0, f1)
    assert np.isnan(got.flow[[5, 17, 300]]).all() and not got.valid[[5, 17, 300]].any()
    assert np.array_equal(np.isnan(got.flow), np.isnan(want.flow))
    assert np.nanmax(np.abs(got.flow - want.flow)) <= 1e-4


def test_reset_starts_a_new_stream():
    frames = _frames(4, seed=2)
    est = flowkit.Estimator(MODEL, num_threads=1)
    stream = FlowStream(MODEL, num_threads=1)
    stream.push(frames[0])
    stream.push(frames[1])
    stream.reset()
    assert stream.push(frames[3]) is None  # not the flow of frames[1] -> frames[3]
    assert np.abs(stream.push(frames[2]) - est.predict(frames[3], frames[2])).max() <= 1e-4
    assert stream.frames == 4  # frames pushed, resets included


def test_estimator_stream_gives_the_same_flow_as_predict():
    frames = _frames(3, seed=3)
    est = flowkit.Estimator(MODEL, num_threads=1)
    stream = est.stream()
    assert isinstance(stream, FlowStream) and stream.push(frames[0]) is None
    for k in (1, 2):
        assert np.abs(stream.push(frames[k]) - est.predict(frames[k - 1], frames[k])).max() <= 1e-4


def test_bad_input_names_the_argument():
    stream = FlowStream(MODEL, num_threads=1)
    with pytest.raises(ValueError, match="pc"):
        stream.push(np.zeros((10, 2), np.float32))
    with pytest.raises(ValueError, match="pc"):
        stream.push(np.zeros(10, np.float32))
    with pytest.raises(TypeError, match="pc"):
        stream.push(np.array([["a", "b", "c"]]))
    with pytest.raises(TypeError, match="pc"):
        stream.push(np.zeros((4, 3), bool))
    assert stream.frames == 0  # refused frames are not counted


def test_empty_frame_is_refused_and_the_stream_keeps_its_state():
    f0, f1 = _frames(2, seed=4)
    stream = FlowStream(MODEL, num_threads=1)
    stream.push(f0)
    with pytest.raises(ValueError, match="empty"):
        stream.push(np.zeros((0, 3), np.float32))
    flow = stream.push(f1)
    assert np.abs(flow - flowkit.Estimator(MODEL, num_threads=1).predict(f0, f1)).max() <= 1e-4


def test_a_reused_input_buffer_does_not_change_the_kept_frame():
    f0 = _frames(1, seed=5)[0]
    f1 = f0 + np.float32([30.0, 0.0, 0.0])  # many rows leave the grid: a different in_range
    buf = np.empty_like(f0)
    reused, fresh = FlowStream(MODEL, num_threads=1), FlowStream(MODEL, num_threads=1)
    buf[:] = f0
    reused.push(buf)
    fresh.push(f0.copy())
    buf[:] = f1
    got, want = reused.push_details(buf), fresh.push_details(f1.copy())
    assert np.array_equal(got.in_range, pp.in_range(f0, reused.grid))
    assert not np.array_equal(got.in_range, pp.in_range(f1, reused.grid))
    assert np.array_equal(got.flow, want.flow, equal_nan=True)


@pytest.mark.parametrize("bad", [-1, 0, "2", 2.7, True])
def test_num_threads_is_validated(bad):
    with pytest.raises(ValueError, match=r"num_threads.*" + re.escape(repr(bad))):
        FlowStream(MODEL, num_threads=bad)


def test_missing_or_mismatched_stream_files(tmp_path):
    lone = tmp_path / "lone.onnx"
    shutil.copy(MODEL, lone)
    with pytest.raises(FileNotFoundError, match=r"stream model file not found.*lone\.encoder\.onnx"):
        FlowStream(lone)
    with pytest.raises(FileNotFoundError, match=r"stream model file not found.*lone\.encoder\.onnx"):
        flowkit.Estimator(lone).stream()
    enc, dec = stream_paths(MODEL)
    with pytest.raises(ValueError, match="encoder and a decoder"):
        FlowStream(encoder=dec, decoder=dec)
    with pytest.raises(ValueError, match="encoder and a decoder"):
        FlowStream(encoder=dec, decoder=enc)
    with pytest.raises(ValueError, match="not a streaming graph"):
        FlowStream(encoder=MODEL, decoder=dec)
    with pytest.raises(ValueError, match="model path"):
        FlowStream(encoder=enc)
    # The one-graph Estimator refuses a streaming graph with a clear message.
    with pytest.raises(ValueError, match="inputs"):
        flowkit.Estimator(enc)
    # The pair next to another model's file (other metadata: keeps the ground) is refused.
    other = tmp_path / "keep_ground.onnx"
    shutil.copy(MODEL.with_name("keep_ground.onnx"), other)
    for src, dst in zip((enc, dec), stream_paths(other)):
        shutil.copy(src, dst)
    with pytest.raises(ValueError, match="not exported from"):
        FlowStream(other, num_threads=1)
    with pytest.raises(ValueError, match="not exported from"):
        flowkit.Estimator(other, num_threads=1).stream()
    # The pair alone, without its one-graph file, stands alone.
    alone = FlowStream(encoder=enc, decoder=dec, num_threads=1)
    assert alone.meta.name == flowkit.Estimator(MODEL).name


def test_sessions_do_not_spin_unless_asked():
    from flowkit.runtime.session import session_options

    assert session_options(2).get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert session_options(2, allow_spinning=True).get_session_config_entry("session.intra_op.allow_spinning") == "1"


def test_sessions_plan_no_memory_pattern():
    from flowkit.runtime.session import session_options

    # Clouds never repeat a shape, so a pattern would only hold memory.
    assert session_options(2).enable_mem_pattern is False


def test_num_threads_accepts_none_and_integers():
    for n in (None, 1, np.int64(2)):
        assert FlowStream(MODEL, num_threads=n).frames == 0
