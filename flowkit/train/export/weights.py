"""A torch student back from an exported flowkit ONNX file: the same weights, in PyTorch.

The export folds each BatchNorm into the convolution before it, splits the decoder's fuse
convolution and the head's first Linear into halves, and stores some matrices transposed, under
generated initializer names. To find which initializer holds what, a reference student of the
same config gets distinct random values everywhere and is exported with the same code; each torch
tensor of the reference (or its fold, half or transpose) then matches exactly one of its
initializers by value, and the file's initializer in the same node input of the same graph goes
into the same place of the returned student. A folded BatchNorm comes back as the folded convolution followed by an identity
BatchNorm. The result is checked against onnxruntime on a pair before it is returned.

What it is for: running the shipped weights in PyTorch eager (``flowkit bench`` times that
beside onnxruntime), or fine-tuning a shipped model without its training checkpoint.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flowkit.runtime import model_meta
from flowkit.runtime import preprocess as pp
from flowkit.train.student import FastFlow3D, FastFlow3DConfig, StudentEnsemble, UpStep, members_of


def student_from_onnx(path, *, tolerance: float = 1e-4):
    """The FastFlow3D (or StudentEnsemble) whose export is ``path``, in eval mode.

    Raises ValueError when the file was not written by this flowkit's export (another graph
    than its metadata's config gives, or a weight no torch tensor explains), and RuntimeError when the rebuilt
    student and onnxruntime differ by more than ``tolerance`` metres on a synthetic pair.
    """
    import onnx
    from onnx import numpy_helper

    from flowkit.train.export.onnx import _synthetic_pair, parity

    path = Path(path)
    meta = model_meta.read(path)
    cfg = FastFlow3DConfig.from_dict(meta.config)
    proto = onnx.load(str(path))
    ref, ref_proto = reference_export(cfg, meta.members, sparse_decode=decodes_sparsely(proto))
    ref_init = {i.name: numpy_helper.to_array(i) for i in ref_proto.graph.initializer}
    file_init = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    in_file = _same_slots(ref_proto, proto, ref_init, file_init, path)

    out = _student(cfg, meta.members).eval()
    used: set = set()

    def hits(v: np.ndarray) -> list:
        return [n for n, a in ref_init.items() if a.shape == v.shape and np.allclose(a, v, rtol=1e-5, atol=1e-6)]

    def take(value: torch.Tensor) -> torch.Tensor:
        """The file's tensor in the place that holds ``value`` in the reference (in any layout of :func:`_layouts`)."""
        v = value.detach().numpy()
        for stored, back in _layouts(v):
            found = hits(stored)
            if found:
                break
        if len(found) != 1:
            raise ValueError(f"{path}: {len(found)} initializers match a {tuple(v.shape)} tensor of the reference "
                             "student (expected one); the file does not come from this flowkit's export")
        used.add(found[0])
        return torch.from_numpy(np.ascontiguousarray(back(np.array(in_file[found[0]]))))

    with torch.no_grad():
        for src, dst in zip(members_of(ref), members_of(out)):
            _copy_member(src, dst, take)
    unused = set(ref_init) - used
    # Shape and index constants of the graph are initializers too; every float weight must be used.
    left = sorted(n for n in unused if ref_init[n].dtype.kind == "f" and ref_init[n].size > 1)
    if left:
        raise ValueError(f"{path}: initializers {', '.join(left[:5])} match no weight of the reference student")
    pair = pp.prepare_pair(*_synthetic_pair(cfg.grid), cfg.grid, remove_ground=False)
    diff = parity(out, path, pair)
    if not diff <= tolerance:
        raise RuntimeError(f"{path}: the rebuilt torch student differs from onnxruntime by {diff:.3g} m "
                           f"(tolerance {tolerance:g})")
    return out


def _layouts(v: np.ndarray):
    """``(stored, back)`` pairs: the forms in which an export may hold the weight ``v``, each with the map
    from that form back to ``v``'s. A Linear weight used as ``x @ W.T`` is stored transposed; the sparse
    finest level (:mod:`flowkit.train.sparse_decode`) holds a 3x3 kernel as (9 * Cin, Cout) and a 1x1
    one as (Cin, Cout)."""
    yield v, lambda a: a
    if v.ndim == 2:
        yield v.T, lambda a: a.T
    if v.ndim == 4:
        co, ci, kh, kw = v.shape
        yield (v.transpose(2, 3, 1, 0).reshape(kh * kw * ci, co),
               lambda a: a.reshape(kh, kw, ci, co).transpose(3, 2, 0, 1))
        if kh == kw == 1:
            yield v.reshape(co, ci).T, lambda a: a.T.reshape(co, ci, 1, 1)


def decodes_sparsely(proto) -> bool:
    """Whether an exported graph runs its finest decoder level sparsely (:mod:`flowkit.train.sparse_decode`):
    it then finds the needed cells with a NonZero, which the dense graphs of earlier exports have none of."""
    return any(n.op_type == "NonZero" for n in proto.graph.node)


def _student(cfg, members: int):
    return FastFlow3D(cfg) if members == 1 else StudentEnsemble([FastFlow3D(cfg) for _ in range(members)])


def _randomize(model: FastFlow3D, seed: int = 0) -> FastFlow3D:
    """Make every weight-derived tensor distinct (see :func:`reference_export`).

    Convolution and Linear weights and biases are already random from their
    initializers; BatchNorm starts at ones and zeros, which would collide, so
    its affine parameters and statistics get mild random values near them.
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                for t, lo, hi in ((m.weight, 0.8, 1.2), (m.bias, -0.1, 0.1),
                                  (m.running_mean, -0.1, 0.1), (m.running_var, 0.8, 1.2)):
                    t.copy_(lo + (hi - lo) * torch.rand(t.shape, generator=g))
    return model.eval()


def reference_export(cfg: FastFlow3DConfig, members: int = 1, *, sparse_decode: bool = True):
    """``(student, onnx.ModelProto)``: a student of ``cfg`` (an ensemble of ``members``) with distinct
    random values in every tensor, and its one-graph export by this flowkit.

    Every weight-derived tensor of the export (a folded BatchNorm, a split or transposed matrix)
    then has a value no other has, so matching values tell which initializer of another file of
    the same export code holds what: :func:`student_from_onnx` and
    :func:`flowkit.train.export.stream.export_from_onnx` work that way. ``sparse_decode`` must be
    that of the file to match (:func:`decodes_sparsely`).
    """
    import onnx

    from flowkit.train.export.onnx import export

    # One randomization over all members: every member's values differ from every other's.
    ref = _randomize(_student(cfg, members))
    with tempfile.TemporaryDirectory() as tmp:
        export(ref, Path(tmp) / "ref.onnx", tolerance=1e-2, sparse_decode=sparse_decode)  # only its values matter
        return ref, onnx.load(str(Path(tmp) / "ref.onnx"))


def _same_slots(ref_proto, proto, ref_init: dict, file_init: dict, path) -> dict:
    """{reference initializer name: the file's array in the same node input}.

    The two graphs come from the same export code, so their nodes match one to one; names do not
    always (the exporter shares one initializer between equal constants, through Identity nodes,
    which depends on the values); those Identity nodes are read through.
    """
    def nodes_of(graph, init):
        alias = {n.output[0]: n.input[0] for n in graph.node if n.op_type == "Identity" and n.input[0] in init}
        kept = [n for n in graph.node if n.output[0] not in alias]
        return kept, alias

    (ref_nodes, ref_alias), (nodes, alias) = nodes_of(ref_proto.graph, ref_init), nodes_of(proto.graph, file_init)
    if [n.op_type for n in ref_nodes] != [n.op_type for n in nodes]:
        raise ValueError(f"{path} was not written by this flowkit's export (its graph differs from that of a "
                         "student of the config its metadata names)")
    out = {}
    for a, b in zip(ref_nodes, nodes):
        for x, y in zip(a.input, b.input):
            x, y = ref_alias.get(x, x), alias.get(y, y)
            if x in ref_init:
                if y not in file_init or file_init[y].shape != ref_init[x].shape:
                    raise ValueError(f"{path}: node {b.name or b.op_type} holds no {ref_init[x].shape} weight where "
                                     "this flowkit's export puts one")
                out[x] = file_init[y]
    return out


def _copy_member(src: FastFlow3D, dst: FastFlow3D, take) -> None:
    """Fill ``dst`` from the file, finding each tensor by the value it has in ``src``."""
    done = set()
    targets = dict(dst.named_modules())
    for name, m in src.named_modules():
        if isinstance(m, nn.Sequential) and len(m) >= 2 and isinstance(m[0], nn.Conv2d) and isinstance(m[1], nn.BatchNorm2d):
            conv, bn = m[0], m[1]
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            tconv, tbn = targets[name][0], targets[name][1]
            tconv.weight.copy_(take(conv.weight * scale[:, None, None, None]))
            tconv.bias.copy_(take((conv.bias - bn.running_mean) * scale + bn.bias))
            # An identity BatchNorm: the file holds the fold, so the conv above already carries it.
            tbn.weight.fill_(1.0)
            tbn.bias.zero_()
            tbn.running_mean.zero_()
            tbn.running_var.fill_(1.0 - tbn.eps)
            done.update({f"{name}.0.weight", f"{name}.0.bias", *(f"{name}.1.{k}" for k in
                                                                  ("weight", "bias", "running_mean", "running_var"))})
        elif isinstance(m, UpStep):
            w = m.fuse[0].weight
            k = m.coarse.out_channels  # the upsampled coarse map's channels come first (UpStep.forward)
            try:
                whole = torch.cat([take(w[:, :k]), take(w[:, k:])], dim=1)
            except ValueError:  # the sparse finest step holds the whole kernel (flowkit.train.sparse_decode)
                whole = take(w)
            targets[name].fuse[0].weight.copy_(whole)
            done.add(f"{name}.fuse.0.weight")
    first = src.head[0]
    n_map = first.in_features - 3
    # The head's first Linear is split into its per-pillar and its per-point part (FastFlow3D._head).
    dst.head[0].weight.copy_(torch.cat([take(first.weight[:, :n_map]), take(first.weight[:, n_map:])], 1))
    done.add("head.0.weight")
    for key, value in list(src.state_dict().items()):
        if key in done or value.dtype not in (torch.float32, torch.float64):
            continue
        holder, attr = key.rsplit(".", 1) if "." in key else ("", key)
        getattr(targets[holder], attr).copy_(take(value))
