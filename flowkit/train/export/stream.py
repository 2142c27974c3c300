"""Export a FastFlow3D student as two ONNX graphs for streaming.

FastFlow3D runs the same encoder weights on the pseudo-image of frame t and on
that of frame t+1; the frames only meet in the decoder, which joins the two
feature pyramids by channel concatenation. In a stream every frame is frame
t+1 of one pair and frame t of the next, so its encoder output can be kept and
reused: each new frame then costs one encoder pass instead of two.

This module cuts the network along that seam, without changing the student:

- **encoder** graph, once per frame: ``points, pillar_offsets, pillar_cells``
  (one frame's :class:`flowkit.runtime.preprocess.Voxels`) -> the frame's pyramid
  ``level0`` (pseudo-image, C x H x W), ``level1`` .. ``levelK`` (encoder stages).
- **decoder** graph, once per pair: both pyramids, plus ``points_t``,
  ``pillar_cells_t`` and ``point_pillars_t`` of frame t (for the per-point
  head) -> ``flow`` (N, 3).

The two graphs are :meth:`FastFlow3D.encode_frame
<flowkit.train.student.FastFlow3D.encode_frame>` and :meth:`FastFlow3D.decode
<flowkit.train.student.FastFlow3D.decode>` (``FastFlow3D.forward`` is their
composition; a :class:`~flowkit.train.student.StudentEnsemble` has both too), so
the pair computes what the one-graph model computes; ``tests/test_stream.py``
checks the outputs against it. Each file carries the same flowkit metadata as
the one-graph export plus a ``stream`` entry naming its role and a fingerprint
of the weights, so the runtime (:class:`flowkit.runtime.stream.FlowStream`)
refuses a mismatched pair.

Usage (the ``flowkit export-stream`` command, :mod:`flowkit.commands.export_stream`)::

    flowkit export-stream models/zeroflow.onnx                 # from the exported file
    flowkit export-stream student.pt -o models/zeroflow.onnx   # from a checkpoint

Either writes ``models/zeroflow.encoder.onnx`` and ``models/zeroflow.decoder.onnx``
(the names :class:`~flowkit.runtime.stream.FlowStream` looks for next to a model).
From an exported file the weights are carried over by :func:`export_from_onnx`
and the result is checked against the file itself.
"""
from __future__ import annotations

import hashlib
import json
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flowkit.fileutil import atomic_write
from flowkit.runtime import model_meta
from flowkit.runtime.stream import STREAM_KEY, stream_paths
from flowkit.train.export.onnx import OPSET
from flowkit.train.export.weights import decodes_sparsely, reference_export
from flowkit.train.student import (
    FastFlow3D,
    StudentEnsemble,
    members_of,
    with_sparse_decode,
)

STREAM_FORMAT = 1


class FrameEncoder(nn.Module):
    """One frame's voxels -> its feature pyramid (pseudo-image, then one map per encoder stage): ``encode_frame``."""

    def __init__(self, model: FastFlow3D | StudentEnsemble):
        super().__init__()
        self.model = model

    def forward(self, points, pillar_offsets, pillar_cells):
        return self.model.encode_frame(points, pillar_offsets, pillar_cells)


class PairDecoder(nn.Module):
    """Both frames' pyramids and frame t's points -> flow of frame t's points: ``model.decode``.

    The graph's inputs are flat: the K + 1 levels of t, those of t+1, then
    ``points_t``, ``pillar_cells_t``, ``point_pillars_t``.
    """

    def __init__(self, model: FastFlow3D | StudentEnsemble):
        super().__init__()
        self.model = model
        self.levels = len(members_of(model)[0].unet.encoder) + 1

    def forward(self, *args):
        k = self.levels
        return self.model.decode(args[:k], args[k:2 * k], *args[2 * k:])


def stream_modules(model) -> tuple[nn.Module, nn.Module]:
    """The encoder and decoder wrappers of a student or of an ensemble (same inputs and outputs either way)."""
    return FrameEncoder(model), PairDecoder(model)


def level_names(model, suffix: str = "") -> list[str]:
    """Names of the pyramid tensors: level0 (pseudo-image) .. levelK (last encoder stage)."""
    return [f"level{i}{suffix}" for i in range(len(members_of(model)[0].unet.encoder) + 1)]


def weights_fingerprint(model: nn.Module) -> str:
    """sha256 over the state dict (names, shapes, bytes): ties an encoder file to its decoder."""
    h = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(tensor.shape)).encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def _example_inputs(model: FastFlow3D, seed: int = 0):
    """Small random voxelized pair, only to trace the graphs (the axes are dynamic)."""
    from flowkit.runtime.preprocess import prepare_pair

    rng = np.random.default_rng(seed)
    g = model.cfg.grid
    def cloud(n):
        return np.column_stack([rng.uniform(g.x_range[0] * 0.5, g.x_range[1] * 0.5, n),
                                rng.uniform(g.y_range[0] * 0.5, g.y_range[1] * 0.5, n),
                                rng.uniform(-1.0, 2.0, n)]).astype(np.float32)
    return prepare_pair(cloud(3000), cloud(3100), g, remove_ground=False)


def _base_metadata(model: FastFlow3D, model_path: Path, training: dict | None) -> model_meta.ModelMeta:
    """The one-graph model's flowkit metadata: read from ``model_path`` when it exists, else built.

    Reading it keeps the training summary and preprocessing flags of the shipped
    file; its config must be this model's config.
    """
    if model_path.exists():
        meta = model_meta.read(model_path)
        if meta.config != model.cfg.to_dict() or meta.members != len(members_of(model)):
            raise ValueError(f"{model_path} holds a different model config than the weights being exported")
        return meta
    return model_meta.build(name=model.cfg.name, config=model.cfg.to_dict(), grid=model.cfg.grid, training=training,
                            members=len(members_of(model)))


def _save(onnx_path: Path, meta: model_meta.ModelMeta, role: str, fingerprint: str, levels: int) -> None:
    """Add the flowkit metadata and the ``stream`` entry to the graph at ``onnx_path`` (in place)."""
    import onnx

    proto = onnx.load(str(onnx_path))
    model_meta.write(proto, meta)
    entry = proto.metadata_props.add()
    entry.key = STREAM_KEY
    entry.value = json.dumps({"format": STREAM_FORMAT, "role": role, "weights": fingerprint, "levels": levels})
    onnx.save(proto, str(onnx_path))


def _export(module: nn.Module, args: tuple, path: Path, input_names, output_names, dynamic_axes):
    # The TorchScript exporter, as flowkit.train.export.onnx uses: its dynamic_axes handle the point/pillar axes.
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about shape ints; shapes are static per config
        torch.onnx.export(module, args, str(path), input_names=list(input_names), output_names=list(output_names),
                          dynamic_axes=dynamic_axes, opset_version=OPSET, dynamo=False, do_constant_folding=True)


def export_stream(model: FastFlow3D, model_path, *, training: dict | None = None,
                  verify: bool = True, sparse_decode: bool | None = None) -> tuple[Path, Path]:
    """Write the encoder and decoder graphs of ``model`` next to ``model_path``.

    ``model_path`` names the one-graph model; the files written are
    :func:`flowkit.runtime.stream.stream_paths` of it. When it exists its flowkit
    metadata is copied (and must describe the same config); otherwise it is
    built as :func:`flowkit.train.export.onnx.export` would, with ``training``.
    ``verify`` runs both graphs in onnxruntime against the torch wrappers on a
    small random pair and raises if they differ by more than 1e-4 (then
    nothing is written). Each file is written atomically
    (:func:`flowkit.fileutil.atomic_write`). ``sparse_decode`` as for
    :func:`flowkit.train.export.onnx.export` (the decoder graph holds the finest level).
    """
    model = with_sparse_decode(model, sparse_decode).eval()
    model_path = Path(model_path)
    enc_path, dec_path = stream_paths(model_path)
    fingerprint = weights_fingerprint(model)
    base = _base_metadata(model, model_path, training)
    pair = _example_inputs(model)
    arrays = {k: torch.from_numpy(v) for k, v in pair.arrays().items()}
    encoder, decoder = (m.eval() for m in stream_modules(model))
    enc_args = (arrays["points_t"], arrays["pillar_offsets_t"], arrays["pillar_cells_t"])
    with torch.no_grad():
        levels_t = encoder(*enc_args)
        levels_t1 = encoder(arrays["points_t1"], arrays["pillar_offsets_t1"], arrays["pillar_cells_t1"])
        dec_args = (*levels_t, *levels_t1, arrays["points_t"], arrays["pillar_cells_t"], arrays["point_pillars_t"])
        flow = decoder(*dec_args)

    names = level_names(model)
    names_t, names_t1 = level_names(model, "_t"), level_names(model, "_t1")
    dec_inputs = [*names_t, *names_t1, "points_t", "pillar_cells_t", "point_pillars_t"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp_enc, tmp_dec = Path(tmp) / "encoder.onnx", Path(tmp) / "decoder.onnx"
        _export(encoder, enc_args, tmp_enc, ["points", "pillar_offsets", "pillar_cells"], names,
                {"points": {0: "n"}, "pillar_offsets": {0: "p_plus_1"}, "pillar_cells": {0: "p"}})
        _export(decoder, dec_args, tmp_dec, dec_inputs, ["flow"],
                {"points_t": {0: "n"}, "pillar_cells_t": {0: "p"}, "point_pillars_t": {0: "n"}, "flow": {0: "n"}})
        levels = len(names)
        _save(tmp_enc, base, "encoder", fingerprint, levels)
        _save(tmp_dec, base, "decoder", fingerprint, levels)
        if verify:
            _verify(tmp_enc, tmp_dec, enc_args, dec_args, levels_t, flow)
        atomic_write(enc_path, tmp_enc.read_bytes())
        atomic_write(dec_path, tmp_dec.read_bytes())
    return enc_path, dec_path


def _verify(enc_path, dec_path, enc_args, dec_args, levels_t, flow, tol: float = 1e-4) -> None:
    from flowkit.runtime.session import open_session

    enc, dec = open_session(enc_path), open_session(dec_path)
    got_levels = enc.run(None, {i.name: a.numpy() for i, a in zip(enc.get_inputs(), enc_args)})
    diff_enc = max(float(np.abs(g - w.numpy()).max()) for g, w in zip(got_levels, levels_t))
    got_flow = dec.run(None, {i.name: a.numpy() for i, a in zip(dec.get_inputs(), dec_args)})[0]
    diff_dec = float(np.abs(got_flow - flow.numpy()).max())
    if not (diff_enc <= tol and diff_dec <= tol):
        raise RuntimeError(f"stream export does not match torch: encoder max abs diff {diff_enc:.3g}, "
                           f"decoder {diff_dec:.3g} (tolerance {tol})")


def _by_value(proto) -> dict:
    """{(dtype, dims, bytes digest): initializer name} for an onnx graph."""
    from onnx import numpy_helper

    out = {}
    for init in proto.graph.initializer:
        a = numpy_helper.to_array(init)
        out[(a.dtype.str, a.shape, hashlib.sha256(a.tobytes()).hexdigest())] = init.name
    return out


def export_from_onnx(model_path, *, verify_pair=None, tolerance: float = 1e-5) -> tuple[Path, Path]:
    """Write the streaming pair of an exported one-graph model, without its torch checkpoint.

    How the weights get across: a reference student of the same config gets
    distinct random values in every parameter, and is exported both ways
    (one graph with :func:`flowkit.train.export.onnx.export`, and the
    stream pair). Every weight-derived tensor (BatchNorm folded into a conv,
    a split head matrix) then has the same value in the reference one-graph
    file and in the stream files, so matching values tell which one-graph
    initializer each stream initializer is. The shipped file's initializer of
    that name is copied in. This needs the shipped file to come from the same
    export code (same initializer names and shapes), which is checked, and the
    result is checked against the one-graph model on ``verify_pair`` (an .npz
    with pc0/pc1; default the real pair a when present, else a sim pair).
    """
    import onnx
    from onnx import numpy_helper

    from flowkit.train.student import FastFlow3DConfig

    model_path = Path(model_path)
    meta = model_meta.read(model_path)
    cfg = FastFlow3DConfig.from_dict(meta.config)
    members = meta.members
    shipped = onnx.load(str(model_path))
    shipped_init = {i.name: i for i in shipped.graph.initializer}
    sparse = decodes_sparsely(shipped)
    enc_path, dec_path = stream_paths(model_path)
    with tempfile.TemporaryDirectory() as tmp:
        ref, ref_proto = reference_export(cfg, members, sparse_decode=sparse)  # the real check is below
        ref_shapes = {i.name: tuple(i.dims) for i in ref_proto.graph.initializer}
        if ref_shapes != {n: tuple(i.dims) for n, i in shipped_init.items()}:
            raise ValueError(f"{model_path} was exported by other export code than this flowkit's "
                             "(its initializers differ); export the stream pair from the training checkpoint instead")
        ref_values = _by_value(ref_proto)
        export_stream(ref, Path(tmp) / "ref_stream.onnx", verify=False, sparse_decode=sparse)
        written = []
        for role, dst in (("encoder", enc_path), ("decoder", dec_path)):
            proto = onnx.load(str(Path(tmp) / f"ref_stream.{role}.onnx"))
            for init in proto.graph.initializer:
                a = numpy_helper.to_array(init)
                name = ref_values.get((a.dtype.str, a.shape, hashlib.sha256(a.tobytes()).hexdigest()))
                if name is not None:
                    own = init.name  # the stream graph's nodes refer to this name
                    init.CopyFrom(shipped_init[name])
                    init.name = own
            del proto.metadata_props[:]
            model_meta.write(proto, meta)
            entry = proto.metadata_props.add()
            entry.key = STREAM_KEY
            entry.value = json.dumps({"format": STREAM_FORMAT, "role": role, "weights": _file_fingerprint(model_path),
                                      "levels": len(cfg.encoder_channels) + 1})
            out = Path(tmp) / f"{role}.onnx"
            onnx.save(proto, str(out))
            written.append(out)
        diff = _check_against_one_graph(model_path, *written, verify_pair)
        if not diff <= tolerance:
            raise RuntimeError(f"stream pair built from {model_path} differs from it by {diff:.3g} m "
                               f"(tolerance {tolerance:g}); no files written")
        atomic_write(enc_path, written[0].read_bytes())
        atomic_write(dec_path, written[1].read_bytes())
    return enc_path, dec_path


def _file_fingerprint(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _check_against_one_graph(model_path, enc, dec, verify_pair=None) -> float:
    """Max abs difference (m) between Estimator.predict and FlowStream on one pair."""
    from flowkit.data.locations import labelled_pair
    from flowkit.runtime.estimator import Estimator
    from flowkit.runtime.stream import FlowStream
    from flowkit.sim.pairs import street_pair

    verify_pair = verify_pair or labelled_pair()
    if Path(verify_pair).exists():
        with np.load(verify_pair) as d:
            a, b = d["pc0"][:, :3], d["pc1"][:, :3]
    else:
        a, b, _ = street_pair(30_000)  # one common frame is not needed for the comparison itself
    want = Estimator(model_path, num_threads=2).predict(a, b)
    stream = FlowStream(encoder=enc, decoder=dec, num_threads=2)
    stream.push(a)
    got = stream.push(b)
    return float(np.nanmax(np.abs(got - want))) if len(got) else 0.0


def load_student(checkpoint) -> FastFlow3D:
    """A student from a config name (random weights, seeded) or a checkpoint file.

    A checkpoint trained with a moving average of the weights gives the average,
    as the pipeline's one-graph export does.
    """
    from flowkit.train.student import CONFIGS

    if str(checkpoint) in CONFIGS:
        torch.manual_seed(0)
        return FastFlow3D(str(checkpoint)).eval()
    from flowkit.train.train_loop import load_checkpoint

    return student_from_checkpoint(load_checkpoint(checkpoint), checkpoint)


def student_from_checkpoint(state, source) -> FastFlow3D:
    """The student of a loaded checkpoint dict (``source`` names it in errors)."""
    from flowkit.train.student import FastFlow3DConfig
    from flowkit.train.train_loop import averaged_weights

    # Training checkpoints (flowkit.train.train_loop) store the config under "student".
    cfg = (state.get("student") or state.get("config")) if isinstance(state, dict) else None
    if cfg is None or "model" not in state:
        raise ValueError(f"{source}: expected a training checkpoint with 'student' (config) and 'model' (state dict)")
    cfg = FastFlow3DConfig.from_dict(cfg) if isinstance(cfg, dict) else cfg
    model = FastFlow3D(cfg)
    # Trained with a moving average (--ema): that average is what the one-graph export holds.
    model.load_state_dict(averaged_weights(state) or state["model"])
    return model.eval()
