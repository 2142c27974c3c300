"""flowkit: CPU scene flow for point clouds.

The public API, imported lazily so that ``import flowkit`` stays light and never imports torch:

- :class:`flowkit.Estimator`: the ONNX FastFlow3D runtime, ``predict(pc_t, pc_t1)``;
- :class:`flowkit.FlowStream`: the same model on a stream of sweeps, each sweep encoded once;
- :class:`flowkit.TrackFlow`: detector + Kalman tracking, rigid flow per point;
- :class:`flowkit.RefineConfig` and :class:`flowkit.GateConfig`: the settings of the steps after
  the network (``Estimator(refine=..., static_gate=...)``);
- :class:`flowkit.ModelMeta`: what a flowkit ONNX file says about itself.

The packages: :mod:`flowkit.runtime` (numpy, onnxruntime and scipy only: what an embedder ships),
:mod:`flowkit.data` (frames, file formats, bags), :mod:`flowkit.eval` (metrics, evaluation,
baselines, pictures), :mod:`flowkit.sim`, :mod:`flowkit.trackflow`, :mod:`flowkit.bench`, and
:mod:`flowkit.train` (torch).
"""
from __future__ import annotations

import importlib

from flowkit import _moved

__version__ = "0.1.0"

_LAZY = {
    "Estimator": ("flowkit.runtime.estimator", "Estimator"),
    "Prediction": ("flowkit.runtime.estimator", "Prediction"),
    "FlowStream": ("flowkit.runtime.stream", "FlowStream"),
    "TrackFlow": ("flowkit.trackflow", "TrackFlow"),
    "RefineConfig": ("flowkit.runtime.refine", "RefineConfig"),
    "GateConfig": ("flowkit.runtime.gate", "GateConfig"),
    "ModelMeta": ("flowkit.runtime.model_meta", "ModelMeta"),
}
_PACKAGES = ("runtime", "data", "eval", "sim", "trackflow", "bench")

__all__ = ["__version__", *_LAZY, *_PACKAGES]

_moved.install()


def __getattr__(name):
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
    elif name in _PACKAGES:
        value = importlib.import_module(f"flowkit.{name}")
    elif f"flowkit.{name}" in _moved.MOVED:
        value = _moved.forward(f"flowkit.{name}")
    else:
        raise AttributeError(f"module 'flowkit' has no attribute {name!r}")
    globals()[name] = value
    return value
