"""The one place flowkit opens an onnxruntime session, and its one thread-count rule.

Every graph flowkit runs (the one-graph model, the streaming encoder and decoder, an ONNX
detector, the export checks) is opened here, so they all get the same CPU settings:

- full graph optimization, sequential execution, one inter-op thread;
- no memory pattern: onnxruntime's plan of one run's allocations, reused when the next run has
  the same input shapes, which point clouds never have; without it the peak memory of a
  ``predict`` is lower and it runs no slower;
- ``num_threads`` intra-op threads (None: onnxruntime's default, the physical cores);
- idle workers do not spin unless asked: ``predict`` runs numpy stages (ground, voxelize, the
  steps after the network) between network runs on the same cores, and a spinning worker takes
  the core those stages need;
- onnxruntime logs nothing to the host's stderr: its errors reach the caller as exceptions.
"""
from __future__ import annotations

import os

import numpy as np

MAX_THREADS = 1024


def check_threads(num_threads, name: str = "num_threads") -> int | None:
    """None, or a whole number from 1 to :data:`MAX_THREADS`; nothing is coerced (``"2"``, ``2.7``,
    ``True`` are refused). Raises ValueError naming ``name``."""
    if num_threads is None:
        return None
    if (isinstance(num_threads, (bool, np.bool_)) or not isinstance(num_threads, (int, np.integer))
            or not 1 <= num_threads <= MAX_THREADS):
        raise ValueError(f"{name} must be None or a whole number from 1 to {MAX_THREADS}, got {num_threads!r} "
                         f"({type(num_threads).__name__})")
    return int(num_threads)


def session_options(num_threads: int | None = None, *, allow_spinning: bool = False, optimize: bool = True):
    """The onnxruntime SessionOptions of every flowkit session (see the module docstring).

    ``optimize=False`` skips graph optimization: for a session that only reads a file's metadata,
    which then opens several times faster.
    """
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimize
                                   else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.intra_op_num_threads = int(check_threads(num_threads) or 0)  # 0: onnxruntime's default
    so.inter_op_num_threads = 1
    so.enable_mem_pattern = False  # see the module docstring
    so.log_severity_level = 4
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
    return so


def open_session(model, *, num_threads: int | None = None, allow_spinning: bool = False, optimize: bool = True,
                 what: str = "model"):
    """An onnxruntime CPU session for ``model``: a path, the bytes of an ONNX file, or an
    ``onnx.ModelProto``.

    Raises FileNotFoundError for a missing file and ValueError (naming ``what`` and the file) for
    a folder or a file onnxruntime cannot read.
    """
    import onnxruntime as ort

    options = session_options(num_threads, allow_spinning=allow_spinning, optimize=optimize)
    if hasattr(model, "SerializeToString"):  # an onnx.ModelProto
        model = model.SerializeToString()
    if isinstance(model, (bytes, bytearray)):
        source, label = bytes(model), f"the {what} given as bytes"
    else:
        source = label = os.fspath(model)
        if not os.path.exists(source):
            raise FileNotFoundError(f"{what} file not found: {source}")
        if not os.path.isfile(source):
            raise ValueError(f"{what} path is not a file: {source}")
    try:
        return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own types (InvalidProtobuf, Fail, ...)
        raise ValueError(f"{label} is not a readable ONNX model: {exc}") from None


def check_graph(run, grid, path) -> None:
    """Run a model once on the first and the last pillar of its metadata's grid.

    ``run(xyz)`` gives the network's (N, 3) flow of an (N, 3) cloud paired with itself. A graph
    built for a smaller grid than its metadata describes would otherwise load and then fail
    inside onnxruntime on the first real cloud; this names the file at load instead.
    """
    sx, sy = grid.pillar_size
    z = 0.5 * (grid.z_range[0] + grid.z_range[1])
    corners = np.array([[grid.x_range[0] + sx / 2, grid.y_range[0] + sy / 2, z],
                        [grid.x_range[1] - sx / 2, grid.y_range[1] - sy / 2, z]], np.float32)
    try:
        out = run(corners)
    except Exception as exc:  # onnxruntime's own error types
        raise ValueError(f"{path}: the network does not run on the {grid.nx}x{grid.ny}-pillar grid its flowkit "
                         f"metadata describes (graph and metadata disagree): {exc}") from None
    if getattr(out, "shape", None) != (2, 3):
        raise ValueError(f"{path}: the network returned shape {getattr(out, 'shape', None)} for 2 points, "
                         "expected (2, 3) (graph and metadata disagree)")


def custom_metadata(session) -> dict:
    """The ``metadata_props`` of a session's model, as a dict."""
    return dict(session.get_modelmeta().custom_metadata_map)
