"""Peak memory of one model on one cloud, measured in a fresh process per configuration.

A fresh process per figure keeps one configuration's memory out of another's. The figure counts
everything that process holds: Python, numpy, onnxruntime, the model and the two input clouds.
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def peak_rss_mb(model, cloud, *, threads: int = 2, runs: int = 2) -> dict:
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
        cmd = [sys.executable, "-m", "flowkit.bench.memory", "--rss-child", str(model), str(inputs), str(threads), str(runs)]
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
    from flowkit.runtime.estimator import Estimator

    est = Estimator(model, num_threads=int(threads))
    with np.load(inputs) as d:
        pc_t, pc_t1 = d["pc_t"], d["pc_t1"]
        ego = d["ego_motion"] if "ego_motion" in d else None
    before = _peak_rss_mb()
    for _ in range(int(runs)):
        est.predict(pc_t, pc_t1, ego_motion=ego)
    print(json.dumps({"rss_before_predict_mb": before, "peak_rss_mb": _peak_rss_mb()}))


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--rss-child":
        _rss_child(*sys.argv[2:])
    else:
        print("usage: python -m flowkit.bench.memory --rss-child MODEL INPUTS THREADS RUNS", file=sys.stderr)
        raise SystemExit(2)
