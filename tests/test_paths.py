"""The default-model lookup: $FLOWKIT_MODEL, ./models/zeroflow.onnx, the source checkout, the package's own copy;
and the wheel that carries that copy."""
from __future__ import annotations

import numpy as np
import pytest

from flowkit.cli import main
from flowkit.runtime import paths


def test_default_model_lookup_order(tmp_path, monkeypatch):
    monkeypatch.delenv(paths.MODEL_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    assert paths.default_model() == paths.CHECKOUT_MODEL  # nothing here: the checkout's copy
    local = tmp_path / "models" / "zeroflow.onnx"
    local.parent.mkdir()
    local.write_bytes(b"x")
    assert paths.default_model() == local  # the working directory's copy wins over the checkout
    monkeypatch.setenv(paths.MODEL_ENV, str(tmp_path / "mine.onnx"))
    assert paths.default_model() == tmp_path / "mine.onnx"  # named, even while missing


def test_installed_package_without_a_checkout_uses_its_own_copy(tmp_path, monkeypatch):
    monkeypatch.delenv(paths.MODEL_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(paths, "CHECKOUT_MODEL", None)
    assert paths.default_model() == paths.PACKAGED_MODEL
    local = tmp_path / "models" / "zeroflow.onnx"
    local.parent.mkdir()
    local.write_bytes(b"x")
    assert paths.default_model() == local  # a model distilled here still wins


def test_pyproject_lists_every_package_on_disk():
    """pyproject.toml lists the packages (flowkit.models is a mapped folder, which find() cannot see):
    a new subpackage must be added there, or a wheel would lack it."""
    from pathlib import Path

    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    root = Path(__file__).resolve().parents[1]
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    on_disk = {".".join(p.parent.relative_to(root).parts) for p in (root / "flowkit").rglob("__init__.py")}
    assert listed == on_disk | {"flowkit.models"}


@pytest.mark.slow
def test_a_built_wheel_predicts_with_its_own_model_from_any_directory(tmp_path):
    """``pip wheel`` then an install without the checkout: Estimator() (and its streaming pair) and
    ``flowkit predict`` with no --model use the model inside the package."""
    import subprocess
    import sys
    from pathlib import Path

    setuptools = pytest.importorskip("setuptools")
    if int(setuptools.__version__.split(".")[0]) < 77:  # pyproject's build requirement, built here without isolation
        pytest.skip(f"setuptools {setuptools.__version__} is older than the build needs")
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(tmp_path / "dist"), str(root)], check=True, capture_output=True)
    wheel = next((tmp_path / "dist").glob("flowkit-*.whl"))
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)
    work = tmp_path / "elsewhere"
    work.mkdir()
    rng = np.random.default_rng(0)
    np.save(work / "a.npy", rng.uniform(-20, 20, (500, 3)).astype(np.float32))
    np.save(work / "b.npy", rng.uniform(-20, 20, (500, 3)).astype(np.float32))
    code = ("import flowkit, numpy as np, pathlib; e = flowkit.Estimator(); "
            "assert pathlib.Path(e.path).is_relative_to(pathlib.Path(flowkit.__file__).parent), e.path; "
            "e.stream(); print(e.predict(np.load('a.npy'), np.load('b.npy')).shape)")
    env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "(500, 3)", out.stderr[-2000:]
    cli = subprocess.run([sys.executable, "-m", "flowkit.cli", "predict", "a.npy", "b.npy", "-o", "f.npy"],
                         cwd=work, env=env, capture_output=True, text=True)
    assert cli.returncode == 0, cli.stderr[-2000:]
    assert np.load(work / "f.npy").shape == (500, 3)



def test_predict_names_the_missing_default_model(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(paths.MODEL_ENV, str(tmp_path / "absent.onnx"))
    cloud = tmp_path / "c.npy"
    np.save(cloud, np.zeros((4, 3), np.float32))
    assert main(["predict", str(cloud), str(cloud), "-o", str(tmp_path / "f.npy")]) == 2
    assert "absent.onnx" in capsys.readouterr().err
