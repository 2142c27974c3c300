"""``kill -9`` of the distillation pipeline at several points, training included: the resumed run
finishes with the same labels, the same trained weights and the same model as a run that was never
interrupted, so nothing was lost and nothing half-written was reused."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("scipy")
pytest.importorskip("tqdm")

TESTS = Path(__file__).resolve().parent


def run_pipeline(work: str) -> None:
    """The pipeline run that the test kills: a tiny student and teacher, sim data, no real pair."""
    from flowkit.runtime import preprocess as pp
    from flowkit.train.distill import DistillConfig, run
    from flowkit.train.student import FastFlow3DConfig
    from flowkit.train.train_loop import TrainConfig

    torch.set_num_threads(1)
    student = FastFlow3DConfig(name="tiny", grid=pp.Grid(x_range=(-12.8, 12.8), y_range=(-12.8, 12.8),
                                                         pillar_size=(0.4, 0.4)),
                               pillar_channels=8, encoder_channels=(8, 16, 16), encoder_blocks=(1, 1, 1))
    teacher = dict(width=32, depth=3, window=2, cycle_weight=0.01, lr=2e-3, max_epochs=4, patience=5,
                   min_delta=1e-4, sample=512, seed=0)
    cfg = DistillConfig(out=Path(work) / "tiny.onnx", work=Path(work) / "work", student=student, sim_train=2,
                        sim_val=1, sim_test=1, frames=3, workers=1, teacher_config=teacher, eval_teachers=False,
                        eval_icp=False, real_pair=None, progress=False, card=True, command="kill test",
                        # A checkpoint every 4th step, so a kill loses the steps since the last one
                        # (a checkpoint after every step would hide a lost interval).
                        train=TrainConfig(steps=40, batch_size=2, lr=3e-3, warmup=2, val_every=20,
                                          checkpoint_every=4, checkpoint_seconds=0.0, num_threads=1))
    run(cfg)


def _start(work: Path) -> subprocess.Popen:
    code = f"import sys; sys.path.insert(0, {str(TESTS)!r}); from test_kill_resume import run_pipeline; run_pipeline({str(work)!r})"
    env = {**os.environ, "PYTHONHASHSEED": "0", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _finish(proc: subprocess.Popen) -> None:
    _, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err.decode()[-3000:]


def _kill_when(proc: subprocess.Popen, ready, timeout: float = 600) -> bool:
    """SIGKILL ``proc`` as soon as ``ready()`` holds; False if it finished first."""
    t0 = time.monotonic()
    while proc.poll() is None and time.monotonic() - t0 < timeout:
        if ready():
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return True
        time.sleep(0.01)
    return False


def _labels(work: Path) -> dict:
    out = {}
    for f in sorted((work / "work" / "labels").rglob("*.npz")):
        with np.load(f) as d:
            out[str(f.relative_to(work))] = d["flow"].copy()
    return out


def _weights(work: Path) -> dict:
    from flowkit.train.train_loop import load_checkpoint

    ck = load_checkpoint(work / "work" / "checkpoints" / "tiny.pt")
    return {k: v.clone() for k, v in ck["model"].items()}, ck["state"]["step"]


@pytest.mark.slow
def test_kill_9_anywhere_then_resume_gives_the_uninterrupted_result(tmp_path):
    ref = tmp_path / "ref"
    _finish(_start(ref))

    killed = tmp_path / "killed"
    labels_dir = killed / "work" / "labels"
    ck = killed / "work" / "checkpoints" / "tiny.pt"
    kills = []
    n_labels = len(_labels(ref))
    # 1: while the first sequences are labelled (some label files written, not all).
    proc = _start(killed)
    kills.append(_kill_when(proc, lambda: labels_dir.exists() and any(labels_dir.rglob("000000.npz"))))
    assert 0 < len(_labels(killed)) < n_labels  # it landed mid-labelling
    # 2 and 3: in training, a little after a checkpoint, so the steps since it are lost and run again
    # (a kill right at a checkpoint would lose nothing).
    for _ in range(2):
        proc = _start(killed)
        mtime = ck.stat().st_mtime_ns if ck.exists() else 0
        ready = []

        def later():
            if ck.exists() and ck.stat().st_mtime_ns != mtime and not ready:
                ready.append(time.monotonic())
            return bool(ready) and time.monotonic() - ready[0] > 0.3

        kills.append(_kill_when(proc, later))
        assert 0 < _weights(killed)[1] < 40  # it landed mid-training
    _finish(_start(killed))
    assert all(kills), kills  # every kill landed before the run had finished

    assert _labels(killed).keys() == _labels(ref).keys()
    assert all(np.array_equal(a, b) for a, b in zip(_labels(killed).values(), _labels(ref).values()))
    (w_ref, steps_ref), (w_killed, steps_killed) = _weights(ref), _weights(killed)
    assert steps_ref == steps_killed == 40
    assert w_ref.keys() == w_killed.keys() and all(torch.equal(w_ref[k], w_killed[k]) for k in w_ref)

    import flowkit
    from flowkit.sim import make_sequence

    frames = make_sequence(5, frames=2)
    a = flowkit.Estimator(ref / "tiny.onnx", num_threads=1).predict(frames[0].points, frames[1].points)
    b = flowkit.Estimator(killed / "tiny.onnx", num_threads=1).predict(frames[0].points, frames[1].points)
    assert np.array_equal(a, b)
