"""flowkit: CPU scene flow for point clouds.

Public API (imported lazily so that ``import flowkit`` stays light and never
imports torch):

- :class:`flowkit.Estimator` - ONNX FastFlow3D runtime, ``predict(pc_t, pc_t1)``
- :class:`flowkit.TrackFlow` - detector + Kalman tracking -> rigid per-point flow
- :class:`flowkit.RefineConfig` - settings of ``Estimator(refine=...)``, the rigid refinement
  of moving clusters (:mod:`flowkit.refine`)
- :class:`flowkit.GateConfig` - settings of ``Estimator(static_gate=...)``, which zeroes motion
  the next cloud does not support (:mod:`flowkit.gate`)
- :mod:`flowkit.metrics`, :mod:`flowkit.baselines`, :mod:`flowkit.io`,
  :mod:`flowkit.sim`, :mod:`flowkit.egomotion`, :mod:`flowkit.ground`
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "Estimator": ("flowkit.estimator", "Estimator"),
    "TrackFlow": ("flowkit.trackflow", "TrackFlow"),
    "RefineConfig": ("flowkit.refine", "RefineConfig"),
    "GateConfig": ("flowkit.gate", "GateConfig"),
}
_SUBMODULES = {"metrics", "evaluation", "baselines", "io", "sim", "egomotion", "ground", "geometry", "preprocess", "viz", "trackflow", "refine", "gate", "real_checks"}

__all__ = ["__version__", *_LAZY, *sorted(_SUBMODULES)]


def __getattr__(name):
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        value = importlib.import_module(f"flowkit.{name}")
        globals()[name] = value
        return value
    raise AttributeError(f"module 'flowkit' has no attribute {name!r}")
