"""StudentEnsemble: the mean of several students as one ONNX graph, through export, Estimator and FlowStream."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

import flowkit  # noqa: E402
from flowkit.runtime import model_meta  # noqa: E402
from flowkit.runtime.stream import FlowStream  # noqa: E402
from flowkit.sim.pairs import common_frame_sequence  # noqa: E402
from flowkit.train.export import (  # noqa: E402
    export,  # noqa: E402
    export_from_onnx,
    export_stream,
)
from flowkit.train.student import (  # noqa: E402
    CONFIGS,
    FastFlow3D,
    StudentEnsemble,
    count_macs,
    count_parameters,
    members_of,
    to_tensors,
)


def _student(seed: int, name: str = "cpu") -> FastFlow3D:
    from flowkit.train.export.weights import _randomize

    torch.manual_seed(seed)
    # BatchNorm varied like a trained student's: fresh ones/zeros would be equal across members
    # and share one initializer in the exported graph, which no trained pair does.
    return _randomize(FastFlow3D(CONFIGS[name]), seed=seed)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Two random students exported alone and as their ensemble (with its streaming pair)."""
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("ensemble")
    a, b = _student(1), _student(2)
    paths = {"a": folder / "a.onnx", "b": folder / "b.onnx", "ab": folder / "ab.onnx"}
    export(a, paths["a"])
    export(b, paths["b"])
    export(StudentEnsemble([a, b]), paths["ab"])
    export_stream(StudentEnsemble([a, b]), paths["ab"])
    return paths


def test_ensemble_graph_is_the_mean_of_its_members(files):
    frames = common_frame_sequence(2, seed=5)
    # The network alone: the gate and the refinement would work on the mean motion, not each member's.
    one = {k: flowkit.Estimator(p, num_threads=1, static_gate=False, refine=False).predict(*frames)
           for k, p in files.items()}
    want = (one["a"] + one["b"]) / 2
    assert np.nanmax(np.abs(one["ab"] - want)) <= 1e-5
    assert np.nanmax(np.abs(one["a"] - one["b"])) > 1e-3  # the members differ, so the mean is not trivial
    meta = model_meta.read(files["ab"])
    assert meta.members == 2
    assert "members" not in model_meta.read(files["a"]).to_dict()["model"]  # single students keep the old metadata


def test_ensemble_streams_like_its_one_graph_model(files, tmp_path):
    frames = common_frame_sequence(3, seed=6)
    est = flowkit.Estimator(files["ab"], num_threads=1)
    stream = FlowStream(files["ab"], num_threads=1)
    outs = [stream.push(pc) for pc in frames]
    for k in (1, 2):
        assert np.nanmax(np.abs(outs[k] - est.predict(frames[k - 1], frames[k]))) <= 1e-5
    # The streaming pair can also be rebuilt from the exported file alone.
    import shutil

    copy = tmp_path / "shipped.onnx"
    shutil.copy(files["ab"], copy)
    export_from_onnx(copy)
    again = FlowStream(copy, num_threads=1)
    again.push(frames[0])
    assert np.nanmax(np.abs(again.push(frames[1]) - outs[1])) <= 1e-5


def test_ensemble_size_and_checks():
    a, b = _student(1), _student(2)
    ens = StudentEnsemble([a, b])
    assert members_of(ens) == [a, b] and members_of(a) == [a]
    assert count_parameters(ens) == 2 * count_parameters(a)
    from flowkit.runtime.preprocess import prepare_pair

    frames = common_frame_sequence(2, seed=7)
    inputs = to_tensors(prepare_pair(frames[0], frames[1], CONFIGS["cpu"].grid).arrays())
    assert count_macs(ens, inputs)["total"] == 2 * count_macs(a, inputs)["total"]
    with pytest.raises(ValueError, match="at least 2"):
        StudentEnsemble([a])
    with pytest.raises(ValueError, match="share one config"):
        StudentEnsemble([a, _student(3, "cpu-deep")])
    with pytest.raises(TypeError, match="member 1 must be a FastFlow3D"):
        StudentEnsemble([a, torch.nn.Linear(3, 3)])
    with pytest.raises(TypeError, match="member 0 must be a FastFlow3D, got StudentEnsemble"):
        StudentEnsemble([ens, a])


def test_metadata_members_must_be_a_count(files):
    meta = model_meta.read(files["ab"]).to_dict()
    for bad in (0, -1, 1.5, "2", True):
        broken = {**meta, "model": {**meta["model"], "members": bad}}
        with pytest.raises(ValueError, match="model.members"):
            model_meta.validate(broken)
