"""flowkit quantize: static int8 QDQ of the U-Net convolutions, metadata kept, outputs sane."""
from __future__ import annotations

import numpy as np
import pytest
from random_models import cpu_model

import flowkit
from flowkit.cli import main


@pytest.fixture(scope="module")
def quantized(tmp_path_factory):
    pytest.importorskip("onnx")
    src = cpu_model()
    out = tmp_path_factory.mktemp("q") / "model.int8.onnx"
    rc = main(["quantize", str(src), "-o", str(out), "--sequences", "1", "--frames", "2", "--no-check"])
    assert rc == 0
    return src, out


def test_quantized_model_loads_with_metadata_and_is_close(quantized, real_pair_a):
    src, out = quantized
    est_f, est_q = flowkit.Estimator(src, num_threads=2), flowkit.Estimator(out, num_threads=2)
    assert est_q.meta.quantization["scheme"] == "static QDQ S8S8"
    assert (est_q.meta.name, est_q.meta.config) == (est_f.meta.name, est_f.meta.config)
    assert est_q.meta.grid == est_f.meta.grid
    pc0, pc1 = real_pair_a["pc0"], real_pair_a["pc1"]
    f, q = est_f.predict(pc0, pc1), est_q.predict(pc0, pc1)
    assert q.shape == f.shape and np.isfinite(q).all()
    moving = np.abs(f).max()
    # int8 rounding moves the output, but by a small share of its scale (not a broken graph).
    assert np.abs(q - f).mean() < 0.02 * moving, (np.abs(q - f).mean(), moving)
    assert not np.array_equal(q, f)  # something was actually quantized


def test_only_convolutions_are_quantized(quantized):
    onnx = pytest.importorskip("onnx")
    _, out = quantized
    g = onnx.load(str(out)).graph
    produced_by = {o: n for n in g.node for o in n.output}
    ops = [n.op_type for n in g.node]
    assert ops.count("QuantizeLinear") > 0
    convs = [n for n in g.node if n.op_type == "Conv"]
    assert convs and all(produced_by.get(n.input[0]) is not None and produced_by[n.input[0]].op_type == "DequantizeLinear"
                         for n in convs)
    for n in g.node:  # coordinates and the flow head stay float
        if n.op_type in ("MatMul", "Gemm"):
            src = produced_by.get(n.input[0])
            assert src is None or src.op_type != "DequantizeLinear"


def test_quantize_refuses_bad_requests(quantized, tmp_path, capsys):
    src, out = quantized
    assert main(["quantize", str(out), "-o", str(tmp_path / "again.onnx")]) == 2
    assert "already quantized" in capsys.readouterr().err
    assert main(["quantize", str(src), "-o", str(src)]) == 2
    assert main(["quantize", str(tmp_path / "missing.onnx"), "-o", str(tmp_path / "x.onnx")]) == 2
    capsys.readouterr()
    # A check that cannot run is refused before any model is written.
    for n in ("0", "-1"):
        target = tmp_path / f"check{n}.onnx"
        assert main(["quantize", str(src), "-o", str(target), "--sequences", "1", "--frames", "2",
                     "--check-sequences", n]) == 2
        assert "--check-sequences" in capsys.readouterr().err
        assert not target.exists()


def test_quality_check_scores_both_models(quantized, real_pair_a):
    from flowkit.quantize import quality, quality_table

    src, out = quantized
    result = quality(src, out, sequences=1, frames=2)
    assert [r.method for r in result["sim"]] == ["fp32", "int8"] and result["sim"][0].pairs == 1
    assert result["real"][1].scored_points > 1000
    table = quality_table(result)
    assert "sim test split" in table and "| int8 |" in table and "real Argoverse 2 pair a" in table


def test_u8s8_scheme_has_uint8_activations_and_stays_close(quantized, tmp_path, real_pair_a):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto

    src, _ = quantized
    out = tmp_path / "model.u8s8.onnx"
    assert main(["quantize", str(src), "-o", str(out), "--sequences", "1", "--frames", "2", "--no-check",
                 "--scheme", "u8s8"]) == 0
    est_f, est_q = flowkit.Estimator(src, num_threads=2), flowkit.Estimator(out, num_threads=2)
    assert est_q.meta.quantization["scheme"] == "static QDQ U8S8"
    g = onnx.load(str(out)).graph
    init = {i.name: i for i in g.initializer}
    zero_points = [init[n.input[2]].data_type for n in g.node if n.op_type == "QuantizeLinear" and len(n.input) > 2
                   and n.input[2] in init]
    assert zero_points and set(zero_points) == {TensorProto.UINT8}
    pc0, pc1 = real_pair_a["pc0"], real_pair_a["pc1"]
    f, q = est_f.predict(pc0, pc1), est_q.predict(pc0, pc1)
    assert np.isfinite(q).all() and np.abs(q - f).mean() < 0.02 * np.abs(f).max()
    with pytest.raises(ValueError, match="scheme"):
        from flowkit.quantize import quantize

        quantize(src, tmp_path / "x.onnx", scheme="u4")
