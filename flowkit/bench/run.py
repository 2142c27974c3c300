"""``flowkit bench``: every model and baseline on every cloud, timed in turns, with memory and the
stream against pairwise prediction."""
from __future__ import annotations

import statistics
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from flowkit.bench.memory import peak_rss_mb
from flowkit.bench.timing import environment, round_robin
from flowkit.eval.methods import NSFP_ITERATIONS

STAGES = ("validate", "compensate", "ground", "voxelize", "network", "gate", "refine", "assemble")
BASELINES = ("nn", "nsfp", "trackflow")
GEMM_LABEL = "GEMM 4 GFLOP (yardstick)"


@dataclass
class BenchConfig:
    models: dict                      # label -> ONNX path
    clouds: list                      # list of Cloud
    baselines: tuple = BASELINES
    threads: int = 2
    repeats: int = 7
    warmup: int = 1
    memory: bool = True
    nsfp_iterations: int = NSFP_ITERATIONS
    # TrackFlow's geometric detector and NSFP are slow on big clouds; NSFP runs on the real pairs only
    # (its cost is set by the iteration budget and its 8192-point samples, hardly by the cloud size).
    baseline_max_points: dict = field(default_factory=lambda: {"trackflow": 300_000, "nn": 10 ** 9})
    nsfp_clouds: tuple = ("real_a",)
    stream_frames: int = 0            # > 0: also time FlowStream on this many sim frames per model that has a stream pair
    stream_repeats: int | None = None  # repeats of the stream timing (None: ``repeats``)
    spin_variants: bool = False       # also time each model with onnxruntime's thread spinning on (the runtime default is off)
    # Also time each model without the runtime steps after its network: "LABEL no refine" (static gate
    # only) and "LABEL no gate or refine" (refine=False, static_gate=False).
    step_variants: bool = False
    # Time 4 GFLOP of float32 GEMM beside the methods on every cloud (flowkit.bench.yardstick) and
    # give each row's median as a multiple of it ("x GEMM"). Needs onnx; without it the column is empty.
    yardstick: bool = True
    # Also time each model's network alone on the cloud's prepared inputs: in flowkit's session, and
    # in an onnxruntime session with default settings, on every core ("LABEL network alone",
    # "LABEL network alone, ORT defaults").
    network_rows: bool = True
    # More "network alone" rows: runtime name -> factory(model path) giving a callable(arrays) -> flow,
    # for runtimes flowkit does not import itself (the command adds PyTorch eager with the same weights).
    networks: dict = field(default_factory=dict)
    # Untimed wait after every call, so that the next starts on idle cores: the threads some calls
    # leave behind keep spinning for a while after they return (onnxruntime's default session, the
    # "spin" variants, OpenMP and OpenBLAS pools) and would slow whatever runs next.
    settle_s: float = 0.3
    progress: bool = True

    def __post_init__(self):
        if not (isinstance(self.settle_s, (int, float)) and 0 <= self.settle_s < 60):
            raise ValueError(f"BenchConfig.settle_s must be a number of seconds from 0 to 60, got {self.settle_s!r}")


def _log(cfg: BenchConfig, text: str) -> None:
    if cfg.progress:
        print(text, file=sys.stderr, flush=True)


def run(cfg: BenchConfig) -> dict:
    """Run every model and baseline on every cloud; returns {"rows": [...], "stream": [...], "env": {...}}.

    On each cloud all methods are timed round-robin (run k of every method,
    then run k+1), so a change in machine load hits them alike and the ratios
    hold. Each row also has ``cpu_ms_1t``: median process CPU time of one call
    with one thread, which on a busy machine is close to what an idle core
    would take (wall time there is inflated by waiting for a core).
    """
    from flowkit.eval import methods as registry
    from flowkit.runtime.estimator import Estimator

    env = environment(threads=cfg.threads, repeats=cfg.repeats, warmup=cfg.warmup,
                      nsfp_iterations=cfg.nsfp_iterations)  # the load average at the start of the run
    estimators = {label: Estimator(path, num_threads=cfg.threads) for label, path in cfg.models.items()}
    single = {label: Estimator(path, num_threads=1) for label, path in cfg.models.items()}
    if cfg.spin_variants:
        for label, path in list(cfg.models.items()):
            estimators[f"{label} spin"] = Estimator(path, num_threads=cfg.threads, allow_spinning=True)
            single[f"{label} spin"] = Estimator(path, num_threads=1, allow_spinning=True)
    if cfg.step_variants:
        for label, path in list(cfg.models.items()):
            for suffix, kw in ((" no refine", dict(refine=False)), (" no gate or refine", dict(refine=False, static_gate=False))):
                estimators[label + suffix] = Estimator(path, num_threads=cfg.threads, **kw)
                single[label + suffix] = Estimator(path, num_threads=1, **kw)
    for name in cfg.baselines:
        if name not in BASELINES:
            raise ValueError(f"unknown baseline {name!r}; choose from {', '.join(BASELINES)}")
    options = {"nsfp": {"iterations": cfg.nsfp_iterations}}
    baselines = {name: registry.build(name, threads=cfg.threads, **options.get(name, {})) for name in cfg.baselines}
    baselines_1t = {name: registry.build(name, threads=1, **options.get(name, {})) for name in cfg.baselines}
    gemm, gemm_flops = _yardstick(cfg)
    networks = _networks(cfg, estimators) if cfg.network_rows or cfg.networks else {}
    rows = []
    for cloud in cfg.clouds:
        args = (cloud.pc_t, cloud.pc_t1)
        kw = {"ego_motion": cloud.ego_motion}
        # predict() is predict_details().flow, so timing predict_details is timing predict end to end,
        # and the same call gives the per-stage split.
        methods = [(label, "model", est.predict_details, single[label].predict) for label, est in estimators.items()]
        methods += [(name, "baseline", fn, baselines_1t[name]) for name, fn in baselines.items()
                    if cloud.points <= cfg.baseline_max_points.get(name, 10 ** 9)
                    and (name != "nsfp" or cloud.name in cfg.nsfp_clouds)]
        inputs = ({label: estimators[label].network_inputs(*args, **kw).arrays() for label in cfg.models}
                  if networks else {})
        methods += [(label, "network", _feed(fn, inputs[model]), None) for label, (model, fn) in networks.items()]
        if gemm is not None:
            methods.append((GEMM_LABEL, "yardstick", gemm, None))
        _log(cfg, f"[bench] {cloud.name} ({cloud.points} points): {', '.join(m[0] for m in methods)}")
        stages = {label: {s: [] for s in STAGES} for label in estimators}

        def keep_stages(label, out):
            if label in stages:
                for s in STAGES:
                    stages[label][s].append(out.timings_ms.get(s, 0.0))

        calls = {m[0]: m[2] if m[1] in ("network", "yardstick") else _bind(m[2], args, kw) for m in methods}
        wall, cpu = round_robin(calls, repeats=cfg.repeats, warmup=cfg.warmup,
                                single={m[0]: _bind(m[3], args, kw) for m in methods if m[3] is not None},
                                on_result=keep_stages, pause_after={m[0]: cfg.settle_s for m in methods})
        for label, kind, _, _ in methods:
            row = {"method": label, "kind": kind, "cloud": cloud.name, "points": cloud.points,
                   "median_ms": wall[label].median_ms, "min_ms": wall[label].min_ms,
                   "cpu_ms_1t": cpu[label].median_ms if label in cpu else None, "runs": cfg.repeats}
            if kind == "model":
                row["stages_ms"] = {s: float(statistics.median(v)) for s, v in stages[label].items()}
                if cfg.memory and label in cfg.models:
                    row.update(peak_rss_mb(cfg.models[label], cloud, threads=cfg.threads))
            rows.append(row)
    _add_ratios(rows)
    if gemm is not None:
        env["gemm_gflop"] = gemm_flops / 1e9
        env["gemm_gflops_per_s"] = float(statistics.median(
            gemm_flops / 1e6 / r["median_ms"] for r in rows if r["method"] == GEMM_LABEL))
    stream = []
    if cfg.stream_frames:
        for label, path in cfg.models.items():
            if not all(p.exists() for p in _stream_files(path)):
                _log(cfg, f"[bench] no streaming pair next to {path}: stream timing skipped "
                          f"(write it with: flowkit export-stream {path})")
            else:
                _log(cfg, f"[bench] stream vs pairwise for {label}")
                stream.append({"method": label, **time_stream(path, frames=cfg.stream_frames, threads=cfg.threads,
                                                              repeats=cfg.stream_repeats or cfg.repeats)})
    env["time_utc_end"] = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())
    return {"rows": rows, "stream": stream, "env": env}


def _bind(fn, args, kw):
    return lambda: fn(*args, **kw)


def _feed(fn, arrays):
    return lambda: fn(arrays)


def _yardstick(cfg: BenchConfig):
    """The GEMM call and its flops, or (None, None) when it is off or onnx is missing."""
    if not cfg.yardstick:
        return None, None
    from flowkit.bench.yardstick import gemm_call

    try:
        return gemm_call(cfg.threads)
    except ImportError:
        _log(cfg, "[bench] the GEMM yardstick needs the onnx package (pip install onnx): x GEMM left empty")
        return None, None


def _networks(cfg: BenchConfig, estimators: dict) -> dict:
    """{row label: (model label, callable(arrays) -> flow)} of the "network alone" rows."""
    import onnxruntime as ort

    out = {}
    for label, path in cfg.models.items():
        if cfg.network_rows:
            own = estimators[label].session  # the session predict runs
            out[f"{label} network alone"] = (label, lambda arrays, s=own: s.run(None, arrays)[0])
            # What a user who loads the file with onnxruntime and no options gets.
            plain = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
            out[f"{label} network alone, ORT defaults"] = (label, lambda arrays, s=plain: s.run(None, arrays)[0])
        for name, factory in cfg.networks.items():
            try:
                out[f"{label} network alone, {name}"] = (label, factory(path))
            except Exception as exc:  # a file that runtime cannot take (an int8 copy for PyTorch): one row less
                _log(cfg, f"[bench] no \"{label} network alone, {name}\" row: {type(exc).__name__}: {exc}")
    return out


def _stream_files(path):
    from flowkit.runtime.stream import stream_paths
    return stream_paths(path)


def _add_ratios(rows) -> None:
    nn = {r["cloud"]: r["median_ms"] for r in rows if r["method"] == "nn"}
    gemm = {r["cloud"]: r["median_ms"] for r in rows if r["method"] == GEMM_LABEL}
    for r in rows:
        base = nn.get(r["cloud"])
        r["x_nn"] = r["median_ms"] / base if base else None
        r["x_gemm"] = r["median_ms"] / gemm[r["cloud"]] if r["cloud"] in gemm else None


def time_stream(model, *, frames: int = 8, threads: int = 2, repeats: int = 7, seed: int = 0) -> dict:
    """FlowStream.push against pairwise predict on the same common-frame sim frames.

    Each repeat runs the whole sequence both ways (round-robin); reported are
    the median wall ms per pair with ``threads`` threads, the median process
    CPU ms per pair with one thread, the speedups, and the max abs difference
    of the two outputs.
    """
    from flowkit.runtime.estimator import Estimator
    from flowkit.runtime.stream import FlowStream
    from flowkit.sim.pairs import common_frame_sequence

    seq = common_frame_sequence(frames, seed=seed)
    pairs = len(seq) - 1

    def runners(n):
        est = Estimator(model, num_threads=n)
        # Spinning as the Estimator's session does (a like-for-like comparison), and FlowStream's default.
        streams = {"stream_spin": FlowStream(model, num_threads=n, allow_spinning=True),
                   "stream": FlowStream(model, num_threads=n)}

        def pairwise():
            return [est.predict(a, b) for a, b in zip(seq[:-1], seq[1:])]

        def streamed(stream):
            def go():
                stream.reset()
                return [f for f in (stream.push(pc) for pc in seq) if f is not None]
            return go
        return {"pairwise": pairwise, **{k: streamed(v) for k, v in streams.items()}}

    fns, fns1 = runners(threads), runners(1)
    ref, got = fns["pairwise"](), fns["stream"]()
    wall, cpu = round_robin(fns, repeats=repeats, warmup=0, single=fns1)
    # Per pair, not per sequence.
    med = {k: t.median_ms / pairs for k, t in wall.items()}
    med1 = {k: t.median_ms / pairs for k, t in cpu.items()}
    diff = max(float(np.nanmax(np.abs(g - r))) for g, r in zip(got, ref))
    return {"frames": len(seq), "points_per_frame": int(np.mean([len(p) for p in seq])),
            "pairwise_ms_per_pair": med["pairwise"], "stream_ms_per_pair": med["stream"],
            "speedup": med["pairwise"] / med["stream"],
            "stream_spin_ms_per_pair": med["stream_spin"], "speedup_spin": med["pairwise"] / med["stream_spin"],
            "pairwise_cpu_ms_1t": med1["pairwise"], "stream_cpu_ms_1t": med1["stream"],
            "speedup_cpu_1t": med1["pairwise"] / med1["stream"], "max_abs_diff_m": diff}
