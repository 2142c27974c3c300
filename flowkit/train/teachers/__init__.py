"""Label-free teachers: test-time optimization that makes scene flow without labels.

- :class:`NSFP` fits one pair of clouds.
- :class:`EulerFlow` fits one velocity field to a whole sequence and tracks points through it.
- :func:`label_frames` runs either on a list of :class:`flowkit.frame.Frame` (raw ego frames):
  ground removal, ego compensation into one frame, fit, and conversion back to per-frame flow.

Requires torch (the ``train`` extra).
"""
from .eulerflow import EulerFlow, EulerFlowConfig
from .nsfp import NSFP, NSFPConfig
from .sequence import label_frames, prepare_frames

TEACHERS = {"eulerflow": EulerFlow, "nsfp": NSFP}

__all__ = ["NSFP", "NSFPConfig", "EulerFlow", "EulerFlowConfig", "TEACHERS", "label_frames", "prepare_frames"]
