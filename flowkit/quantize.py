"""int8 quantization of a flowkit model: onnxruntime static QDQ, calibrated on sim frames.

Two schemes (``scheme``):

- ``"s8s8"`` (the default): int8 activations and weights, both symmetric. onnxruntime's fast
  int8 kernels for it need VNNI (AVX-512 VNNI or AVX-VNNI);
- ``"u8s8"``: uint8 activations (asymmetric, a zero point per tensor) and int8 weights: the form
  onnxruntime's AVX2 kernels multiply directly, for CPUs without VNNI.

Only the convolutions of the U-Net are quantized; they hold nearly all the
multiply-accumulates. The rest stays float32 on purpose:

- the pillar encoder's first MatMul reads raw coordinates (up to +-51 m): one
  int8 scale over that range is a ~0.4 m step, far coarser than the flow;
- the per-point head's output is the flow itself (centimetres matter) and it
  also reads the point's offset from its pillar centre;
- CumSum, Gather and ScatterND move indices and features around; quantizing
  around them adds quantize/dequantize pairs and no speed.

Calibration data: network inputs built by :func:`flowkit.runtime.preprocess.prepare_pair`
on synthetic sequences of the ``val`` split (never ``test``), with the
model's own preprocessing (ground removal as its metadata says, ego
compensation with the true poses). ``quant_pre_process`` runs first, as
onnxruntime recommends. The flowkit metadata is copied into the output, with a
``quantization`` entry added, so :class:`flowkit.Estimator` loads the file
like any other model. Needs the ``onnx`` package (``flowkit[train]``).
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from flowkit.fileutil import atomic_write
from flowkit.runtime import model_meta
from flowkit.runtime import preprocess as pp

DEFAULT_OP_TYPES = ("Conv",)
SCHEMES = ("s8s8", "u8s8")


def calibration_inputs(meta, *, sequences: int = 4, frames: int = 3, split: str = "val",
                       sensor: str = "vlp32", progress: bool = False):
    """Yield network input dicts (``PairInputs.arrays()``) for calibration, from a sim split."""
    from flowkit.data.frame import ego_motion
    from flowkit.sim import make_split

    grid, remove_ground = meta.grid, meta.ground_removed
    it = make_split(split, sequences, frames=frames, sensor=sensor)
    if progress:
        it = _tqdm(it, sequences, "calibration sequences")
    for _, seq in it:
        for a, b in zip(seq[:-1], seq[1:]):
            pair = pp.prepare_pair(a.xyz, b.xyz, grid, ego_motion=ego_motion(a, b), remove_ground=remove_ground)
            if pair.t.num_points and pair.t1.num_points:
                yield pair.arrays()


def _tqdm(it, total, desc):
    try:
        from tqdm import tqdm
        return tqdm(it, total=total, desc=desc, unit="seq")
    except ImportError:
        return it


def _reader(inputs):
    from onnxruntime.quantization import CalibrationDataReader

    class Reader(CalibrationDataReader):
        """Feeds the prepared sim pairs to the calibrator one by one."""

        def __init__(self):
            self._it = iter(inputs)

        def get_next(self):
            return next(self._it, None)

    return Reader()


def quantize(model_path, output_path, *, sequences: int = 4, frames: int = 3,
             op_types=DEFAULT_OP_TYPES, exclude_nodes=(), per_channel: bool = True,
             calibrate_method: str = "minmax", scheme: str = "s8s8", progress: bool = False) -> dict:
    """Write an int8 QDQ copy of ``model_path`` to ``output_path``; return its flowkit metadata.

    ``sequences`` x (``frames`` - 1) sim pairs calibrate the activation ranges.
    ``op_types``: node types to quantize (default: Conv only, see the module
    docstring); ``exclude_nodes``: node names to keep in float.
    ``calibrate_method``: "minmax" or "percentile" (onnxruntime's calibrators).
    ``scheme``: "s8s8" or "u8s8" (see the module docstring).
    The output is written to a temporary file and moved into place.
    """
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    model_path, output_path = Path(model_path), Path(output_path)
    meta = model_meta.read(model_path)  # validates: a missing or non-flowkit file fails here
    if meta.quantization is not None:
        raise ValueError(f"{model_path} is already quantized ({meta.quantization.get('scheme')})")
    methods = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile}
    if calibrate_method not in methods:
        raise ValueError(f"calibrate_method must be one of {sorted(methods)}, got {calibrate_method!r}")
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {', '.join(SCHEMES)}, got {scheme!r}")
    unsigned = scheme == "u8s8"
    output_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=output_path.parent) as tmp:
        pre = Path(tmp) / "pre.onnx"
        quantized = Path(tmp) / "int8.onnx"
        try:
            quant_pre_process(str(model_path), str(pre))
        except Exception:
            # Symbolic shape inference can trip on the dynamic point/pillar axes; the
            # optimizer and ONNX shape inference alone are enough for Conv-only QDQ.
            quant_pre_process(str(model_path), str(pre), skip_symbolic_shape=True)
        inputs = list(calibration_inputs(meta, sequences=sequences, frames=frames, progress=progress))
        if not inputs:
            raise RuntimeError("no calibration pairs could be built from the sim split")
        quantize_static(
            str(pre), str(quantized), _reader(inputs),
            quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8 if unsigned else QuantType.QInt8,
            weight_type=QuantType.QInt8, per_channel=per_channel, op_types_to_quantize=list(op_types),
            nodes_to_exclude=list(exclude_nodes), calibrate_method=methods[calibrate_method],
            # uint8 activations are asymmetric (a zero point per tensor): some quantized inputs are
            # not ReLU outputs and take negative values (the pillar features, the decoder's fuse).
            extra_options={"ActivationSymmetric": not unsigned, "WeightSymmetric": True},
        )
        proto = onnx.load(str(quantized))
        meta = meta.replace(quantization={
            "scheme": f"static QDQ {scheme.upper()}", "op_types": list(op_types), "per_channel": per_channel,
            "calibration": {"split": "val", "sequences": sequences, "pairs": len(inputs),
                            "method": calibrate_method},
            "source": model_path.name,
        })
        model_meta.write(proto, meta)
        atomic_write(output_path, lambda out: onnx.save(proto, str(out)))
    return meta


def compare(float_path, int8_path, pairs, *, num_threads: int = 2) -> dict:
    """Max and mean abs difference (m) of the two models' flow on ``pairs`` [(pc_t, pc_t1, ego_motion)]."""
    from flowkit.runtime.estimator import Estimator

    a = Estimator(float_path, num_threads=num_threads)
    b = Estimator(int8_path, num_threads=num_threads)
    diffs = []
    for pc_t, pc_t1, T in pairs:
        fa, fb = a.predict(pc_t, pc_t1, ego_motion=T), b.predict(pc_t, pc_t1, ego_motion=T)
        ok = np.isfinite(fa).all(axis=1)
        if not np.array_equal(ok, np.isfinite(fb).all(axis=1)):
            raise RuntimeError("the int8 model returns NaN on rows where the float model does not")
        diffs.append(np.abs(fa[ok] - fb[ok]))
    d = np.concatenate(diffs)
    return {"max_abs_diff_m": float(d.max()) if d.size else 0.0, "mean_abs_diff_m": float(d.mean()) if d.size else 0.0}


def quality(float_path, int8_path, *, sequences: int = 2, frames: int = 4, real: bool = True,
            num_threads: int = 2) -> dict:
    """Bucket Normalized EPE of both models (flowkit.eval.evaluation) on the sim test split and the real pair a.

    Returns {"sim": [report_fp32, report_int8], "real": [...] or absent} with
    :class:`flowkit.eval.evaluation.EvalReport` values; the ``test`` split is never
    used for calibration (that is ``val``).
    """
    from flowkit.eval import evaluation as E
    from flowkit.runtime.estimator import Estimator

    methods = {"fp32": Estimator(float_path, num_threads=num_threads).predict,
               "int8": Estimator(int8_path, num_threads=num_threads).predict}
    out = {"sim": E.evaluate_many(methods, E.pairs_from_sim("test", sequences, frames=frames))}
    if real and Path(E.DEFAULT_REAL_PAIR).exists():
        out["real"] = E.evaluate_many(methods, E.pairs_from_real())
    return out


def quality_table(result: dict) -> str:
    from flowkit.eval import evaluation as E

    parts = []
    for key, label in (("sim", "sim test split"), ("real", "real Argoverse 2 pair a")):
        if key in result:
            r = result[key]
            parts += [f"{label} ({r[0].pairs} pair(s)):", "", E.comparison_table(r), ""]
    return "\n".join(parts).rstrip()
