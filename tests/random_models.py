"""Random-weight model files shared by the speed, stream, quantize, demo and example tests.

Exported once per test process (an export takes seconds) into a temporary
folder, with the streaming pair next to the one-graph file. Latency and the
plumbing do not depend on the weights; tests that compare outputs use the
same file on both sides.
"""
from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

import pytest


@functools.lru_cache(maxsize=None)
def _export(config: str) -> Path:
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from flowkit.train.export import export_random

    folder = Path(tempfile.mkdtemp(prefix=f"flowkit-{config}-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    return export_random(config, folder / f"{config}.onnx", stream=True)


def cpu_model() -> Path:
    """Path of a random-weight ``cpu``-config model (with X.encoder.onnx / X.decoder.onnx beside it)."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    return _export("cpu")
