"""Export a FastFlow3D student to one self-describing ONNX file.

The file holds the whole network (pillar encoder, per-pillar averaging, scatter
into the BEV canvases, U-Net, per-point head); point and pillar counts are
dynamic axes. Ops used: Gemm/MatMul, CumSum, Gather, ScatterND (unique
indices, no reduction), Conv, Resize. No reduction scatter is needed because
the pillar average is computed from a cumulative sum over pillar-sorted points
(see :mod:`flowkit.runtime.preprocess`).

``export`` always checks itself: it runs torch and onnxruntime on the same pair
(``verify_with`` when given, else the synthetic pair the graph was traced on)
and refuses to leave a file behind when they differ by more than ``tolerance``
metres. The result of that check is stored in the metadata (``export_check``).

The streaming pair of the same network is written by :mod:`flowkit.train.export.stream`;
random-weight students for benchmarks by :mod:`flowkit.train.export.random`.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import torch

from flowkit.fileutil import atomic_write
from flowkit.runtime import model_meta
from flowkit.runtime import preprocess as pp
from flowkit.train.student import FastFlow3D, members_of, to_tensors, with_sparse_decode

OPSET = 17
DEFAULT_TOLERANCE = 1e-4  # metres


class _Graph(torch.nn.Module):
    """The exported signature: exactly the seven input tensors, batch size 1."""

    def __init__(self, model: FastFlow3D):
        super().__init__()
        self.model = model

    def forward(self, points_t, pillar_offsets_t, pillar_cells_t, point_pillars_t,
                points_t1, pillar_offsets_t1, pillar_cells_t1):
        return self.model(points_t, pillar_offsets_t, pillar_cells_t, point_pillars_t,
                          points_t1, pillar_offsets_t1, pillar_cells_t1)


def _dynamic_axes() -> dict:
    axes = {}
    for frame, n in (("t", "n_points_t"), ("t1", "n_points_t1")):
        axes[f"points_{frame}"] = {0: n}
        axes[f"pillar_offsets_{frame}"] = {0: f"n_pillars_{frame}_plus_1"}
        axes[f"pillar_cells_{frame}"] = {0: f"n_pillars_{frame}"}
    axes["point_pillars_t"] = {0: "n_points_t"}
    axes["flow"] = {0: "n_points_t"}
    return axes


def _load_pair(verify_with):
    """(xyz_t, xyz_t1) from an .npz path with pc0/pc1 or a pair of arrays."""
    if isinstance(verify_with, (str, os.PathLike)):
        from flowkit.data.io import load_real_pair

        d = load_real_pair(verify_with)
        return d["pc0"][:, :3], d["pc1"][:, :3], str(verify_with)
    a, b = verify_with
    return np.asarray(a, np.float32)[:, :3], np.asarray(b, np.float32)[:, :3], "arrays"


def _synthetic_pair(grid: pp.Grid, n: int = 2000, seed: int = 0):
    rng = np.random.default_rng(seed)
    lo = np.array([grid.x_range[0], grid.y_range[0], grid.z_range[0]])
    hi = np.array([grid.x_range[1], grid.y_range[1], grid.z_range[1]])
    a = rng.uniform(lo, hi, (n, 3)).astype(np.float32)
    return a, a + rng.normal(0, 0.05, a.shape).astype(np.float32)


def parity(model: FastFlow3D, onnx_path, pair: pp.PairInputs, num_threads: int = 2) -> float:
    """Max abs difference (m) between torch and onnxruntime outputs on one prepared pair."""
    from flowkit.runtime.session import open_session

    # The runtime's session, so the check covers the graph optimizations the runtime applies.
    sess = open_session(onnx_path, num_threads=num_threads)
    arrays = pair.arrays()
    got = sess.run(None, arrays)[0]
    was_training = model.training
    model.eval()
    with torch.no_grad():
        want = model(**to_tensors(arrays)).numpy()
    model.train(was_training)
    if got.shape != want.shape:
        raise RuntimeError(f"onnxruntime output shape {got.shape} != torch {want.shape}")
    return float(np.abs(got - want).max()) if len(got) else 0.0


def export(model: FastFlow3D, path, *, name: str | None = None, training_summary: dict | None = None,
           verify_with=None, tolerance: float = DEFAULT_TOLERANCE,
           ego_compensated: bool = True, ground_removed: bool = True,
           sparse_decode: bool | None = None) -> model_meta.ModelMeta:
    """Write ``model`` (a FastFlow3D or a StudentEnsemble) to ``path`` as ONNX with flowkit metadata; return the metadata.

    ``verify_with``: an .npz path holding ``pc0``/``pc1`` (e.g. the real AV2
    pair) or a ``(pc_t, pc_t1)`` tuple; without it the check runs on the
    synthetic pair the graph is traced on. torch and onnxruntime must agree
    within ``tolerance`` metres, else RuntimeError and no file is written.
    ``training_summary`` is stored as-is (data, epochs, losses, ...).
    ``ego_compensated`` / ``ground_removed`` state what the model expects as
    input; the runtime applies exactly that preprocessing. ``sparse_decode``: True runs the finest
    decoder level at the cells the head reads only (:mod:`flowkit.train.sparse_decode`; the same
    flow, fewer operations), False densely; None (default) chooses by the config
    (:func:`flowkit.train.sparse_decode.pays_off`).
    """
    path = Path(path)
    cfg = model.cfg
    model = with_sparse_decode(model, sparse_decode).eval()
    # Trace on a small synthetic pair: the graph does not depend on the sizes.
    trace_pair = pp.prepare_pair(*_synthetic_pair(cfg.grid), cfg.grid, remove_ground=False)
    args = tuple(to_tensors(trace_pair.arrays())[n] for n in pp.INPUT_NAMES)

    meta = model_meta.build(
        name=name or cfg.name, config=cfg.to_dict(), grid=cfg.grid, training=training_summary,
        ego_compensated=ego_compensated, ground_removed=ground_removed, members=len(members_of(model)),
    )

    def write(tmp):
        graph = _Graph(model).eval()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer warnings about shape ints; shapes are static per config
            torch.onnx.export(
                graph, args, tmp, input_names=list(pp.INPUT_NAMES), output_names=list(model_meta.OUTPUT_NAMES),
                dynamic_axes=_dynamic_axes(), opset_version=OPSET, do_constant_folding=True, dynamo=False,
            )
        if verify_with is not None:
            xyz_t, xyz_t1, label = _load_pair(verify_with)
            pair = pp.prepare_pair(xyz_t, xyz_t1, cfg.grid, remove_ground=ground_removed)
            label = Path(label).name
        else:
            pair, label = trace_pair, "synthetic"
        diff = parity(model, tmp, pair)
        if not diff <= tolerance:
            raise RuntimeError(
                f"export check failed: torch and onnxruntime differ by {diff:.3g} m on {label} "
                f"(tolerance {tolerance:g} m); no file written"
            )
        nonlocal meta
        meta = meta.replace(export_check={"max_abs_diff_m": diff, "data": label,
                                          "num_points": pair.t.num_points, "tolerance_m": tolerance})
        import onnx

        proto = onnx.load(tmp)
        model_meta.write(proto, meta)
        onnx.checker.check_model(proto)
        onnx.save(proto, tmp)

    atomic_write(path, write)  # a reader never sees a half-written model
    return meta


def main(argv=None) -> int:
    """Export a random-weight student of a named config and print its size and export check.

    python -m flowkit.train.export.onnx --config cpu -o /tmp/cpu.onnx --verify-with ../shared/data/real/av2_pair_a.npz
    """
    import argparse
    import json

    from flowkit.train.student import CONFIGS, count_macs, count_parameters

    ap = argparse.ArgumentParser(prog="python -m flowkit.train.export.onnx",
                                 description="Export an untrained FastFlow3D student (random weights) to ONNX.")
    ap.add_argument("--config", choices=sorted(CONFIGS), default="cpu")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--verify-with", default=None, help=".npz with pc0/pc1 for the torch/onnxruntime check")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.manual_seed(args.seed)
    cfg = CONFIGS[args.config]
    model = FastFlow3D(cfg)
    meta = export(model, args.output, verify_with=args.verify_with)
    line = {"config": args.config, "parameters": count_parameters(model), "output": args.output}
    if args.verify_with:
        xyz_t, xyz_t1, _ = _load_pair(args.verify_with)
        pair = pp.prepare_pair(xyz_t, xyz_t1, cfg.grid, remove_ground=meta.ground_removed)
        line["gmac_per_pair"] = round(count_macs(cfg, pair.arrays())["total"] / 1e9, 3)
        line["export_check"] = meta.export_check
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
