"""The one registry of named scene-flow methods that commands, benchmarks and the distillation
pipeline compare.

Every method is built as ``f(pc_t, pc_t1, *, ego_motion=None) -> (N, 3) float32 flow`` in the
Argoverse 2 convention, the signature of :meth:`flowkit.Estimator.predict`. A table that prints
"nearest neighbour" or "TrackFlow" gets it from here, so every table means the same method by
the same name.

- :data:`METHODS`: the baselines, by key (``zero``, ``nn``, ``icp``, ``trackflow``, ``nsfp``);
- :func:`build`: one of them, with the thread count and whether the data still holds its ground;
- :func:`model`: a flowkit ONNX model, with or without the runtime's steps after the network.

NSFP is a fit of a small network per pair, written with torch in the training package. Its entry
names its builder by module path, so this module (and everything that imports it) stays free of
torch and of ``flowkit.train`` until NSFP is asked for.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass

NSFP_ITERATIONS = 20  # the fixed budget of the NSFP baseline (no early stop), for timing tables


@dataclass(frozen=True)
class Method:
    """A registered method.

    Parameters
    ----------
    label : str
        The row name tables print.
    builder : str
        ``"module:function"``; ``function(threads=..., ground_removed=..., **options)`` returns the
        method.
    extra : str or None
        The pip extra it needs (``pip install 'flowkit[EXTRA]'``), None for the core install.
    summary : str
        One line on what it does.
    """

    label: str
    builder: str
    extra: str | None
    summary: str


METHODS = {
    "zero": Method("zero flow", "flowkit.eval.methods:_zero", None, "ego motion only: nothing moves"),
    "nn": Method("nearest neighbour", "flowkit.eval.methods:_nn", None,
                 "each point to its nearest non-ground neighbour in pc_t1, matches over 2 m dropped"),
    "icp": Method("ICP", "flowkit.eval.methods:_icp", None, "one rigid transform for the whole scene"),
    "trackflow": Method("TrackFlow", "flowkit.eval.methods:_trackflow", "trackflow",
                        "geometric detector, Kalman tracking, rigid flow per box"),
    "nsfp": Method("NSFP", "flowkit.train.teachers.nsfp:baseline_method", "train",
                   f"neural scene flow prior, fitted per pair ({NSFP_ITERATIONS} steps by default)"),
}


def build(key: str, *, threads: int = 2, ground_removed: bool = False, **options):
    """The method registered as ``key``.

    ``ground_removed``: the clouds hold no ground (such as the labelled real pair), so methods
    with a ground filter are built without it. ``options`` go to the method's builder (NSFP:
    ``iterations``).
    """
    if key not in METHODS:
        raise ValueError(f"unknown method {key!r}; choose from {', '.join(METHODS)}")
    module, _, name = METHODS[key].builder.partition(":")
    try:
        fn = getattr(importlib.import_module(module), name)
    except ImportError as exc:
        extra = METHODS[key].extra
        raise ImportError(f"method {key!r} needs pip install 'flowkit[{extra}]' ({exc})") from exc
    return fn(threads=threads, ground_removed=ground_removed, **options)


def label(key: str) -> str:
    """The row name of method ``key``."""
    return METHODS[key].label


def model(path, *, threads: int = 2, refine=True, static_gate=True, ground_removed: bool = False):
    """``predict`` of the flowkit ONNX model ``path`` (``refine=False, static_gate=False``: the
    network alone)."""
    from flowkit.runtime.estimator import Estimator

    return Estimator(path, num_threads=threads, refine=refine, static_gate=static_gate,
                     remove_ground=False if ground_removed else None).predict


def _without_ground_filter(fn, ground_removed: bool):
    if not ground_removed:
        return fn

    def method(pc_t, pc_t1, *, ego_motion=None):
        return fn(pc_t, pc_t1, ego_motion=ego_motion, remove_ground=False)

    method.__name__ = fn.__name__
    return method


def _zero(threads: int = 2, ground_removed: bool = False):
    from flowkit.eval.baselines import zero_flow
    return zero_flow


def _nn(threads: int = 2, ground_removed: bool = False):
    from flowkit.eval.baselines import nearest_neighbor_flow
    return _without_ground_filter(nearest_neighbor_flow, ground_removed)


def _icp(threads: int = 2, ground_removed: bool = False):
    from flowkit.eval.baselines import icp_flow
    return _without_ground_filter(icp_flow, ground_removed)


def _trackflow(threads: int = 2, ground_removed: bool = False):
    from flowkit.trackflow import GeometricDetector, TrackFlow
    return TrackFlow(GeometricDetector(remove_ground=not ground_removed)).predict
