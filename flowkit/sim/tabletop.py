"""A small indoor scene for the depth camera: objects sliding and turning on a table.

This is the out-of-domain case (EulerFlow's tabletop scenes): short range,
millimetre-scale noise, slow motions, no road classes. Labelled objects use
the single class name "OBJECT"; the floor is ground, table and walls are
background. The camera body (the "ego") hovers near the table and drifts like
a hand-held or arm-mounted camera, always facing the table.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from flowkit.runtime.geometry import yaw_transform
from flowkit.sim.actors import Actor
from flowkit.sim.raycast import BOX, CYLINDER, SPHERE, Primitives, make_part

TABLE_TOP = 0.75


@dataclass(frozen=True)
class TabletopConfig:
    objects: int = 6            # labelled objects on the table
    moving_share: float = 0.7   # share of them that move
    speed: tuple = (0.03, 0.25)  # m/s
    spin: tuple = (-1.0, 1.0)   # rad/s about z
    camera_drift: float = 0.05  # m/s of the camera body


TABLETOP_OPTIONS = {f.name for f in fields(TabletopConfig)}


def make_tabletop_config(options: dict) -> TabletopConfig:
    unknown = set(options) - TABLETOP_OPTIONS
    if unknown:
        raise TypeError(f"unknown tabletop option(s) {sorted(unknown)}; tabletop options: {sorted(TABLETOP_OPTIONS)}")
    return TabletopConfig(**options)


class _Flat:
    plane = (0.0, 0.0, 0.0)
    residual = (-1e-6, 1e-6)

    def __call__(self, x, y):
        return np.zeros(np.broadcast(x, y).shape)


class _TableMotion:
    """Elliptic glide inside the table top, with its own spin."""

    def __init__(self, rng, center, speed, spin):
        self.c = np.asarray(center, float)
        self.ax, self.ay = rng.uniform(0.05, 0.2, 2)
        self.w = speed / max(self.ax, self.ay)
        self.phase = rng.uniform(0, 2 * np.pi)
        self.spin = spin
        self.yaw0 = rng.uniform(-np.pi, np.pi)

    def xy_yaw(self, t):
        a = self.w * t + self.phase
        p = self.c + [self.ax * (np.cos(a) - np.cos(self.phase)), self.ay * (np.sin(a) - np.sin(self.phase))]
        return p, self.yaw0 + self.spin * t


class _OnTable(Actor):
    def pose(self, t, terrain):
        p, yaw = self.motion.xy_yaw(t)
        return yaw_transform(yaw, p[0], p[1], TABLE_TOP)


class TabletopWorld:
    class_names = ("OBJECT",)

    @staticmethod
    def ground_reflectance(x, y):
        return np.full(np.shape(x), 0.4)

    def __init__(self, rng: np.random.Generator, duration: float, cfg: TabletopConfig = TabletopConfig()):
        self.cfg = cfg
        self.terrain = _Flat()
        tl, tw = rng.uniform(1.0, 1.6), rng.uniform(0.7, 1.0)
        self.table = (tl, tw)
        parts = [make_part(BOX, (0, 0, TABLE_TOP - 0.02), (tl / 2, tw / 2, 0.02), reflect=0.5)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(make_part(BOX, (sx * (tl / 2 - 0.05), sy * (tw / 2 - 0.05), (TABLE_TOP - 0.04) / 2),
                                       (0.025, 0.025, (TABLE_TOP - 0.04) / 2), reflect=0.5))
        room = 2.5
        for yaw, off in ((0.0, room), (np.pi / 2, room), (0.0, -room), (np.pi / 2, -room)):
            c = (off, 0, 1.3) if yaw == 0.0 else (0, off, 1.3)
            parts.append(make_part(BOX, c, (0.05, room, 1.3), yaw=yaw, reflect=0.6))
        self.static = Primitives.concat(parts)
        self.actors = []
        placed = []
        for i in range(cfg.objects):
            for _ in range(50):  # keep objects apart so their glides rarely overlap
                c = rng.uniform([-tl / 2 + 0.25, -tw / 2 + 0.2], [tl / 2 - 0.25, tw / 2 - 0.2])
                if all(np.hypot(*(c - o)) > 0.25 for o in placed):
                    break
            placed.append(c)
            moving = rng.random() < cfg.moving_share
            speed = rng.uniform(*cfg.speed) if moving else 0.0
            spin = rng.uniform(*cfg.spin) if moving else 0.0
            shape = rng.integers(0, 3)
            refl = rng.uniform(0.2, 0.9)
            if shape == 0:
                l, w, h = rng.uniform(0.08, 0.25, 3)
                part = make_part(BOX, (0, 0, h / 2), (l / 2, w / 2, h / 2), reflect=refl, owner=i)
            elif shape == 1:
                r, h = rng.uniform(0.03, 0.06), rng.uniform(0.08, 0.2)
                l = w = 2 * r
                part = make_part(CYLINDER, (0, 0, h / 2), (r, r, h / 2), reflect=refl, owner=i)
            else:
                r = rng.uniform(0.03, 0.07)
                l = w = h = 2 * r
                part = make_part(SPHERE, (0, 0, r), (r, r, r), reflect=refl, owner=i)
            motion = _TableMotion(rng, c, speed, spin)
            self.actors.append(_OnTable(i + 1, 0, part, np.array([l, w, h]), motion))
        self.cam_r = max(tl, tw) / 2 + rng.uniform(0.35, 0.7)
        self.cam_az = rng.uniform(-np.pi, np.pi)
        self.cam_w = cfg.camera_drift / self.cam_r * rng.choice([-1, 1])

    def ego_pose(self, t: float) -> np.ndarray:
        """Camera body on a slow arc around the table, facing its centre (z up)."""
        a = self.cam_az + self.cam_w * t
        x, y = self.cam_r * np.cos(a), self.cam_r * np.sin(a)
        return yaw_transform(a + np.pi, x, y, 0.0)

    def actor_poses(self, t: float) -> np.ndarray:
        return np.stack([a.pose(t, self.terrain) for a in self.actors]) if self.actors else np.zeros((0, 4, 4))

    def scene(self, poses, center_xy, radius) -> Primitives:
        return Primitives.concat([self.static] + [a.parts.moved(P) for a, P in zip(self.actors, poses)])

    def actor_surface_distance(self, index, pose, xyz_world):
        from flowkit.sim.raycast import signed_distance
        return np.abs(signed_distance(self.actors[index].parts.moved(pose), xyz_world)).min(axis=1)
