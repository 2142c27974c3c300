"""Benchmark library: timing, clouds, memory subprocess, tables, plot, and the CLI face."""
from __future__ import annotations

import json

import numpy as np
import pytest
from random_models import cpu_model

from flowkit import bench
from flowkit.cli import main


def test_parse_size():
    assert bench.parse_size("10k") == 10_000 and bench.parse_size("1M") == 1_000_000
    assert bench.parse_size("1234") == 1234 and bench.parse_size("0.5k") == 500
    for bad in ("", "x", "-5", "0", "1.5"):
        with pytest.raises(ValueError):
            bench.parse_size(bad)


def test_time_calls_counts_runs_and_returns_the_median():
    calls = []
    timing, result = bench.time_calls(lambda: calls.append(1) or len(calls), repeats=7, warmup=2)
    assert len(calls) == 9 and result == 9 and len(timing.runs_ms) == 7
    assert timing.median_ms == pytest.approx(float(np.median(timing.runs_ms)))
    assert timing.min_ms == min(timing.runs_ms)
    with pytest.raises(ValueError):
        bench.time_calls(lambda: None, repeats=0)


def test_sim_pair_sizes():
    small = bench.sim_pair(1000)
    assert small.pc_t.shape == (1000, 3) and small.pc_t1.shape == (1000, 3)
    assert small.ego_motion.shape == (4, 4)
    big = bench.sim_pair(120_000, sensor="vlp32")  # tiled beyond the sweep's size
    assert len(big.pc_t) == 120_000 and np.isfinite(big.pc_t).all()
    assert big.name == "sim_120k"


def test_run_table_memory_and_plot(tmp_path):
    model = cpu_model()
    cfg = bench.BenchConfig(models={"cpu": model}, clouds=[bench.sim_pair(5000), bench.sim_pair(20_000)],
                            baselines=("nn",), repeats=2, warmup=1, memory=True, stream_frames=3, progress=False,
                            spin_variants=True, settle_s=0.0)
    result = bench.run(cfg)
    rows = {(r["method"], r["cloud"]): r for r in result["rows"]}
    r = rows[("cpu", "sim_5k")]
    assert r["runs"] == 2 and r["median_ms"] > 0 and set(bench.STAGES) <= set(r["stages_ms"])
    assert r["stages_ms"]["network"] > 0 and r["cpu_ms_1t"] > 0
    assert 0 < r["rss_before_predict_mb"] <= r["peak_rss_mb"]
    assert rows[("nn", "sim_5k")]["x_nn"] == pytest.approx(1.0)
    assert rows[("cpu spin", "sim_5k")]["median_ms"] > 0 and "peak_rss_mb" not in rows[("cpu spin", "sim_5k")]
    assert r["x_nn"] == pytest.approx(r["median_ms"] / rows[("nn", "sim_5k")]["median_ms"])
    gemm = rows[(bench.GEMM_LABEL, "sim_5k")]
    assert gemm["x_gemm"] == pytest.approx(1.0) and gemm["kind"] == "yardstick"
    assert r["x_gemm"] == pytest.approx(r["median_ms"] / gemm["median_ms"])
    assert result["env"]["gemm_gflop"] == pytest.approx(4.0, rel=1e-3) and result["env"]["gemm_gflops_per_s"] > 0
    for label in ("cpu network alone", "cpu network alone, ORT defaults"):
        net = rows[(label, "sim_20k")]
        assert net["kind"] == "network" and 0 < net["median_ms"] and net["cpu_ms_1t"] is None
    (s,) = result["stream"]
    assert s["frames"] == 3 and s["max_abs_diff_m"] <= 1e-5 and s["speedup"] > 0 and s["speedup_spin"] > 0
    table = bench.format_table(result)
    assert "| cpu | sim_20k | 20000 |" in table and "speedup" in table and "x GEMM" in table
    paths = bench.write_outputs(result, tmp_path)
    assert json.loads(paths["bench.json"].read_text())["rows"]
    png = paths["scaling.png"].read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_cli_bench_quick_and_bad_arguments(tmp_path, capsys):
    model = cpu_model()
    rc = main(["bench", "--model", str(model), "--no-real", "--sizes", "3k", "--baselines", "nn",
               "--repeats", "1", "--warmup", "0", "--no-memory", "--stream-frames", "0", "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| cpu | sim_3k | 3000 |" in out and (tmp_path / "bench.md").exists()
    assert main(["bench", "--model", str(model), "--baselines", "magic"]) == 2
    assert main(["bench", "--model", str(tmp_path / "missing.onnx")]) == 2
    assert main(["bench", "--model", str(model), "--sizes", "lots"]) == 2


def test_gemm_yardstick_is_a_float32_product_of_the_named_size():
    pytest.importorskip("onnx")
    from flowkit.bench.yardstick import gemm_call, gemm_size

    assert gemm_size(4.0) == 1260 and 2 * 1260 ** 3 == pytest.approx(4e9, rel=1e-3)
    call, flops = gemm_call(1, gflop=0.002)
    n = gemm_size(0.002)
    assert flops == 2 * n ** 3
    rng = np.random.default_rng(0)  # the yardstick's inputs (see gemm_call)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    out = call()
    assert out.dtype == np.float32 and np.allclose(out, a @ b, rtol=1e-4, atol=1e-3)


def test_network_rows_include_a_given_runtime():
    model = cpu_model()
    seen = []

    def factory(path):
        seen.append(path)
        return lambda arrays: np.zeros((len(arrays["points_t"]), 3), np.float32)

    cfg = bench.BenchConfig(models={"cpu": model}, clouds=[bench.sim_pair(3000)], baselines=(), repeats=1, warmup=0,
                            memory=False, progress=False, yardstick=False, networks={"fake": factory},
                            settle_s=0.0)
    rows = {r["method"]: r for r in bench.run(cfg)["rows"]}
    assert seen == [model] and rows["cpu network alone, fake"]["median_ms"] > 0
    assert rows["cpu"]["x_gemm"] is None and bench.GEMM_LABEL not in rows


def test_round_robin_pauses_untimed_after_spinning_calls(monkeypatch):
    from flowkit.bench import timing

    slept = []
    monkeypatch.setattr(timing.time, "sleep", lambda s: slept.append(s))
    wall, cpu = timing.round_robin({"a": lambda: None, "b": lambda: None}, repeats=3, warmup=1,
                                   single={"b": lambda: None}, pause_after={"b": 0.2})
    # After each warm-up and timed call of b, and after each of its one-thread runs: 2 x (1 + 3).
    assert slept.count(0.2) == 8 and len(wall["b"].runs_ms) == 3 and len(cpu["b"].runs_ms) == 3
