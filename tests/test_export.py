"""ONNX export: one self-describing file, dynamic sizes, no reduction scatter, torch parity."""
from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from model_fixtures import tiny_config  # noqa: E402

from flowkit.runtime import model_meta  # noqa: E402
from flowkit.runtime import preprocess as pp  # noqa: E402
from flowkit.train.export import export, parity  # noqa: E402
from flowkit.train.student import CONFIGS, FastFlow3D  # noqa: E402

torch.set_num_threads(1)


def _pair(n, seed):
    rng = np.random.default_rng(seed)
    a = np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(-2, 2, n)].astype(np.float32)
    return a, a + rng.normal(0, 0.1, a.shape).astype(np.float32)


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    torch.manual_seed(0)
    model = FastFlow3D(tiny_config())
    path = tmp_path_factory.mktemp("export") / "tiny.onnx"
    meta = export(model, path, training_summary={"data": "none", "epochs": 0}, verify_with=_pair(1500, 1))
    return model, path, meta


def test_metadata_describes_the_model(tiny_export):
    model, path, meta = tiny_export
    proto = onnx.load(path)
    stored = {p.key: p.value for p in proto.metadata_props}
    loaded = json.loads(stored[model_meta.METADATA_KEY])
    assert loaded == json.loads(model_meta.dumps(meta))
    assert loaded["format"] == model_meta.FORMAT and loaded["format_version"] == model_meta.FORMAT_VERSION
    assert loaded["model"]["name"] == "tiny" and loaded["model"]["config"] == model.cfg.to_dict()
    assert pp.Grid.from_dict(loaded["grid"]) == model.cfg.grid
    assert loaded["features"]["layout"] == list(pp.FEATURE_LAYOUT)
    assert loaded["preprocessing"] == {"ego_compensated": True, "ground_removed": True,
                                       "ground_method": "flowkit.runtime.ground.ground_mask"}
    assert loaded["training"] == {"data": "none", "epochs": 0}
    assert loaded["export_check"]["max_abs_diff_m"] <= 1e-4
    assert model_meta.read(path) == meta


def test_graph_has_dynamic_sizes_and_no_reduction_scatter(tiny_export):
    _, path, _ = tiny_export
    proto = onnx.load(path)
    for node in proto.graph.node:
        assert node.op_type not in ("ScatterElements", "Scatter", "ScatterReduce"), node.op_type
        if node.op_type == "ScatterND":
            attrs = {a.name: a for a in node.attribute}
            assert "reduction" not in attrs or attrs["reduction"].s in (b"", b"none")
    dims = {i.name: i.type.tensor_type.shape.dim[0] for i in proto.graph.input}
    assert all(d.dim_param for d in dims.values())  # symbolic, not fixed sizes
    assert [i.name for i in proto.graph.input] == list(pp.INPUT_NAMES)


def test_parity_on_other_sizes_than_traced(tiny_export):
    model, path, _ = tiny_export
    for n, seed in ((700, 3), (5000, 4)):
        pair = pp.prepare_pair(*_pair(n, seed), model.cfg.grid, remove_ground=False)
        assert parity(model, path, pair, num_threads=1) <= 1e-4


def test_failed_check_leaves_no_file(tmp_path):
    model = FastFlow3D(tiny_config())
    target = tmp_path / "bad.onnx"
    with pytest.raises(RuntimeError, match="export check failed"):
        export(model, target, verify_with=_pair(500, 0), tolerance=-1.0)
    assert list(tmp_path.iterdir()) == []


def test_cpu_config_parity_on_real_pair(real_pair_a, tmp_path):
    torch.manual_seed(0)
    model = FastFlow3D(CONFIGS["cpu"])
    path = tmp_path / "cpu.onnx"
    meta = export(model, path, verify_with=(real_pair_a["pc0"], real_pair_a["pc1"]))
    check = meta.export_check
    assert check["max_abs_diff_m"] <= 1e-4 and check["num_points"] > 50_000


def test_metadata_validation_names_the_problem(tiny_export):
    _, _, meta = tiny_export
    meta = meta.to_dict()
    bad = dict(meta, format_version=99)
    with pytest.raises(ValueError, match="format_version 99"):
        model_meta.validate(bad)
    with pytest.raises(ValueError, match="lacks"):
        model_meta.validate({k: v for k, v in meta.items() if k != "grid"})
    with pytest.raises(ValueError, match="not valid JSON"):
        model_meta.loads("{oops")
    with pytest.raises(ValueError, match="not a flowkit model"):
        model_meta.from_custom_map({}, "x.onnx")


def test_export_checks_itself_without_verify_with(tmp_path):
    torch.manual_seed(0)
    model = FastFlow3D(tiny_config())
    meta = export(model, tmp_path / "ok.onnx")
    check = meta.export_check
    assert check["data"] == "synthetic" and check["num_points"] > 0 and check["max_abs_diff_m"] <= 1e-4
    assert model_meta.read(tmp_path / "ok.onnx").export_check == check
    with pytest.raises(RuntimeError, match="export check failed"):
        export(model, tmp_path / "bad.onnx", tolerance=-1.0)
    assert not (tmp_path / "bad.onnx").exists()


def _broken(meta, path, value):
    """Copy of ``meta`` with the entry at ``path`` (tuple of keys) replaced by ``value``."""
    out = json.loads(model_meta.dumps(meta))
    node = out
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return out


@pytest.mark.parametrize("path, value", [
    (("model",), "FastFlow3D"),
    (("model",), {"architecture": "FastFlow3D"}),
    (("model", "name"), 7),
    (("model", "architecture"), "PointNet"),
    (("grid",), "big"),
    (("grid",), {"x_range": [0, 1]}),
    (("features",), ["x", "y"]),
    (("features", "layout"), 5),
    (("inputs",), 5),
    (("outputs",), None),
    (("preprocessing",), None),
    (("preprocessing",), ["ego_compensated"]),
    (("training",), "none"),
    (("export_check",), "ok"),
])
def test_malformed_metadata_is_a_value_error(tiny_export, path, value):
    _, _, meta = tiny_export
    bad = _broken(meta, path, value)
    with pytest.raises(ValueError, match=path[0]):
        model_meta.validate(bad)
    with pytest.raises(ValueError):
        model_meta.loads(json.dumps(bad))


def test_exported_file_gets_umask_permissions(tiny_export):
    import os
    import stat

    _, path, _ = tiny_export
    mask = os.umask(0o022)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o666 & ~mask
    assert [p.name for p in path.parent.iterdir()] == [path.name]


@pytest.mark.parametrize("old, new, names", [
    ("flowkit.train.export_onnx", "flowkit.train.export", ("export", "parity", "export_random", "OPSET")),
    ("flowkit.train.export_stream", "flowkit.train.export.stream",
     ("export_stream", "export_from_onnx", "load_student", "student_from_checkpoint")),
])
def test_old_export_module_paths_forward_with_a_warning(old, new, names):
    import importlib
    import sys

    sys.modules.pop(old, None)  # a forwarded module warns when it is imported, once per process
    with pytest.warns(DeprecationWarning, match=f"{old} moved to {new}"):
        module = importlib.import_module(old)
    assert module is importlib.import_module(new)
    assert all(hasattr(module, name) for name in names)


def test_student_from_onnx_is_the_exported_student(tiny_export, tmp_path):
    from flowkit.train.export.weights import student_from_onnx
    from flowkit.train.student import to_tensors

    model, path, meta = tiny_export
    back = student_from_onnx(path)
    assert isinstance(back, FastFlow3D) and not back.training and back.cfg == model.cfg
    pair = pp.prepare_pair(*_pair(3000, 5), model.cfg.grid, remove_ground=False)
    assert parity(back, path, pair) <= 1e-4
    with torch.no_grad():
        want = model.eval()(**to_tensors(pair.arrays()))
        got = back(**to_tensors(pair.arrays()))
    assert float((got - want).abs().max()) <= 1e-5
    # A file whose metadata names another network than its graph holds is refused, naming the file.
    proto = onnx.load(str(path))
    model_meta.write(proto, meta.replace(config=CONFIGS["cpu"].to_dict()))
    other = tmp_path / "other.onnx"
    onnx.save(proto, str(other))
    with pytest.raises(ValueError, match="other.onnx"):
        student_from_onnx(other)


def test_student_from_onnx_of_an_ensemble(tmp_path):
    from flowkit.train.export.weights import student_from_onnx
    from flowkit.train.student import StudentEnsemble

    torch.manual_seed(1)
    ensemble = StudentEnsemble([FastFlow3D(tiny_config()) for _ in range(2)])
    path = tmp_path / "pair.onnx"
    export(ensemble, path)
    back = student_from_onnx(path)
    assert isinstance(back, StudentEnsemble) and len(back.members) == 2
    assert parity(back, path, pp.prepare_pair(*_pair(2000, 3), tiny_config().grid, remove_ground=False)) <= 1e-4
