"""The dense-GEMM yardstick: 4 GFLOP of float32 matrix product, timed beside every method.

A benchmark figure in milliseconds moves with the machine and its load; the same figure divided
by the time this machine takes for a fixed amount of dense float32 arithmetic, measured in the
same run on the same threads, does not move much. The product runs through onnxruntime (its MatMul
is the MLAS kernel that also runs the network's convolutions), in a session opened like the
model's, so the ratio says how far predict is from the arithmetic peak the runtime can reach.
Building the one-node graph needs the ``onnx`` package (the ``train`` extra).
"""
from __future__ import annotations

import numpy as np

GFLOP = 4.0


def gemm_size(gflop: float = GFLOP) -> int:
    """The side n of the square product whose 2 n^3 floating-point operations are closest to ``gflop`` GFLOP."""
    return int(round((gflop * 1e9 / 2) ** (1 / 3)))


def gemm_call(threads: int | None, gflop: float = GFLOP):
    """``(call, flops)``: ``call()`` runs one (n, n) @ (n, n) float32 product through onnxruntime on
    ``threads`` intra-op threads, on standard-normal inputs drawn with seed 0; ``flops`` is its 2 n^3.
    Raises ImportError without ``onnx``."""
    import onnx
    from onnx import TensorProto, helper

    from flowkit.runtime.session import open_session

    n = gemm_size(gflop)
    shape = [n, n]
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["c"])], "gemm_yardstick",
        [helper.make_tensor_value_info("a", TensorProto.FLOAT, shape),
         helper.make_tensor_value_info("b", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, shape)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = min(model.ir_version, 8)  # readable by every onnxruntime flowkit supports
    onnx.checker.check_model(model)
    session = open_session(model, num_threads=threads, what="GEMM yardstick")
    rng = np.random.default_rng(0)
    feeds = {"a": rng.standard_normal(shape, dtype=np.float32), "b": rng.standard_normal(shape, dtype=np.float32)}
    return (lambda: session.run(None, feeds)[0]), 2 * n ** 3
