"""The runtime as users install it: ``pip install .`` with no extras (make test-runtime).

With FLOWKIT_RUNTIME_ONLY=1 (set by ``make test-runtime``) these check that the tests run against
that installed copy and not the checkout, that torch is absent, and that the packaged default model
predicts. Elsewhere only the packaging-independent part runs.
"""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest

import flowkit

pytestmark = pytest.mark.runtime

CHECKOUT = Path(__file__).resolve().parents[1]
RUNTIME_ONLY = os.environ.get("FLOWKIT_RUNTIME_ONLY") == "1"
only_installed = pytest.mark.skipif(not RUNTIME_ONLY, reason="FLOWKIT_RUNTIME_ONLY=1 is set by make test-runtime")


def _cloud(seed=0, n=4000):
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-40, 40, (n // 2, 2)), rng.normal(-1.8, 0.02, n // 2)]
    objs = np.c_[rng.uniform(-30, 30, (n // 2, 2)), rng.uniform(-1.5, 1.0, n // 2)]
    return np.concatenate([ground, objs]).astype(np.float32)


@only_installed
def test_flowkit_is_the_installed_copy_not_the_checkout():
    site = Path(sysconfig.get_paths()["purelib"]).resolve()
    where = Path(flowkit.__file__).resolve()
    assert where.is_relative_to(site), f"flowkit imported from {where}, not from {site}"
    assert not where.is_relative_to(CHECKOUT / "flowkit")
    # A fresh interpreter from here finds the same copy (nothing puts the checkout on sys.path).
    done = subprocess.run([sys.executable, "-c", "import flowkit; print(flowkit.__file__)"],
                          capture_output=True, text=True, check=True)
    assert Path(done.stdout.strip()).resolve() == where


@only_installed
def test_no_torch_and_no_extras():
    for name in ("torch", "onnx", "matplotlib", "filterpy", "pyarrow"):
        assert importlib.util.find_spec(name) is None, f"{name} is importable in the runtime-only venv"
    with pytest.raises(ImportError):
        import torch  # noqa: F401


@only_installed
def test_the_packaged_default_model_predicts(monkeypatch, tmp_path):
    from flowkit.runtime import paths

    monkeypatch.delenv(paths.MODEL_ENV, raising=False)
    monkeypatch.chdir(tmp_path)  # no models/zeroflow.onnx under the current directory
    assert paths.CHECKOUT_MODEL is None  # installed: no pyproject.toml above the package
    assert paths.default_model() == paths.PACKAGED_MODEL and paths.PACKAGED_MODEL.is_file()
    est = flowkit.Estimator(num_threads=1)
    assert est.path == paths.PACKAGED_MODEL
    pc_t = _cloud(0)
    pc_t1 = pc_t + np.float32([0.3, 0.0, 0.0])
    flow = est.predict(pc_t, pc_t1)
    assert flow.shape == (len(pc_t), 3) and flow.dtype == np.float32 and np.isfinite(flow).all()
    stream = est.stream()  # the packaged streaming pair
    assert stream.push(pc_t) is None
    assert np.abs(stream.push(pc_t1) - flow).max() <= 1e-4


def test_import_flowkit_does_not_import_torch():
    code = "import sys, flowkit; flowkit.Estimator; flowkit.FlowStream; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          cwd=Path(__file__).resolve().parent)
    assert done.stdout.strip() == "False"
