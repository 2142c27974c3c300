"""A small ray-cast lidar scene with exact ground truth, for the ground and ego-motion tests.

The world is a gently sloped, undulating ground height field with boxes on it
(walls, cars, poles, a bus shelter roof). A spinning multi-beam sensor is cast
into it from a pose, so consecutive scans sample different surface points, as
a real lidar does; point-to-point correspondences are therefore never exact.

Coordinates: the ego frame has its origin on the ground below the sensor,
x forward, z up (as in Argoverse 2); the sensor sits ``sensor_height`` above it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Box:
    center: tuple  # x, y of the footprint centre (world frame)
    size: tuple    # length, width, height, m
    yaw: float = 0.0
    clearance: float = 0.0  # gap between ground and the box's bottom (car body), m
    velocity: tuple = (0.0, 0.0)  # m/s in the world frame


@dataclass
class World:
    slope: tuple = (0.02, -0.01)   # ground rise per metre along x and y
    wave: float = 0.08             # amplitude of the ground undulation, m
    boxes: list = field(default_factory=list)

    def ground_height(self, x, y):
        return (self.slope[0] * x + self.slope[1] * y
                + self.wave * np.sin(0.11 * x) * np.cos(0.07 * y))


def street_world(seed: int = 0) -> World:
    """A street: two building facades, parked and moving cars, poles, a raised roof."""
    rng = np.random.default_rng(seed)
    boxes = [
        Box((10.0, 14.0), (80.0, 0.6, 8.0)),          # facade, left
        Box((10.0, -13.0), (80.0, 0.6, 6.0)),         # facade, right
        Box((45.0, 0.0), (0.6, 26.0, 5.0)),           # wall closing the street ahead
        Box((-20.0, 6.0), (6.0, 3.0, 0.4), clearance=2.6),  # shelter roof on no walls: a flat plate
    ]
    for i in range(10):  # parked cars along both kerbs
        side = 1 if i % 2 else -1
        boxes.append(Box((-25.0 + 7.0 * i + rng.uniform(-1, 1), side * rng.uniform(8.0, 9.5)),
                         (4.5, 1.9, 1.5), yaw=rng.uniform(-0.1, 0.1), clearance=0.25))
    boxes.append(Box((12.0, 3.0), (4.6, 1.9, 1.5), clearance=0.25, velocity=(8.0, 0.0)))   # moving car
    boxes.append(Box((20.0, -3.0), (12.0, 2.6, 3.2), clearance=0.3, velocity=(-6.0, 0.0)))  # moving bus
    for k in range(8):  # poles
        boxes.append(Box((-30.0 + 9.0 * k, 11.0), (0.25, 0.25, 5.0)))
    for k in range(6):  # pedestrians
        boxes.append(Box((rng.uniform(-15, 30), rng.uniform(10.5, 12.5)), (0.5, 0.5, 1.75),
                         velocity=(rng.uniform(-1.5, 1.5), 0.0)))
    return World(boxes=boxes)


def _ray_boxes(origin, dirs, world, t_obj):
    """Nearest hit distance of each ray against all boxes (inf when none) and the box index."""
    best = np.full(len(dirs), np.inf)
    which = np.full(len(dirs), -1)
    for i, b in enumerate(world.boxes):
        cx = b.center[0] + b.velocity[0] * t_obj
        cy = b.center[1] + b.velocity[1] * t_obj
        g = world.ground_height(cx, cy)
        z0, z1 = g + b.clearance, g + b.clearance + b.size[2]
        c, s = np.cos(b.yaw), np.sin(b.yaw)
        # ray in the box frame
        ox, oy = origin[0] - cx, origin[1] - cy
        lo = np.array([c * ox + s * oy, -s * ox + c * oy, origin[2]])
        ld = np.stack([c * dirs[:, 0] + s * dirs[:, 1], -s * dirs[:, 0] + c * dirs[:, 1], dirs[:, 2]], 1)
        half = np.array([b.size[0] / 2, b.size[1] / 2])
        lo_b = np.array([-half[0], -half[1], z0])
        hi_b = np.array([half[0], half[1], z1])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo_b - lo) / ld
            t2 = (hi_b - lo) / ld
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= tmin) & (tmin > 0.1)
        closer = hit & (tmin < best)
        best[closer] = tmin[closer]
        which[closer] = i
    return best, which


def _ray_ground(origin, dirs, world, max_range):
    """Distance along each ray to the height field (inf when it does not reach it)."""
    def f(t):
        p = origin + t[:, None] * dirs
        return p[:, 2] - world.ground_height(p[:, 0], p[:, 1])
    lo = np.zeros(len(dirs))
    hi = np.full(len(dirs), max_range)
    reach = f(hi) < 0
    for _ in range(32):  # bisection: the height field is gentle, one crossing per ray
        mid = 0.5 * (lo + hi)
        below = f(mid) < 0
        hi = np.where(below, mid, hi)
        lo = np.where(below, lo, mid)
    return np.where(reach, 0.5 * (lo + hi), np.inf)


def scan(world: World, pose: np.ndarray, *, t_obj: float = 0.0, beams: int = 32, azimuths: int = 1100,
         sensor_height: float = 1.8, max_range: float = 80.0, noise: float = 0.02, seed: int = 0):
    """Cast one sweep from ``pose`` (4x4 ego -> world). Returns a dict with the cloud in the ego frame.

    Keys: ``points`` (N, 3) float32, ``is_ground`` (N,), ``box`` (N,) box index or -1 for ground.
    """
    rng = np.random.default_rng(seed)
    el = np.deg2rad(np.linspace(-25.0, 15.0, beams))
    az = np.linspace(-np.pi, np.pi, azimuths, endpoint=False) + rng.uniform(0, 2 * np.pi / azimuths)
    E, A = np.meshgrid(el, az, indexing="ij")
    d_ego = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    R, t = pose[:3, :3], pose[:3, 3]
    origin = R @ np.array([0.0, 0.0, sensor_height]) + t
    dirs = d_ego @ R.T
    t_box, which = _ray_boxes(origin, dirs, world, t_obj)
    t_gnd = _ray_ground(origin, dirs, world, max_range)
    dist = np.minimum(t_box, t_gnd)
    keep = dist < max_range
    dist, dirs, is_ground, which = dist[keep], dirs[keep], t_gnd[keep] <= t_box[keep], which[keep]
    dist = dist + rng.normal(0.0, noise, len(dist))
    p_world = origin + dist[:, None] * dirs
    p_ego = (p_world - t) @ R  # inverse rigid transform
    box = np.where(is_ground, -1, which)
    return {"points": p_ego.astype(np.float32), "is_ground": is_ground, "box": box}


def ego_pose(x: float, y: float, yaw: float, world: World, pitch: float = 0.0) -> np.ndarray:
    """Ego pose standing on the ground at (x, y), heading ``yaw``, with an optional pitch."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry
    T[:3, 3] = [x, y, world.ground_height(x, y)]
    return T


def scan_pair(seed: int = 0, speed: float = 10.0, yaw_rate: float = 0.2, dt: float = 0.1, **kw):
    """Two consecutive sweeps of the street world and the true ego motion (frame t+1 <- frame t)."""
    world = street_world(seed)
    rng = np.random.default_rng(seed + 100)
    x0, y0, yaw0 = rng.uniform(-5, 5), rng.uniform(-2, 2), rng.uniform(-0.2, 0.2)
    yaw1 = yaw0 + yaw_rate * dt
    x1 = x0 + speed * dt * np.cos(yaw0 + 0.5 * yaw_rate * dt)
    y1 = y0 + speed * dt * np.sin(yaw0 + 0.5 * yaw_rate * dt)
    p0 = ego_pose(x0, y0, yaw0, world, pitch=0.01)
    p1 = ego_pose(x1, y1, yaw1, world, pitch=0.013)
    s0 = scan(world, p0, t_obj=0.0, seed=seed, **kw)
    s1 = scan(world, p1, t_obj=dt, seed=seed + 1, **kw)
    ego = np.linalg.inv(p1) @ p0
    return s0, s1, ego
