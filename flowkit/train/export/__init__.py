"""Export FastFlow3D students (or ensembles of them) to self-describing ONNX files.

- :mod:`flowkit.train.export.onnx`: :func:`export`, the one-graph model with its
  flowkit metadata and its torch/onnxruntime check (:func:`parity`);
- :mod:`flowkit.train.export.stream`: :func:`export_stream` / :func:`export_from_onnx`,
  the streaming pair (``X.encoder.onnx``, ``X.decoder.onnx``) of a model, from its
  weights or from its exported file (``flowkit export-stream`` on the command line);
- :mod:`flowkit.train.export.random`: :func:`export_random`, random-weight students
  for benchmarks and tests.

Before this package the first two were ``flowkit.train.export_onnx`` (with
``export_random``) and ``flowkit.train.export_stream``; those names still work for
one release, with a DeprecationWarning (:mod:`flowkit._moved`).
"""
from flowkit.train.export.onnx import DEFAULT_TOLERANCE, OPSET, export, parity
from flowkit.train.export.random import export_random
from flowkit.train.export.stream import (
    export_from_onnx,
    export_stream,
    load_student,
    student_from_checkpoint,
    weights_fingerprint,
)

__all__ = [
    "DEFAULT_TOLERANCE", "OPSET", "export", "export_from_onnx", "export_random", "export_stream",
    "load_student", "parity", "student_from_checkpoint", "weights_fingerprint",
]
