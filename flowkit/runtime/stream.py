"""Streaming scene flow: each new frame is encoded once and reused for the next pair.

FastFlow3D encodes frame t and frame t+1 with the same weights and joins them
only in the decoder. In a stream, frame k is frame t+1 of pair (k-1, k) and
frame t of pair (k, k+1), so :class:`FlowStream` keeps frame k's preprocessing
(ground mask, voxels) and its encoder pyramid, and per new frame runs one
ground removal, one voxelization, one encoder pass and one decoder pass
instead of two of each.

It needs the model's two streaming graphs next to it (``X.encoder.onnx`` and
``X.decoder.onnx`` for ``X.onnx``), written from the same weights by
``flowkit export-stream`` (a pair whose flowkit metadata is not
``X.onnx``'s is refused). The result is the one-graph
:meth:`flowkit.Estimator.predict` on ``(previous frame, new frame)`` with
``ego_motion=None``, to float rounding (``tests/test_stream.py`` checks
max abs difference <= 1e-5 m).

Frames must share one coordinate frame (a static sensor, or clouds already
brought into a common odometry frame). With a per-pair ego motion a frame would
have to be re-voxelized in the next frame's coordinates, so its encoding could
not be reused; use ``Estimator.predict(..., ego_motion=T)`` for that case.

    stream = FlowStream("models/zeroflow.onnx", num_threads=2)
    for pc in frames:
        flow = stream.push(pc)      # None for the first frame, then the previous frame's flow
        if flow is not None:
            ...                     # flow[i]: motion of row i of the previous frame
"""
from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowkit.runtime import model_meta
from flowkit.runtime import preprocess as pp
from flowkit.runtime.gate import gate_config
from flowkit.runtime.geometry import as_points, describe, finite_rows, xyz32
from flowkit.runtime.refine import refine_config
from flowkit.runtime.session import check_graph, check_threads, custom_metadata, open_session
from flowkit.runtime.steps import after_network, network_beside_tree
from flowkit.runtime.threads import two_threads

STREAM_KEY = "flowkit.stream"  # the metadata key (a name in the file format, not a module path)


def stream_paths(model_path) -> tuple[Path, Path]:
    """Encoder and decoder files that belong to the one-graph model ``model_path``."""
    p = Path(model_path)
    stem = p.name[:-5] if p.name.endswith(".onnx") else p.name
    return p.with_name(stem + ".encoder.onnx"), p.with_name(stem + ".decoder.onnx")


@dataclass
class _Frame:
    """What is kept of the newest frame: its rows, masks, voxels and encoder pyramid."""

    xyz: np.ndarray
    valid: np.ndarray
    ground: np.ndarray
    voxels: pp.Voxels
    levels: list


@dataclass
class StreamResult:
    """Flow of the previous frame, with the same fields as ``flowkit.runtime.estimator.Prediction``
    for a common-frame pair (``ego_flow`` is zero there, so ``flow == object_flow``)."""

    flow: np.ndarray
    valid: np.ndarray
    ground: np.ndarray
    in_range: np.ndarray
    predicted: np.ndarray
    timings_ms: dict
    refined_clusters: int = 0
    gated_clusters: int = 0


def _session(path: Path, num_threads, allow_spinning: bool):
    """A streaming graph's session, its flowkit metadata and its streaming entry."""
    # Two sessions take turns here, and numpy preprocessing runs between them: spinning worker
    # threads of the idle session would take the cores the busy one needs (session.py's rule).
    sess = open_session(path, num_threads=num_threads, allow_spinning=allow_spinning, what="stream model")
    custom = custom_metadata(sess)
    meta = model_meta.from_custom_map(custom, str(path))
    if STREAM_KEY not in custom:
        raise ValueError(f"{path} is a flowkit model but not a streaming graph (no {STREAM_KEY!r} metadata); "
                         "write one with flowkit export-stream")
    return sess, meta, json.loads(custom[STREAM_KEY])


def _check_source(model: Path, enc_path: Path, dec_path: Path, *stream_metas: dict) -> None:
    """Refuse a streaming pair that was not written for the one-graph model ``model``.

    The pair's ``weights`` fingerprint cannot be checked against ``model``: a
    checkpoint export records a hash of the torch state dict, which the ONNX
    file does not hold. What both exporters do record is ``model``'s own flowkit
    metadata, copied whole (model name, config, grid, preprocessing, training
    summary, export check), so that is compared. A pair exported before its
    one-graph file existed carries metadata built without the export check and
    is refused too: write it again from the file.
    """
    want = model_meta.read(model).to_dict()
    for stream_meta in stream_metas:
        got = stream_meta.to_dict()
        if got == want:
            continue
        keys = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
        raise ValueError(f"{enc_path} / {dec_path} were not exported from {model}: their flowkit metadata "
                         f"differs in {keys} (model {got['model'].get('name')!r} vs "
                         f"{want['model'].get('name')!r}); write the pair again with "
                         f"flowkit export-stream {model}")


class FlowStream:
    """Flow for a stream of point clouds in one common frame, each sweep encoded once.

    ``push(pc)`` returns the flow from the previous sweep to this one (None for the first);
    see the module docstring for what it computes and when the result equals
    :meth:`flowkit.Estimator.predict`.

    Parameters
    ----------
    model : str or Path, optional
        The one-graph model ``X.onnx``: its ``X.encoder.onnx`` and ``X.decoder.onnx`` are loaded,
        and both must have been exported from that file (its flowkit metadata), else ValueError.
    encoder, decoder : str or Path, optional
        The two streaming graphs, named directly (instead of, or to override, ``model``'s).
    num_threads : int, optional
        onnxruntime intra-op threads per session, 1 to 1024; None is onnxruntime's default. Unless
        it is 1 (or this process may use one CPU only), the steps' nearest-neighbour tree is built on a
        second thread while the decoder runs (:mod:`flowkit.runtime.threads`).
    remove_ground : bool, optional
        None follows the model's metadata.
    allow_spinning : bool
        Let onnxruntime's workers spin after a run. Off by default: the encoder and decoder
        sessions and the numpy steps take turns on the same cores.
    refine, static_gate : bool or RefineConfig / GateConfig
        As for :class:`flowkit.Estimator` (both on by default).

    ``push`` is serialized by a lock (a stream has one order of frames); use one ``FlowStream``
    per sensor.
    """

    def __init__(self, model=None, *, encoder=None, decoder=None, num_threads: int | None = None,
                 remove_ground: bool | None = None, allow_spinning: bool = False, refine=True,
                 static_gate=True):
        if model is None and (encoder is None or decoder is None):
            raise ValueError("FlowStream needs a model path, or both encoder= and decoder= paths")
        if model is not None:
            enc_default, dec_default = stream_paths(model)
            encoder = enc_default if encoder is None else encoder
            decoder = dec_default if decoder is None else decoder
        num_threads = check_threads(num_threads)
        self.refine = refine_config(refine)
        self.gate = gate_config(static_gate)
        self.encoder_path, self.decoder_path = Path(encoder), Path(decoder)
        for p in (self.encoder_path, self.decoder_path):
            if not p.exists():
                raise FileNotFoundError(
                    f"stream model file not found: {p} (write the streaming pair with "
                    f"flowkit export-stream CHECKPOINT -o {model or 'MODEL.onnx'})")
        self._enc, self.meta, enc_info = _session(self.encoder_path, num_threads, allow_spinning)
        self._dec, dec_meta, dec_info = _session(self.decoder_path, num_threads, allow_spinning)
        if (enc_info.get("role"), dec_info.get("role")) != ("encoder", "decoder"):
            raise ValueError(f"{self.encoder_path} / {self.decoder_path}: expected an encoder and a decoder graph, "
                             f"got roles {enc_info.get('role')!r} / {dec_info.get('role')!r}")
        if enc_info.get("weights") != dec_info.get("weights") or (self.meta.name, self.meta.config, self.meta.members) != (dec_meta.name, dec_meta.config, dec_meta.members):
            raise ValueError(f"{self.encoder_path} and {self.decoder_path} come from different weights "
                             f"({enc_info.get('weights')} vs {dec_info.get('weights')}); export them together")
        # Without the one-graph file there is nothing to compare against; the pair stands alone.
        if model is not None and Path(model).is_file():
            _check_source(Path(model), self.encoder_path, self.decoder_path, self.meta, dec_meta)
        self.grid = self.meta.grid
        self.remove_ground = self.meta.ground_removed if remove_ground is None else bool(remove_ground)
        self._enc_inputs = [i.name for i in self._enc.get_inputs()]
        self._dec_inputs = [i.name for i in self._dec.get_inputs()]
        self._lock = threading.Lock()
        self._parallel = two_threads(num_threads)  # the steps' tree is built while the decoder runs
        self._prev: _Frame | None = None
        self.frames = 0
        check_graph(self._network_only, self.grid, self.encoder_path)

    def _network_only(self, xyz):
        """The pair's flow of ``xyz`` onto itself from the two graphs alone (no ground removal,
        gate or refinement): what the load-time check runs."""
        vox = pp.voxelize(xyz, self.grid)
        levels = self._enc.run(None, dict(zip(self._enc_inputs, (vox.features, vox.pillar_offsets, vox.pillar_cells))))
        feed = dict(zip(self._dec_inputs, (*levels, *levels, vox.features, vox.pillar_cells, vox.point_pillars)))
        return self._dec.run(None, feed)[0]

    def reset(self) -> None:
        """Forget the previous frame (e.g. after a gap in the stream or a jump of the common frame)."""
        with self._lock:
            self._prev = None

    def push(self, pc) -> np.ndarray | None:
        """Add a frame; return the previous frame's (N_prev, 3) float32 flow, or None for the first frame."""
        result = self.push_details(pc)
        return None if result is None else result.flow

    def push_details(self, pc) -> StreamResult | None:
        """Like :meth:`push`, with masks and milliseconds per stage."""
        with self._lock:
            timings = {}
            t0 = time.perf_counter()
            pts = as_points(pc, "pc")
            xyz = xyz32(pts)
            # The frame is kept until the next push (its rows give the next result's
            # masks): a float32 (N, 3) buffer comes back uncopied, and a driver that
            # refills it meanwhile would change what was pushed.
            if np.may_share_memory(xyz, pts):
                xyz = xyz.copy()
            if self._prev is not None and len(self._prev.xyz) and len(xyz) == 0:
                raise ValueError(f"pc is empty ({describe(pts)}): the previous frame's flow needs points; "
                                 "the stream keeps the previous frame")
            valid = finite_rows(xyz)
            timings["validate"] = 1e3 * (time.perf_counter() - t0)
            frame = self._encode(xyz, valid, timings)
            prev, self._prev = self._prev, frame
            self.frames += 1
            if prev is None:
                return None
            return self._decode(prev, frame, timings, t0)

    def _encode(self, xyz, valid, timings) -> _Frame:
        t = time.perf_counter()
        if self.remove_ground:
            ground = _frame_ground(xyz, self.grid)
        else:
            ground = np.zeros(len(xyz), bool)
        t = _lap(timings, "ground", t)
        vox = pp.voxelize(xyz, self.grid, ~ground)
        t = _lap(timings, "voxelize", t)
        levels = self._enc.run(None, dict(zip(self._enc_inputs, (vox.features, vox.pillar_offsets, vox.pillar_cells))))
        _lap(timings, "encoder", t)
        return _Frame(xyz, valid, ground, vox, levels)

    def _decode(self, prev: _Frame, cur: _Frame, timings, t_start) -> StreamResult:
        t = time.perf_counter()
        n = len(prev.xyz)
        flow = np.zeros((n, 3), np.float32)
        vox = prev.voxels
        # As in Estimator.predict_details: the steps match against what the network saw of the new frame,
        # and on two cores their tree is built while the decoder runs.
        steps = bool(vox.num_points) and (self.gate is not None or self.refine is not None)
        seen = cur.xyz[cur.valid & ~cur.ground] if steps else None
        tree = None
        if vox.num_points:
            feed = dict(zip(self._dec_inputs, (*prev.levels, *cur.levels, vox.features, vox.pillar_cells,
                                               vox.point_pillars)))
            out, tree = network_beside_tree(lambda: self._dec.run(None, feed)[0], seen, self._parallel)
            flow[vox.point_index] = out
        t = _lap(timings, "decoder", t)
        predicted = np.zeros(n, bool)
        predicted[vox.point_index] = True
        refined = gated = 0
        if steps:
            flow, gated, refined = after_network(prev.xyz, seen, flow, predicted, self.gate, self.refine, timings,
                                                 tree=tree)
            t = time.perf_counter()
        flow[~prev.valid] = np.nan
        in_range = pp.in_range(prev.xyz, self.grid)
        _lap(timings, "assemble", t)
        timings["total"] = 1e3 * (time.perf_counter() - t_start)
        return StreamResult(flow, prev.valid, prev.ground, in_range, predicted, timings, refined, gated)


def _frame_ground(xyz: np.ndarray, grid: pp.Grid) -> np.ndarray:
    """The per-cloud ground step of :func:`flowkit.runtime.preprocess.prepare_pair`, for one frame.

    prepare_pair classifies each cloud on its own (only the rows inside the
    grid's footprint), so one frame's mask serves both pairs it belongs to.
    """
    from flowkit.runtime.ground import ground_mask

    return pp.ground_in_footprint(xyz, grid, ground_mask)


def _lap(timings: dict, name: str, t0: float) -> float:
    t = time.perf_counter()
    timings[name] = 1e3 * (t - t0)
    return t
