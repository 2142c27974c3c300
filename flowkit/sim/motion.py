"""Trajectories: smoothed polylines walked at a given speed, and fixed poses."""
from __future__ import annotations

import numpy as np


def chaikin(xy: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Corner-cutting smoothing: turns a coarse waypoint list into a smooth curve."""
    for _ in range(iterations):
        a, b = xy[:-1], xy[1:]
        mid = np.empty((2 * len(a), 2))
        mid[0::2] = 0.75 * a + 0.25 * b
        mid[1::2] = 0.25 * a + 0.75 * b
        xy = np.vstack([xy[:1], mid, xy[-1:]])
    return xy


class PathMotion:
    """Position ``s(t) = s0 + speed * t (+ a gentle speed wobble)`` along a smoothed path.

    The path is extended by straight segments at both ends so that any time
    has a defined pose; heading is the tangent, taken over +-0.5 m so it is
    smooth and still defined for an actor that stands still.
    """

    def __init__(self, waypoints, speed: float, s0: float = 0.0, wobble: float = 0.0,
                 wobble_period: float = 4.0, phase: float = 0.0, smooth: int = 3,
                 stop_at: float | None = None, decel: float = 2.5, lateral: float = 0.0):
        xy = chaikin(np.asarray(waypoints, float), smooth)
        head = xy[1] - xy[0]
        tail = xy[-1] - xy[-2]
        head /= np.linalg.norm(head)
        tail /= np.linalg.norm(tail)
        xy = np.vstack([xy[0] - 1000 * head, xy, xy[-1] + 1000 * tail])
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        self.xy = xy[keep]
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.xy, axis=0), axis=1))])
        self.offset = 1000.0  # arc length of the original path start
        self.speed = float(speed)
        self.s0 = float(s0)
        self.wobble = float(wobble)
        self.omega = 2 * np.pi / wobble_period
        self.phase = float(phase)
        self.lateral = float(lateral)  # walk beside the path, this far to its left (groups side by side)
        # Optional stop (a car waiting at a junction): brake at ``decel`` to rest at arc length ``stop_at``.
        self.stop_at = None if stop_at is None else float(stop_at)
        self.decel = float(decel)
        if self.stop_at is not None:
            self.wobble = 0.0
            self.speed = min(self.speed, float(np.sqrt(2 * self.decel * max(self.stop_at, 0.0))))

    def arc(self, t: float) -> float:
        if self.stop_at is not None:
            v, a = self.speed, self.decel
            s_brake = self.stop_at - v * v / (2 * a)
            t_brake = s_brake / v if v > 0 else 0.0
            if t <= t_brake:
                s = v * t
            else:
                tau = min(t - t_brake, v / a)
                s = s_brake + v * tau - 0.5 * a * tau * tau
            return self.offset + self.s0 + s
        # Integral of speed * (1 + wobble * cos(omega t + phase)); never moves backwards for wobble < 1.
        s = self.speed * t
        if self.wobble:
            s += self.speed * self.wobble / self.omega * (np.sin(self.omega * t + self.phase) - np.sin(self.phase))
        return self.offset + self.s0 + s

    def _at(self, s):
        return np.array([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])])

    def xy_yaw(self, t: float):
        s = self.arc(t)
        p = self._at(s)
        d = self._at(s + 0.5) - self._at(s - 0.5)
        yaw = float(np.arctan2(d[1], d[0]))
        if self.lateral:
            p = p + self.lateral * np.array([-np.sin(yaw), np.cos(yaw)])
        return p, yaw


class FixedMotion:
    """A parked car or a standing object."""

    def __init__(self, xy, yaw: float):
        self.p = np.asarray(xy, float)
        self.yaw = float(yaw)

    def xy_yaw(self, t: float):
        return self.p, self.yaw
