"""Label-free teachers: test-time optimization that makes scene flow without labels.

- :class:`NSFP` fits one pair of clouds.
- :class:`EulerFlow` fits one velocity field to a whole sequence and tracks points through it.
- :class:`ModelTeacher` labels with a flowkit ONNX model (a student or an ensemble), for self-training.
- :func:`label_frames` runs any of them on a list of :class:`flowkit.data.frame.Frame` (raw ego frames):
  ground removal, ego compensation into one frame, fit, and conversion back to per-frame flow.

Requires torch (the ``train`` extra).
"""
from .eulerflow import EulerFlow, EulerFlowConfig
from .model import ModelTeacher, ModelTeacherConfig
from .nsfp import NSFP, NSFPConfig
from .sequence import label_frames, prepare_frames

TEACHERS = {"eulerflow": EulerFlow, "nsfp": NSFP, "model": ModelTeacher}

__all__ = ["NSFP", "NSFPConfig", "EulerFlow", "EulerFlowConfig", "ModelTeacher", "ModelTeacherConfig", "TEACHERS",
           "label_frames", "prepare_frames"]
