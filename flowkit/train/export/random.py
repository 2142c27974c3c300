"""Random-weight students, exported: for latency/memory benchmarks and tests, where only the architecture matters."""
from __future__ import annotations

from pathlib import Path

import torch

from flowkit.train.export.onnx import export
from flowkit.train.export.stream import export_stream
from flowkit.train.student import FastFlow3D


def export_random(config: str, path, *, stream: bool = False, seed: int = 0) -> Path:
    """Export a FastFlow3D ``config`` (a name in ``flowkit.train.student.CONFIGS``) with random weights to ``path`` (needs torch).

    For latency and memory the weights do not matter, only the architecture.
    BatchNorm statistics are randomized too, so the graph is not degenerate.
    ``stream=True`` also writes the streaming pair next to it.
    """
    torch.manual_seed(seed)
    model = FastFlow3D(config).eval()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    path = Path(path)
    export(model, path, name=f"{config}-random", training_summary={"trained": False, "note": "random weights, for benchmarks/tests"})
    if stream:
        export_stream(model, path)
    return path
