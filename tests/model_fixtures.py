"""Small random-weight flowkit models for tests: the exporter of the committed fixtures in
tests/fixtures/ (see tests/fixtures/make_fixtures.py), and of the odd model a torch test needs."""
from __future__ import annotations

from flowkit.runtime.preprocess import Grid


def tiny_config(pillar: float = 1.6):
    """A FastFlow3D a few thousand parameters big: 64x64 pillars over the standard 102.4 m range."""
    from flowkit.train.student import FastFlow3DConfig

    return FastFlow3DConfig(name="tiny", grid=Grid(pillar_size=(pillar, pillar)), pillar_channels=4,
                            encoder_channels=(8, 8, 8), encoder_blocks=(1, 1, 1), head_hidden=8)


def export_tiny(path, *, seed: int = 0, constant_flow=None, ground_removed: bool = True,
                ego_compensated: bool = True, stream: bool = False):
    """Export a tiny random model; with ``constant_flow`` (3 numbers) the network outputs exactly that.

    ``stream=True`` also writes its streaming pair (X.encoder.onnx, X.decoder.onnx) next to it.
    """
    import torch

    from flowkit.train.export import export, export_stream
    from flowkit.train.student import FastFlow3D

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    model = FastFlow3D(tiny_config())
    if constant_flow is not None:
        last = model.head[-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.copy_(torch.tensor(constant_flow, dtype=torch.float32))
    export(model, path, ground_removed=ground_removed, ego_compensated=ego_compensated)
    if stream:
        export_stream(model, path)
    return model
