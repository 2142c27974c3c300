"""The one timing loop of every flowkit benchmark, and what a benchmark says about its machine.

:func:`round_robin` times several calls in turns (run k of every call, then run k+1), so a
change in machine load hits them alike and their ratios hold on a busy machine. It records wall
time, and optionally process CPU time of a second, one-thread variant of each call, which on a
shared machine is close to what an idle core takes.
"""
from __future__ import annotations

import os
import platform
import statistics
import time
from dataclasses import dataclass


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


def round_robin(calls: dict, *, repeats: int = 7, warmup: int = 1, single: dict | None = None,
                on_result=None, pause_after: dict | None = None) -> tuple[dict, dict]:
    """Time every ``calls[name]()`` ``repeats`` times in turns, after ``warmup`` untimed turns.

    ``single[name]``, when given, is the one-thread variant of the call: it runs right after each
    timed call and its process CPU time is recorded. ``on_result(name, result)`` sees each timed
    call's result. ``pause_after[name]``: seconds to wait, untimed, after that call and after its
    one-thread variant: threads that a call leaves spinning after it returns (onnxruntime's
    default session, OpenMP, OpenBLAS) would otherwise take the cores from the next call.
    Returns ``({name: Timing of wall ms}, {name: Timing of CPU ms})``, the second empty without
    ``single``.
    """
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
    if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
        raise ValueError(f"warmup must be an integer >= 0, got {warmup!r}")
    single = single or {}
    pause_after = pause_after or {}
    for _ in range(warmup):
        for name, fn in calls.items():
            fn()
            time.sleep(pause_after.get(name, 0))
            if name in single:
                single[name]()
                time.sleep(pause_after.get(name, 0))
    wall = {name: [] for name in calls}
    cpu = {name: [] for name in single}
    for _ in range(repeats):
        for name, fn in calls.items():
            t0 = time.perf_counter()
            result = fn()
            wall[name].append(1e3 * (time.perf_counter() - t0))
            if on_result is not None:
                on_result(name, result)
            time.sleep(pause_after.get(name, 0))
            if name in single:
                c0 = time.process_time()
                single[name]()
                cpu[name].append(1e3 * (time.process_time() - c0))
                time.sleep(pause_after.get(name, 0))
    return {k: Timing(v) for k, v in wall.items()}, {k: Timing(v) for k, v in cpu.items()}


def time_calls(fn, *, repeats: int = 7, warmup: int = 1) -> tuple[Timing, object]:
    """Time one call: ``(Timing, the last result)``."""
    last = {}
    wall, _ = round_robin({"fn": fn}, repeats=repeats, warmup=warmup, on_result=lambda _, r: last.update(r=r))
    return wall["fn"], last.get("r")


def cpu_description() -> str:
    """The CPU model and the vector extensions that matter here (from /proc/cpuinfo on Linux)."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return platform.processor() or platform.machine()
    model = next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")),
                 platform.machine())
    flags = set(next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), []))
    ext = [f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni") if f in flags]
    return f"{model} ({', '.join(ext) or 'no AVX2'})"


def environment(**settings) -> dict:
    """Python and onnxruntime versions, the CPU, the load average and the UTC time, plus ``settings``."""
    import onnxruntime

    return {"python": platform.python_version(), "onnxruntime": onnxruntime.__version__, "cpu": cpu_description(),
            "cpu_count": os.cpu_count(), "load_avg": list(os.getloadavg()),
            "time_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()), **settings}
