"""The default-model lookup: $FLOWKIT_MODEL, then ./models/zeroflow.onnx, then the source checkout."""
from __future__ import annotations

import numpy as np

from flowkit import paths
from flowkit.cli import main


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


def test_installed_package_without_a_checkout_looks_in_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.delenv(paths.MODEL_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(paths, "CHECKOUT_MODEL", None)
    assert paths.default_model() == tmp_path / "models" / "zeroflow.onnx"  # missing: the error names it


def test_predict_names_the_missing_default_model(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(paths.MODEL_ENV, str(tmp_path / "absent.onnx"))
    cloud = tmp_path / "c.npy"
    np.save(cloud, np.zeros((4, 3), np.float32))
    assert main(["predict", str(cloud), str(cloud), "-o", str(tmp_path / "f.npy")]) == 2
    assert "absent.onnx" in capsys.readouterr().err
