"""Flow into a rerun recording (``.rrd``, open with ``rerun out.rrd``): per frame, the points
coloured by the direction and speed of their object motion (the colours of :mod:`flowkit.eval.viz`) and
an arrow on every mover. Needs ``flowkit[rerun]`` (rerun-sdk and matplotlib).

    rec = FlowRecording("flow.rrd")
    rec.log(frame=k, points=pc_t, flow=flow, ego_motion=T, timestamp_s=stamp)
    rec.close()
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from flowkit.runtime.geometry import as_points, describe, finite_rows, rigid_flow


class FlowRecording:
    """A rerun recording written to ``path``; one :meth:`log` per pair."""

    def __init__(self, path, *, application_id: str = "flowkit", moving_threshold_m: float = 0.05):
        try:
            import rerun as rr
        except ImportError:
            raise ImportError("rerun logging needs rerun-sdk: pip install 'flowkit[rerun]'") from None
        self.rr, self.path, self.moving_threshold_m = rr, Path(path), moving_threshold_m
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(str(self.path))

    def log(self, *, frame: int, points, flow, ego_motion=None, timestamp_s: float | None = None,
            entity: str = "lidar") -> None:
        """``points`` (N, >=3) at time t and their ``flow`` (N, 3) in the convention of
        :meth:`flowkit.Estimator.predict`; with ``ego_motion`` (4x4, t+1 <- t) the ego part is taken
        out, so colours and arrows show object motion. NaN rows are left out."""
        from flowkit.eval.viz import flow_colors

        rr = self.rr
        pts = as_points(points, "points")[:, :3].astype(np.float64)
        fl = np.asarray(flow, dtype=np.float64)
        if fl.shape != (len(pts), 3):
            raise ValueError(f"flow must have shape ({len(pts)}, 3) to match points, got {describe(fl)}")
        if ego_motion is not None:
            fl = fl - rigid_flow(ego_motion, pts, dtype=np.float64)
        keep = finite_rows(pts) & finite_rows(fl)
        pts, fl = pts[keep], fl[keep]
        speed = np.linalg.norm(fl, axis=1)
        moving = speed > self.moving_threshold_m
        colors = flow_colors(fl[:, :2], float(np.percentile(speed[moving], 95)) if moving.any() else 1.0,
                             self.moving_threshold_m)
        self.rec.set_time("frame", sequence=int(frame))
        if timestamp_s is not None:
            self.rec.set_time("time", timestamp=float(timestamp_s))
        self.rec.log(f"{entity}/points", rr.Points3D(pts, colors=(255 * colors).astype(np.uint8), radii=0.04))
        self.rec.log(f"{entity}/motion", rr.Arrows3D(origins=pts[moving], vectors=fl[moving],
                                                      colors=(255 * colors[moving]).astype(np.uint8)))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
