"""A flowkit ONNX model as a teacher: pseudo-labels in milliseconds per pair instead of minutes.

A distilled student, or an ensemble of students, that generalises better than a
single student can label many more unlabelled sequences than the optimisation
teachers have time for; a new student then learns from all of them (self-training).
Its labels can be no better than the model, so it is a way to scale data, not to
fix a teacher's mistakes.

The model was trained in the sensor frame of t+1 (the runtime compensates frame t
into it), so :func:`flowkit.train.teachers.label_frames` hands this teacher each pair
in that frame (``sensor_frame = True``) rather than in the sequence's common frame.
"""
from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from flowkit.runtime.geometry import as_points, describe, finite_rows


@dataclass
class ModelTeacherConfig:
    path: str = ""                # the .onnx file
    sha256: str | None = None     # its hash; None: read from the file (and stored with the labels)
    num_threads: int | None = 1   # onnxruntime intra-op threads
    progress: bool = False
    refine: bool = False          # the runtime's rigid refinement (flowkit.runtime.refine) on the model's output
    static_gate: bool = False     # the runtime's static gate (flowkit.runtime.gate); off keeps older label stores valid

    def __post_init__(self):
        if not self.path:
            raise ValueError("model teacher: 'path' must name a flowkit .onnx model, e.g. "
                             "--teacher-config '{\"path\": \"models/zeroflow_ensemble.onnx\"}'")
        if not Path(self.path).is_file():
            raise ValueError(f"model teacher: no such model file {self.path!r}")
        digest = hashlib.sha256(Path(self.path).read_bytes()).hexdigest()
        if self.sha256 is not None and self.sha256 != digest:
            raise ValueError(f"model teacher: {self.path} has sha256 {digest[:16]}..., "
                             f"not the configured {self.sha256[:16]}...")
        # Stored with the config, so the label hash changes when the file does.
        self.sha256 = digest
        self.path = str(self.path)
        if not isinstance(self.refine, bool):
            raise ValueError(f"model teacher: 'refine' must be true or false, got {self.refine!r}")
        if not isinstance(self.static_gate, bool):
            raise ValueError(f"model teacher: 'static_gate' must be true or false, got {self.static_gate!r}")


class ModelTeacher:
    """``ModelTeacher(path=...).fit(pc_t, pc_t1) -> (N, 3)`` object motion of ``pc_t`` (NaN rows stay NaN)."""

    name = "model"
    sensor_frame = True

    # Derived entries of config_dict(): accepted back (labelling workers rebuild the teacher from it)
    # and recomputed, never taken from the caller.
    DERIVED = ("refine_settings", "gate_settings")

    def __init__(self, **config):
        self.config = ModelTeacherConfig(**{k: v for k, v in config.items() if k not in self.DERIVED})
        self._est = None

    def config_dict(self) -> dict:
        """The label config. With the refinement or the gate on, their settings are part of it, so
        labels made by an earlier version of those steps are not reused as if they were current."""
        from flowkit.runtime.gate import GateConfig
        from flowkit.runtime.refine import label_settings

        out = asdict(self.config)
        if self.config.refine:
            out["refine_settings"] = label_settings()
        if self.config.static_gate:
            out["gate_settings"] = asdict(GateConfig())
        return out

    def fit(self, pc_t, pc_t1) -> np.ndarray:
        import flowkit
        from flowkit.runtime.refine import LABEL_REFINE

        if self._est is None:
            # The clouds arrive with the ground already removed, as the model's own input would be.
            self._est = flowkit.Estimator(self.config.path, num_threads=self.config.num_threads, remove_ground=False,
                                          refine=LABEL_REFINE if self.config.refine else False,
                                          static_gate=self.config.static_gate)
        src = as_points(pc_t, "pc_t")[:, :3].astype(np.float32)
        dst_all = as_points(pc_t1, "pc_t1")[:, :3].astype(np.float32)
        dst = dst_all[finite_rows(dst_all)]
        if len(dst) == 0:
            raise ValueError(f"pc_t1 has no finite points ({describe(dst_all)})")
        return self._est.predict(src, dst)
