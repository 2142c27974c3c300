"""`flowkit predict A B -o flow.npy`."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnx")

from model_fixtures import export_tiny  # noqa: E402

import flowkit  # noqa: E402
from flowkit.cli import main  # noqa: E402
from flowkit.runtime.geometry import transform, yaw_transform  # noqa: E402


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "tiny.onnx"
    export_tiny(path, seed=1)
    return path


@pytest.fixture(scope="module")
def clouds(tmp_path_factory):
    rng = np.random.default_rng(0)
    d = tmp_path_factory.mktemp("clouds")
    a = np.c_[rng.uniform(-40, 40, (3000, 2)), rng.uniform(-2, 1, 3000), rng.uniform(0, 255, 3000)].astype(np.float32)
    b = a.copy()
    b[:, :3] += 0.1
    np.save(d / "a.npy", a)
    np.save(d / "b.npy", b)
    a.tofile(d / "a.bin")  # KITTI layout: float32 x y z intensity
    b.tofile(d / "b.bin")
    np.savez(d / "pair.npz", pc0=a[:, :3], pc1=b[:, :3])
    return d, a, b


def test_predict_npy_matches_the_api(model, clouds, tmp_path):
    d, a, b = clouds
    out = tmp_path / "flow.npy"
    assert main(["predict", str(d / "a.npy"), str(d / "b.npy"), "-o", str(out), "--model", str(model)]) == 0
    flow = np.load(out)
    assert flow.shape == (len(a), 3) and flow.dtype == np.float32
    assert np.array_equal(flow, flowkit.Estimator(model).predict(a, b))


def test_predict_refine_matches_the_api(tmp_path):
    """--no-refine is Estimator(refine=False): on a sim street with movers it changes the flow."""
    pytest.importorskip("scipy")
    from flowkit.eval.evaluation import pairs_from_sim

    shipped = Path(__file__).resolve().parents[1] / "models" / "zeroflow.onnx"
    if not shipped.exists():
        pytest.skip(f"shipped model not found at {shipped}")
    pair = next(iter(pairs_from_sim("test", 1, frames=2)))
    np.save(tmp_path / "a.npy", pair.pc_t)
    np.save(tmp_path / "b.npy", pair.pc_t1)
    np.save(tmp_path / "T.npy", pair.ego_motion)
    out = tmp_path / "flow.npy"
    assert main(["predict", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "-o", str(out), "--model", str(shipped),
                 "--ego-motion", str(tmp_path / "T.npy"), "--no-refine"]) == 0
    want = flowkit.Estimator(shipped, refine=False).predict(pair.pc_t, pair.pc_t1, ego_motion=pair.ego_motion)
    assert np.array_equal(np.load(out), want)
    assert not np.array_equal(want, flowkit.Estimator(shipped).predict(pair.pc_t, pair.pc_t1, ego_motion=pair.ego_motion))


def test_predict_details_file(model, clouds, tmp_path):
    d, a, b = clouds
    det = flowkit.Estimator(model).predict_details(a, b)
    out, extra = tmp_path / "flow.npy", tmp_path / "details.npz"
    args = ["predict", str(d / "a.npy"), str(d / "b.npy"), "-o", str(out), "--model", str(model), "--details", str(extra)]
    assert main(args) == 0
    with np.load(extra) as z:
        for key in ("flow", "ego_flow", "object_flow", "valid", "ground", "in_range", "predicted"):
            assert np.array_equal(z[key], getattr(det, key)), key
        assert np.array_equal(z["ego_motion"], np.eye(4))


def test_predict_kitti_bin_and_npz_keys(model, clouds, tmp_path):
    d, a, b = clouds
    ref = flowkit.Estimator(model).predict(a, b)
    out = tmp_path / "bin.npy"
    assert main(["predict", str(d / "a.bin"), str(d / "b.bin"), "-o", str(out), "--model", str(model)]) == 0
    assert np.array_equal(np.load(out), ref)
    out = tmp_path / "npz.npy"
    args = ["predict", str(d / "pair.npz"), str(d / "pair.npz"), "--key-t", "pc0", "--key-t1", "pc1"]
    assert main(args + ["-o", str(out), "--model", str(model)]) == 0
    assert np.array_equal(np.load(out), ref)


def test_predict_with_ego_motion_file(model, clouds, tmp_path):
    d, a, _ = clouds
    T = yaw_transform(0.1, 2.0, 0.0, 0.0)
    b = transform(T, a[:, :3].astype(np.float64)).astype(np.float32)
    np.save(tmp_path / "b.npy", b)
    np.save(tmp_path / "T.npy", T)
    np.savetxt(tmp_path / "T.txt", T)
    ref = flowkit.Estimator(model).predict(a, b, ego_motion=T)
    for name in ("T.npy", "T.txt"):
        out = tmp_path / f"flow_{name}.npy"
        args = ["predict", str(d / "a.npy"), str(tmp_path / "b.npy"), "-o", str(out), "--model", str(model),
                "--ego-motion", str(tmp_path / name)]
        assert main(args) == 0
        assert np.array_equal(np.load(out), ref)


def test_predict_bad_input_exits_2(model, clouds, tmp_path, capsys):
    d, _, _ = clouds
    out = str(tmp_path / "flow.npy")
    base = [str(d / "a.npy"), str(d / "b.npy"), "-o", out]
    assert main(["predict", *base, "--model", str(tmp_path / "none.onnx")]) == 2
    assert "model file not found" in capsys.readouterr().err
    np.save(tmp_path / "scale.npy", np.diag([2.0, 2.0, 2.0, 1.0]))
    assert main(["predict", *base, "--model", str(model), "--ego-motion", str(tmp_path / "scale.npy")]) == 2
    assert "rigid" in capsys.readouterr().err
    assert main(["predict", str(d / "a.npy"), str(tmp_path / "missing.npy"), "-o", out, "--model", str(model)]) == 2
    assert main(["predict", *base[:2], "-o", str(tmp_path / "flow.txt"), "--model", str(model)]) == 2
    assert "must end in .npy" in capsys.readouterr().err
    assert not (tmp_path / "flow.npy").exists()


@pytest.mark.skipif(shutil.which("flowkit") is None, reason="flowkit console script not installed")
def test_console_script(model, clouds, tmp_path):
    d, a, _ = clouds
    out = tmp_path / "flow.npy"
    res = subprocess.run(["flowkit", "predict", str(d / "a.npy"), str(d / "b.npy"), "-o", str(out),
                          "--model", str(model), "--threads", "1"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert np.load(out).shape == (len(a), 3)


def test_predict_with_malformed_metadata_exits_2(model, clouds, tmp_path, capsys):
    import json

    import onnx

    d, _, _ = clouds
    proto = onnx.load(model)
    for prop in proto.metadata_props:
        if prop.key == "flowkit":
            meta = json.loads(prop.value)
            meta["model"] = "FastFlow3D"  # a string where an object belongs
            prop.value = json.dumps(meta)
    bad = tmp_path / "badmeta.onnx"
    onnx.save(proto, bad)
    args = ["predict", str(d / "a.npy"), str(d / "b.npy"), "-o", str(tmp_path / "f.npy"), "--model", str(bad)]
    assert main(args) == 2
    assert "model" in capsys.readouterr().err


def test_output_files_get_umask_permissions(model, clouds, tmp_path):
    import os
    import stat

    d, _, _ = clouds
    out, extra = tmp_path / "flow.npy", tmp_path / "details.npz"
    old = os.umask(0o022)
    try:
        args = ["predict", str(d / "a.npy"), str(d / "b.npy"), "-o", str(out), "--model", str(model),
                "--details", str(extra)]
        assert main(args) == 0
    finally:
        os.umask(old)
    for path in (out, extra):
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o644, path
    assert sorted(p.name for p in tmp_path.iterdir()) == ["details.npz", "flow.npy"]


def test_same_npz_twice_reads_pc0_then_pc1(model, clouds, tmp_path, capsys):
    d, a, b = clouds
    ref = flowkit.Estimator(model).predict(a[:, :3], b[:, :3])
    out = tmp_path / "flow.npy"
    assert main(["predict", str(d / "pair.npz"), str(d / "pair.npz"), "-o", str(out), "--model", str(model)]) == 0
    assert np.array_equal(np.load(out), ref)
    # One array named twice would be the flow of a cloud to itself: refused.
    for extra in ([], ["--key-t", "pc1", "--key-t1", "pc1"]):
        src = str(d / ("a.npy" if not extra else "pair.npz"))
        assert main(["predict", src, src, "-o", str(out), "--model", str(model), *extra]) == 2
        assert "same array" in capsys.readouterr().err


def test_a_command_that_fails_to_import_fails_alone(monkeypatch, capsys):
    import importlib

    from flowkit import cli

    real = importlib.import_module

    def fake(name, *a, **k):
        if name == "flowkit.commands.predict":
            raise ModuleNotFoundError("No module named 'somedep'", name="somedep")
        return real(name, *a, **k)

    monkeypatch.setattr(cli.importlib, "import_module", fake)
    monkeypatch.setattr(cli, "_command_modules", lambda: iter(["predict"]))
    parser = cli.build_parser()  # must not raise
    assert "predict" in parser.format_help()
    assert cli.main(["predict", "a", "b"]) == 1
    err = capsys.readouterr().err
    assert "predict" in err and "somedep" in err
