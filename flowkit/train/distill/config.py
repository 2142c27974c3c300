"""What a distillation run is: the teacher configs the pipeline pins and :class:`DistillConfig`."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from flowkit.eval.evaluation import DEFAULT_REAL_PAIR
from flowkit.train import data as D
from flowkit.train.train_loop import TrainConfig

# Teacher configs the pipeline uses by default. Spelled out in full (not left to
# the teachers' defaults) so that the pseudo-label store's config hash, and
# therefore every cached label, survives a change of those defaults.
TEACHER_CONFIGS = {
    # EulerFlow, then the runtime's gate, refinement and search on each pair (steps=True): better
    # than the bare field on sim TEST (docs/teachers.md, "The teacher table").
    # min_steps: a sequence shorter than 10 frames still gets the 600 optimizer steps of a 10-frame one.
    "eulerflow": dict(width=128, depth=8, window=3, cycle_weight=0.01, lr=1e-3, max_epochs=60,
                      patience=10, min_delta=1e-4, sample=2048, seed=0, steps=True, min_steps=600),
    # NSFP: the published optimizer settings with the iteration budget and loss sample size
    # that docs/teachers.md measured to converge on CPU.
    "nsfp": dict(width=128, depth=8, lr=8e-3, max_iters=450, patience=100, min_delta=5e-5, ema=0.9,
                 sample=4096, seed=0),
    # A flowkit ONNX model as the teacher (self-training); its file is named with
    # --teacher-config '{"path": "models/zeroflow_ensemble.onnx"}'.
    "model": dict(),
}
# --quick: a smaller field and budget, only to exercise every stage end to end.
QUICK_TEACHER_CONFIGS = {
    "eulerflow": dict(width=64, depth=4, window=3, cycle_weight=0.01, lr=2e-3, max_epochs=15,
                      patience=5, min_delta=1e-4, sample=1024, seed=0, steps=True),
    "nsfp": dict(width=64, depth=4, lr=8e-3, max_iters=150, patience=50, min_delta=5e-5, ema=0.9,
                 sample=2048, seed=0),
    "model": dict(),
}


@dataclass
class DistillConfig:
    out: Path = Path("models/zeroflow.onnx")
    work: Path = Path("runs/distill")
    data: Path | None = None          # user sequences; None: the sim train split
    sim_train: int = 8                # sequences of the sim train split
    sim_train_indices: tuple | None = None  # or: these positions of the train split
    sim_val: int = 2
    sim_test: int = 3
    frames: int = D.SIM_FRAMES        # frames per sim sequence
    sim_style: str = "boxes"          # sim world: "boxes" or "mesh" (flowkit.sim.meshes)
    workers: int | None = None        # processes rendering sim sequences and preprocessing pairs (None: one per core)
    train_fraction: float = 1.0       # use the first fraction of the train sequences (data scaling)
    teacher: str = "eulerflow"
    teacher_config: dict = field(default_factory=lambda: dict(TEACHER_CONFIGS["eulerflow"]))
    nsfp_config: dict = field(default_factory=lambda: dict(TEACHER_CONFIGS["nsfp"]))
    student: object = "cpu"           # a name in flowkit.train.student.CONFIGS or a FastFlow3DConfig
    # Finished training checkpoints of other runs (same student config) whose students join this
    # run's in one exported graph that outputs their mean flow; () exports this run's student alone.
    ensemble_with: tuple = ()
    # A finished training checkpoint (same student config) whose weights the student starts from:
    # fine-tuning on new data or labels. None: random weights.
    init: Path | None = None
    train: TrainConfig = field(default_factory=TrainConfig)
    backend: str = "local"            # pseudo-labelling: "local" or "ray"
    ray_address: str | None = None
    label_threads: int = 1
    real_pair: Path | None = DEFAULT_REAL_PAIR
    eval_teachers: bool = True        # run the teacher and NSFP on the test data (cached)
    eval_icp: bool = True
    nsfp_stride: int = 5              # NSFP on every k-th test pair (0: not at all)
    card: bool = True
    progress: bool = True
    command: str = ""

    @property
    def run_name(self) -> str:
        return Path(self.out).stem


def student_config(cfg: DistillConfig):
    """The FastFlow3DConfig that ``cfg.student`` names (or is)."""
    from flowkit.train.student import CONFIGS

    if isinstance(cfg.student, str):
        if cfg.student not in CONFIGS:
            raise ValueError(f"student must be one of {sorted(CONFIGS)} or a FastFlow3DConfig, got {cfg.student!r}")
        return CONFIGS[cfg.student]
    return cfg.student


def log(msg: str) -> None:
    print(f"[distill {time.strftime('%H:%M:%S')}] {msg}", flush=True)
