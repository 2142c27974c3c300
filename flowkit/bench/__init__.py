"""Latency and memory measurement for flowkit models and the baselines.

The library behind ``flowkit bench`` and ``benchmarks/scaling.py``; a latency
script only has to build a :class:`BenchConfig` and call :func:`run`. Its modules: ``timing``
(the one timing loop), ``clouds``, ``memory``, ``yardstick``, ``run`` and ``report``.

What is measured, and how:

- **End-to-end** ``Estimator.predict`` wall time, and the time of each stage
  from ``Estimator.predict_details(...).timings_ms`` (validate, compensate,
  ground, voxelize, network = the ONNX run, assemble = scatter back to every
  input row). Every figure is the **median of ``repeats`` runs after
  ``warmup`` runs**; on each cloud the methods are timed round-robin, so a
  change in machine load hits all of them alike.
- **CPU time with one thread** (``cpu_ms_1t``): process CPU time of one call
  with one onnxruntime / torch thread. On a machine shared with other work,
  wall time includes waiting for a core; this figure does not, and is close
  to what an idle core takes.
- **Peak RSS** of one model on one cloud, measured in a fresh subprocess per
  configuration (its VmHWM; see :mod:`flowkit.bench.memory`), so one
  configuration's memory does not leak into another's figure. It counts
  everything the process holds: Python, numpy, onnxruntime, the model and the
  two input clouds.
- **Baselines timed in the same run**, on the same clouds: nearest neighbour
  , NSFP with a fixed small iteration budget (no early stop; needs torch; on the
  real pair a only) and TrackFlow, all from :mod:`flowkit.eval.methods`. Ratios against nearest neighbour are printed,
  because absolute times on a shared machine move with its load.
- **The GEMM yardstick** (:mod:`flowkit.bench.yardstick`): 4 GFLOP of float32 matrix product
  through onnxruntime on the same threads, timed in turns with the methods on every cloud. Each
  row's ``x_gemm`` is its median over the yardstick's: a figure that stays comparable across
  machines and loads, and says how far a method is from the arithmetic the CPU can do.
- **The network alone** on the cloud's prepared inputs, in flowkit's session, in an onnxruntime
  session with default settings, and in any runtime given in ``BenchConfig.networks`` (the
  command adds the same weights in PyTorch eager, :func:`flowkit.train.export.weights.student_from_onnx`).
- Optionally the **stream**: :class:`flowkit.runtime.stream.FlowStream` per frame
  against pairwise ``predict`` on the same frames.

Clouds: the real Argoverse 2 pairs (when present) and synthetic pairs of a
chosen size (:func:`flowkit.sim.pairs.street_pair`).
"""
from __future__ import annotations

from flowkit.bench.clouds import Cloud, parse_size, real_clouds, sim_pair
from flowkit.bench.memory import peak_rss_mb
from flowkit.bench.report import format_table, plot_scaling, write_outputs
from flowkit.bench.run import BASELINES, GEMM_LABEL, STAGES, BenchConfig, run, time_stream
from flowkit.bench.timing import Timing, cpu_description, environment, round_robin, time_calls

__all__ = ["BASELINES", "GEMM_LABEL", "STAGES", "BenchConfig", "Cloud", "Timing", "cpu_description", "environment", "format_table",
           "parse_size", "peak_rss_mb", "plot_scaling", "real_clouds", "round_robin", "run", "sim_pair", "time_calls",
           "time_stream", "write_outputs"]
