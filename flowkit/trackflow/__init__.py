"""TrackFlow: any 3D detector + Kalman tracking -> rigid per-point scene flow.

Needs the ``trackflow`` extra (scipy, filterpy)::

    import flowkit
    tf = flowkit.TrackFlow()                      # geometric detector, no training
    flow = tf.predict(pc_t, pc_t1, ego_motion=T)  # (N, 3) float32, same convention as Estimator
"""
try:
    import filterpy.kalman  # noqa: F401
    import scipy.spatial  # noqa: F401
except ModuleNotFoundError as _exc:  # name the extra, not only the module
    raise ImportError(f"flowkit.trackflow needs {_exc.name}, which is not installed: "
                      "pip install 'flowkit[trackflow]'") from _exc

from .boxes import LABEL_NAMES, Boxes, label_of_class_name  # noqa: E402
from .detection import (
    Detector,
    GeometricConfig,
    GeometricDetector,
    OnnxDetector,
    PrecomputedDetector,
    fit_box_bev,
    size_label,
)
from .learned import LearnedDetector
from .pipeline import TrackFlow
from .rigid import box_motion, rigid_point_flow
from .tracking import Tracker, TrackerConfig, giou_matrix

__all__ = [
    "TrackFlow", "Boxes", "Detector", "GeometricDetector", "GeometricConfig", "OnnxDetector", "LearnedDetector",
    "PrecomputedDetector", "Tracker", "TrackerConfig", "LABEL_NAMES", "label_of_class_name",
    "box_motion", "rigid_point_flow", "giou_matrix", "fit_box_bev", "size_label",
]
