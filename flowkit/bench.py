"""Latency and memory measurement for flowkit models and the baselines.

The library behind ``flowkit bench`` and ``benchmarks/scaling.py``; a latency
script only has to build a :class:`BenchConfig` and call :func:`run`.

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
  configuration (its VmHWM; see :func:`_peak_rss_mb`), so one
  configuration's memory does not leak into another's figure. It counts
  everything the process holds: Python, numpy, onnxruntime, the model and the
  two input clouds.
- **Baselines timed in the same run**, on the same clouds: nearest neighbour
  (:func:`flowkit.baselines.nearest_neighbor_flow`), NSFP with a fixed small
  iteration budget (:func:`nsfp_flow`, 20 steps by default, no early stop;
  needs torch; on the real pair a only) and TrackFlow
  (:class:`flowkit.TrackFlow`). Ratios against nearest neighbour are printed,
  because absolute times on a shared machine move with its load.
- Optionally the **stream**: :class:`flowkit.stream.FlowStream` per frame
  against pairwise ``predict`` on the same frames.

Clouds: the real Argoverse 2 pairs (when present) and synthetic pairs of a
chosen size (:func:`sim_pair`: a rendered street sweep pair, subsampled, or
tiled with 2 cm jitter above the sweep's size).
"""
from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REAL_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
DEFAULT_SIZES = (10_000, 50_000, 100_000, 300_000, 1_000_000)
STAGES = ("validate", "compensate", "ground", "voxelize", "network", "gate", "refine", "assemble")
BASELINES = ("nn", "nsfp", "trackflow")
NSFP_ITERATIONS = 20


# ----------------------------------------------------------------------------- timing

@dataclass
class Timing:
    """Milliseconds of ``len(runs_ms)`` timed runs (after the warm-up)."""

    runs_ms: list

    @property
    def median_ms(self) -> float:
        return float(statistics.median(self.runs_ms))

    @property
    def min_ms(self) -> float:
        return float(min(self.runs_ms))


def time_calls(fn, *, repeats: int = 7, warmup: int = 1) -> tuple[Timing, object]:
    """Call ``fn()`` ``warmup`` times untimed, then ``repeats`` times timed; returns (timing, last result)."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    result = None
    for _ in range(warmup):
        result = fn()
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        runs.append(1e3 * (time.perf_counter() - t0))
    return Timing(runs), result


def time_predict(estimator, pc_t, pc_t1, *, ego_motion=None, repeats: int = 7, warmup: int = 1) -> dict:
    """Median end-to-end ``predict`` ms and median ms per stage (from ``predict_details``).

    The end-to-end figure times ``predict`` itself; the stage figures come
    from separate ``predict_details`` calls, so they add up to about, not
    exactly, the end-to-end median.
    """
    e2e, _ = time_calls(lambda: estimator.predict(pc_t, pc_t1, ego_motion=ego_motion), repeats=repeats, warmup=warmup)
    stages = {s: [] for s in STAGES}
    for _ in range(repeats):
        t = estimator.predict_details(pc_t, pc_t1, ego_motion=ego_motion).timings_ms
        for s in STAGES:
            stages[s].append(t.get(s, 0.0))
    return {"median_ms": e2e.median_ms, "min_ms": e2e.min_ms, "runs": repeats,
            "stages_ms": {s: float(statistics.median(v)) for s, v in stages.items()}}


# ----------------------------------------------------------------------------- clouds

@dataclass
class Cloud:
    """One benchmark input: a pair of clouds and the ego motion to pass (None: one common frame)."""

    name: str
    pc_t: np.ndarray
    pc_t1: np.ndarray
    ego_motion: np.ndarray | None = None

    @property
    def points(self) -> int:
        return len(self.pc_t)


def real_clouds(directory=REAL_DIR) -> list[Cloud]:
    """The real pairs: a (compensated, ground already removed) and b (raw sweeps, 4 columns)."""
    out = []
    for name, file in (("real_a", "av2_pair_a.npz"), ("real_b", "av2_pair_b_unlabeled.npz")):
        path = Path(directory) / file
        if path.exists():
            with np.load(path) as d:
                out.append(Cloud(name, d["pc0"], d["pc1"]))
    return out


_SIM_CACHE: dict = {}


def _sim_base(sensor: str, seed: int):
    key = (sensor, seed)
    if key not in _SIM_CACHE:
        from flowkit.frame import ego_motion
        from flowkit.sim import make_sequence

        f0, f1 = make_sequence(seed, frames=2, sensor=sensor)
        _SIM_CACHE[key] = (f0.xyz, f1.xyz, ego_motion(f0, f1))
    return _SIM_CACHE[key]


def _resize(xyz: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if n <= len(xyz):
        return xyz[np.sort(rng.choice(len(xyz), n, replace=False))]
    # Tile the sweep with small jitter: a denser scan of the same surfaces, as a
    # higher-resolution sensor would give.
    reps = xyz[rng.integers(0, len(xyz), n - len(xyz))]
    reps = reps + rng.normal(0.0, 0.02, reps.shape).astype(np.float32)
    return np.concatenate([xyz, reps])


def sim_pair(num_points: int, *, seed: int = 0, sensor: str | None = None) -> Cloud:
    """A synthetic street pair with ``num_points`` points per cloud, raw ego frames, with its ego motion.

    Rendered with the vlp32 preset up to 50k points and vls128 above
    (``sensor`` overrides), then subsampled or tiled to size.
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    sensor = sensor or ("vlp32" if num_points <= 50_000 else "vls128")
    a, b, T = _sim_base(sensor, seed)
    rng = np.random.default_rng([seed, num_points])
    return Cloud(f"sim_{_short(num_points)}", _resize(a, num_points, rng), _resize(b, num_points, rng), T)


def _short(n: int) -> str:
    return f"{n // 1_000_000}M" if n % 1_000_000 == 0 else f"{n // 1000}k" if n % 1000 == 0 else str(n)


def parse_size(text: str) -> int:
    """'50k' -> 50000, '1M' -> 1000000, '1234' -> 1234."""
    t = str(text).strip().lower()
    mult = 1_000_000 if t.endswith("m") else 1000 if t.endswith("k") else 1
    try:
        value = float(t.rstrip("km")) * mult
    except ValueError:
        raise ValueError(f"cannot read point count {text!r} (use e.g. 10k, 300k, 1M)") from None
    if value < 1 or value != int(value):
        raise ValueError(f"point count must be a positive whole number, got {text!r}")
    return int(value)


# ----------------------------------------------------------------------------- baselines

def nsfp_flow(pc_t, pc_t1, *, ego_motion=None, iterations: int = NSFP_ITERATIONS, num_threads: int = 2):
    """NSFP on one pair with a fixed budget of ``iterations`` optimizer steps (no early stop).

    Compensates ``pc_t`` with ``ego_motion``, removes ground from both clouds
    (NSFP expects that), fits, and returns AV2-convention flow for every row;
    ground and non-finite rows get ego-only flow / NaN. Needs torch.
    """
    from flowkit.geometry import as_points, finite_rows, transform
    from flowkit.ground import ground_mask
    from flowkit.train.teachers import NSFP

    a = as_points(pc_t, "pc_t")[:, :3].astype(np.float64)
    b = as_points(pc_t1, "pc_t1")[:, :3].astype(np.float32)
    T = np.eye(4) if ego_motion is None else np.asarray(ego_motion, np.float64)
    fa = finite_rows(a)
    moved = transform(T, np.where(fa[:, None], a, 0.0)).astype(np.float32)
    flow = (moved - a).astype(np.float32)
    src = fa.copy()
    src[fa] = ~ground_mask(moved[fa])
    b = b[finite_rows(b)]
    b = b[~ground_mask(b)]
    if src.any() and len(b):
        nsfp = NSFP(max_iters=int(iterations), patience=10 ** 9, num_threads=num_threads)
        flow[src] += nsfp.fit(moved[src], b)
    flow[~fa] = np.nan
    return flow


def baseline_method(name: str, *, threads: int = 2, nsfp_iterations: int = NSFP_ITERATIONS):
    """``f(pc_t, pc_t1, ego_motion=...)`` for a baseline name in :data:`BASELINES`."""
    if name == "nn":
        from flowkit.baselines import nearest_neighbor_flow
        return nearest_neighbor_flow
    if name == "trackflow":
        from flowkit.trackflow import TrackFlow
        tf = TrackFlow()
        return tf.predict
    if name == "nsfp":
        return lambda a, b, ego_motion=None: nsfp_flow(a, b, ego_motion=ego_motion, iterations=nsfp_iterations,
                                                       num_threads=threads)
    raise ValueError(f"unknown baseline {name!r}; choose from {list(BASELINES)}")


# ----------------------------------------------------------------------------- memory

def peak_rss_mb(model, cloud: Cloud, *, threads: int = 2, runs: int = 2) -> dict:
    """Peak RSS (MB) of a fresh process that loads ``model`` and predicts ``cloud`` ``runs`` times.

    Also reports the RSS after imports, model load and input load (before the
    first predict), so the share of predict itself is visible.
    """
    with tempfile.TemporaryDirectory() as tmp:
        inputs = Path(tmp) / "pair.npz"
        arrays = {"pc_t": cloud.pc_t, "pc_t1": cloud.pc_t1}
        if cloud.ego_motion is not None:
            arrays["ego_motion"] = cloud.ego_motion
        np.savez(inputs, **arrays)
        cmd = [sys.executable, "-m", "flowkit.bench", "--rss-child", str(model), str(inputs), str(threads), str(runs)]
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"memory measurement failed for {model} on {cloud.name}: {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _peak_rss_mb() -> float:
    """This process's peak resident set size in MB.

    Linux: VmHWM of /proc/self/status, the high-water mark of this program's
    own memory. ``getrusage``'s ru_maxrss is not used there because Linux
    carries it across fork + exec, so a child started by a big parent would
    report the parent's peak.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kB on Linux, bytes on macOS
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0


def _rss_child(model: str, inputs: str, threads: str, runs: str) -> None:
    from flowkit.estimator import Estimator

    est = Estimator(model, num_threads=int(threads))
    with np.load(inputs) as d:
        pc_t, pc_t1 = d["pc_t"], d["pc_t1"]
        ego = d["ego_motion"] if "ego_motion" in d else None
    before = _peak_rss_mb()
    for _ in range(int(runs)):
        est.predict(pc_t, pc_t1, ego_motion=ego)
    print(json.dumps({"rss_before_predict_mb": before, "peak_rss_mb": _peak_rss_mb()}))


# ----------------------------------------------------------------------------- models

def export_random(config: str, path, *, stream: bool = False, seed: int = 0) -> Path:
    """Export a FastFlow3D ``config`` (a name in ``flowkit.train.student.CONFIGS``) with random weights to ``path`` (needs torch).

    For latency and memory the weights do not matter, only the architecture.
    BatchNorm statistics are randomized too, so the graph is not degenerate.
    ``stream=True`` also writes the streaming pair next to it.
    """
    import torch

    from flowkit.train.export_onnx import export
    from flowkit.train.student import FastFlow3D

    torch.manual_seed(seed)
    model = FastFlow3D(config).eval()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    path = Path(path)
    export(model, path, name=f"{config}-random", training_summary={"trained": False, "note": "random weights, for benchmarks/tests"})
    if stream:
        from flowkit.train.export_stream import export_stream
        export_stream(model, path)
    return path


# ----------------------------------------------------------------------------- the run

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
    # only) and "LABEL network only" (refine=False, static_gate=False).
    step_variants: bool = False
    progress: bool = True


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
    from flowkit.estimator import Estimator

    env = environment(cfg)  # load average at the start of the run
    estimators = {label: Estimator(path, num_threads=cfg.threads) for label, path in cfg.models.items()}
    single = {label: Estimator(path, num_threads=1) for label, path in cfg.models.items()}
    if cfg.spin_variants:
        for label, path in list(cfg.models.items()):
            estimators[f"{label} spin"] = Estimator(path, num_threads=cfg.threads, allow_spinning=True)
            single[f"{label} spin"] = Estimator(path, num_threads=1, allow_spinning=True)
    if cfg.step_variants:
        for label, path in list(cfg.models.items()):
            for suffix, kw in ((" no refine", dict(refine=False)), (" network only", dict(refine=False, static_gate=False))):
                estimators[label + suffix] = Estimator(path, num_threads=cfg.threads, **kw)
                single[label + suffix] = Estimator(path, num_threads=1, **kw)
    baselines = {name: baseline_method(name, threads=cfg.threads, nsfp_iterations=cfg.nsfp_iterations)
                 for name in cfg.baselines}
    baselines_1t = {name: baseline_method(name, threads=1, nsfp_iterations=cfg.nsfp_iterations)
                    for name in cfg.baselines}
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
        _log(cfg, f"[bench] {cloud.name} ({cloud.points} points): {', '.join(m[0] for m in methods)}")
        wall = {m[0]: [] for m in methods}
        cpu = {m[0]: [] for m in methods}
        stages = {label: {s: [] for s in STAGES} for label in estimators}
        for label, _, fn, fn1 in methods:
            for _ in range(cfg.warmup):
                fn(*args, **kw)
                fn1(*args, **kw)
        for _ in range(cfg.repeats):
            for label, kind, fn, fn1 in methods:
                t0 = time.perf_counter()
                out = fn(*args, **kw)
                wall[label].append(1e3 * (time.perf_counter() - t0))
                if kind == "model":
                    for s in STAGES:
                        stages[label][s].append(out.timings_ms.get(s, 0.0))
                c0 = time.process_time()
                fn1(*args, **kw)
                cpu[label].append(1e3 * (time.process_time() - c0))
        for label, kind, _, _ in methods:
            row = {"method": label, "kind": kind, "cloud": cloud.name, "points": cloud.points,
                   "median_ms": float(statistics.median(wall[label])), "min_ms": float(min(wall[label])),
                   "cpu_ms_1t": float(statistics.median(cpu[label])), "runs": cfg.repeats}
            if kind == "model":
                row["stages_ms"] = {s: float(statistics.median(v)) for s, v in stages[label].items()}
                if cfg.memory and label in cfg.models:
                    row.update(peak_rss_mb(cfg.models[label], cloud, threads=cfg.threads))
            rows.append(row)
    _add_ratios(rows)
    stream = []
    if cfg.stream_frames:
        for label, path in cfg.models.items():
            if not all(p.exists() for p in _stream_files(path)):
                _log(cfg, f"[bench] no streaming pair next to {path}: stream timing skipped "
                          f"(write it with: python -m flowkit.train.export_stream {path})")
            else:
                _log(cfg, f"[bench] stream vs pairwise for {label}")
                stream.append({"method": label, **time_stream(path, frames=cfg.stream_frames, threads=cfg.threads,
                                                              repeats=cfg.stream_repeats or cfg.repeats)})
    env["time_utc_end"] = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())
    return {"rows": rows, "stream": stream, "env": env}


def _stream_files(path):
    from flowkit.stream import stream_paths
    return stream_paths(path)


def _add_ratios(rows) -> None:
    nn = {r["cloud"]: r["median_ms"] for r in rows if r["method"] == "nn"}
    for r in rows:
        base = nn.get(r["cloud"])
        r["x_nn"] = r["median_ms"] / base if base else None


def common_frame_sequence(frames: int, *, seed: int = 0, sensor: str = "vlp32") -> list[np.ndarray]:
    """A sim sequence with every sweep moved into the first sweep's ego frame (what a stream needs)."""
    from flowkit.geometry import invert_rigid, transform
    from flowkit.sim import make_sequence

    seq = make_sequence(seed, frames=frames, sensor=sensor)
    ref = invert_rigid(seq[0].pose)
    return [transform(ref @ f.pose, f.xyz.astype(np.float64)).astype(np.float32) for f in seq]


def time_stream(model, *, frames: int = 8, threads: int = 2, repeats: int = 7, seed: int = 0) -> dict:
    """FlowStream.push against pairwise predict on the same common-frame sim frames.

    Each repeat runs the whole sequence both ways (round-robin); reported are
    the median wall ms per pair with ``threads`` threads, the median process
    CPU ms per pair with one thread, the speedups, and the max abs difference
    of the two outputs.
    """
    from flowkit.estimator import Estimator
    from flowkit.stream import FlowStream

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
    for f in fns1.values():
        f()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeats):
        for key in fns:
            t0 = time.perf_counter()
            fns[key]()
            wall[key].append(1e3 * (time.perf_counter() - t0) / pairs)
            c0 = time.process_time()
            fns1[key]()
            cpu[key].append(1e3 * (time.process_time() - c0) / pairs)
    diff = max(float(np.nanmax(np.abs(g - r))) for g, r in zip(got, ref))
    med = {k: float(statistics.median(v)) for k, v in wall.items()}
    med1 = {k: float(statistics.median(v)) for k, v in cpu.items()}
    return {"frames": len(seq), "points_per_frame": int(np.mean([len(p) for p in seq])),
            "pairwise_ms_per_pair": med["pairwise"], "stream_ms_per_pair": med["stream"],
            "speedup": med["pairwise"] / med["stream"],
            "stream_spin_ms_per_pair": med["stream_spin"], "speedup_spin": med["pairwise"] / med["stream_spin"],
            "pairwise_cpu_ms_1t": med1["pairwise"], "stream_cpu_ms_1t": med1["stream"],
            "speedup_cpu_1t": med1["pairwise"] / med1["stream"], "max_abs_diff_m": diff}


def cpu_description() -> str:
    """The CPU model and its vector extensions that matter here (from /proc/cpuinfo on Linux)."""
    import platform

    try:
        text = open("/proc/cpuinfo").read()
    except OSError:
        return platform.processor() or platform.machine()
    model = next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")),
                 platform.machine())
    flags = set(next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), []))
    ext = [f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni") if f in flags]
    return f"{model} ({', '.join(ext) or 'no AVX2'})"


def environment(cfg: BenchConfig) -> dict:
    import platform

    import onnxruntime

    return {"python": platform.python_version(), "onnxruntime": onnxruntime.__version__, "cpu": cpu_description(),
            "cpu_count": os.cpu_count(), "threads": cfg.threads, "repeats": cfg.repeats, "warmup": cfg.warmup,
            "load_avg": list(os.getloadavg()), "nsfp_iterations": cfg.nsfp_iterations,
            "time_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}


# ----------------------------------------------------------------------------- reports

def _fmt(x, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def format_table(result: dict) -> str:
    """Markdown tables: latency per method and cloud, stage breakdown, stream speedup."""
    rows = result["rows"]
    lines = ["| method | cloud | points | median ms | min ms | x NN | CPU ms, 1 thread | peak RSS MB |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['cloud']} | {r['points']} | {_fmt(r['median_ms'])} | {_fmt(r['min_ms'])} "
                     f"| {_fmt(r.get('x_nn'), 2)} | {_fmt(r.get('cpu_ms_1t'))} | {_fmt(r.get('peak_rss_mb'), 0)} |")
    models = [r for r in rows if r["kind"] == "model"]
    if models:
        lines += ["", f"Per-stage medians (ms, {result.get('env', {}).get('threads')} threads) from predict_details:", "",
                  "| method | cloud | " + " | ".join(STAGES) + " |",
                  "| --- | --- | " + " | ".join("---:" for _ in STAGES) + " |"]
        for r in models:
            lines.append(f"| {r['method']} | {r['cloud']} | " + " | ".join(_fmt(r["stages_ms"][s]) for s in STAGES) + " |")
    if result.get("stream"):
        lines += ["", "Streaming (FlowStream.push) against pairwise predict, common-frame sim frames:", "",
                  "| model | frames | points/frame | pairwise ms/pair | stream ms/pair (spinning on) "
                  "| speedup | stream ms/pair (default: no spinning) | speedup | "
                  "pairwise CPU ms, 1 thread | stream CPU ms, 1 thread | speedup (CPU) | max abs diff m |",
                  "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for s in result["stream"]:
            lines.append(f"| {s['method']} | {s['frames']} | {s['points_per_frame']} | {_fmt(s['pairwise_ms_per_pair'])} | "
                         f"{_fmt(s['stream_spin_ms_per_pair'])} | {_fmt(s['speedup_spin'], 2)} | "
                         f"{_fmt(s['stream_ms_per_pair'])} | {_fmt(s['speedup'], 2)} | {_fmt(s['pairwise_cpu_ms_1t'])} | "
                         f"{_fmt(s['stream_cpu_ms_1t'])} | {_fmt(s['speedup_cpu_1t'], 2)} | {s['max_abs_diff_m']:.2g} |")
    env = result.get("env", {})
    if env:
        lines += ["", f"CPU: {env.get('cpu', '?')}; {env.get('threads')} threads, median of {env.get('repeats')} runs after {env.get('warmup')} "
                  f"warm-up; load average at start {env.get('load_avg')}; NSFP budget {env.get('nsfp_iterations')} "
                  f"iterations; {env.get('time_utc')} - {env.get('time_utc_end', '?')} UTC"]
    return "\n".join(lines)


def plot_scaling(result: dict, path) -> Path:
    """Scaling curves on the sim clouds, one line per method (log-log): wall ms with the benchmark's
    threads, and one-thread CPU ms; then the stage breakdown of each model. Needs matplotlib."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in result["rows"] if r["cloud"].startswith("sim_")]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    models = [m for m in methods if any(r["kind"] == "model" and r["method"] == m for r in rows)]
    panels = 2 + len(models)
    ncols = min(3, panels)
    nrows = -(-panels // ncols)
    fig, grid = plt.subplots(nrows, ncols, figsize=(5.4 * ncols, 4.3 * nrows), squeeze=False)
    axes = grid.ravel()
    for ax in axes[panels:]:
        ax.axis("off")
    for ax, key, ylabel, title in (
            (axes[0], "median_ms", "median wall ms per pair", f"wall time, {result['env'].get('threads')} threads"),
            (axes[1], "cpu_ms_1t", "median CPU ms per pair", "CPU time, 1 thread (load-independent)")):
        for m in methods:
            pts = sorted((r["points"], r[key]) for r in rows if r["method"] == m and r.get(key))
            ax.plot([p for p, _ in pts], [t for _, t in pts], marker="o", label=m)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("points per cloud")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    for ax, m in zip(axes[2:panels], models):
        mr = sorted((r for r in rows if r["method"] == m), key=lambda r: r["points"])
        x = np.arange(len(mr))
        bottom = np.zeros(len(mr))
        for s in STAGES:
            v = np.array([r["stages_ms"][s] for r in mr])
            ax.bar(x, v, bottom=bottom, label=s)
            bottom += v
        ax.set_xticks(x, [r["cloud"].replace("sim_", "") for r in mr])
        ax.set_ylabel(f"wall ms, median per stage, {result['env'].get('threads')} threads")
        ax.set_title(f"{m}: where the time goes")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def write_outputs(result: dict, out_dir) -> dict:
    """bench.md, bench.json and scaling.png under ``out_dir`` (each written atomically)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, text in (("bench.md", format_table(result)), ("bench.json", json.dumps(result, indent=1))):
        tmp = out / (name + ".tmp")
        tmp.write_text(text + "\n")
        os.replace(tmp, out / name)
        paths[name] = out / name
    if any(r["cloud"].startswith("sim_") for r in result["rows"]):
        try:
            paths["scaling.png"] = plot_scaling(result, out / "scaling.png")
        except ImportError:
            pass
    return paths


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--rss-child":
        _rss_child(*sys.argv[2:])
    else:
        print("usage: flowkit bench --help", file=sys.stderr)
        raise SystemExit(2)
