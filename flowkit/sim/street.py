"""A procedural street: terrain, buildings, vegetation, parked and moving actors.

Layout (world frame, the road runs along +x):

    |y| <  3.5   two inner lanes (centres +-1.75), the ego drives at y = -1.75
    |y| <  7.0   two outer lanes (centres +-5.25), cars, trucks, buses
    |y| <  8.4   bike lanes (centres +-7.6)
    |y| < 10.4   parking lanes (centres +-9.3)
    10.4..14.5   sidewalks, 15 cm kerb; poles and trees on the road side
    > 15         building frontage with gaps (alleys), walls, hedges
A cross street at ``x = cross_x`` interrupts the buildings and kerbs; some
pedestrians cross the road near it. Traffic drives on the right: +x on y < 0.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from flowkit.runtime.geometry import yaw_transform
from flowkit.sim.actors import Actor, car_parts, cone_parts, cyclist_parts, pedestrian_parts, truck_parts
from flowkit.sim.classes import CLASS_NAMES, class_index
from flowkit.sim.motion import FixedMotion, PathMotion
from flowkit.sim.raycast import BOX, CYLINDER, SPHERE, Primitives, make_part

ROAD_HALF = 10.4
SIDEWALK_OUT = 14.5
KERB = 0.15
CROSS_HALF = 10.4


@dataclass(frozen=True)
class StreetConfig:
    moving_cars: int = 12
    trucks: int = 2            # box trucks, trucks and buses
    pedestrians: int = 28       # at most: walkers who would pass through someone are left out
    cyclists: int = 6
    parked_cars: int = 16
    trees: int = 20            # per 300 m of street
    clutter: float = 1.0       # scales signs, bins, benches, bushes, fences and shelters
    cross_traffic: int = 2     # cars on the cross street that drive up to the junction and wait
    turning: int = 2           # cars of the outer lane that turn off into the cross street (and leave)
    cones: int = 4             # construction cones in a row (a labelled class the AV2 metrics ignore)
    ego_speed: float | None = None   # m/s; None draws 5-11 m/s from the seed
    ego_route: str = "straight"      # "straight", or "turn": right into the cross street (at most 8 m/s)
    pedestrian_speed: tuple = (0.5, 2.0)
    cyclist_speed: tuple = (3.0, 7.0)
    standing_share: float = 0.15     # pedestrians who stand still (foreground static)
    group_share: float = 0.4         # pedestrians walking in groups of 2-3
    crossing_share: float = 0.2      # pedestrians who cross the road
    door_share: float = 0.15         # walkers who come out of or go into a building
    style: str = "boxes"             # "boxes": actors of primitives; "mesh": procedural actor meshes


STREET_OPTIONS = {f.name for f in fields(StreetConfig)}


def _smoothstep(x, width=0.06):
    u = np.clip(x / width + 0.5, 0.0, 1.0)
    return u * u * (3 - 2 * u)


class Terrain:
    """Height field: slope + undulation + road camber + raised sidewalks."""

    def __init__(self, rng, cross_x: float):
        self.sx = rng.uniform(-0.03, 0.03)
        self.sy = rng.uniform(-0.008, 0.008)
        self.a1, self.k1, self.p1 = rng.uniform(0.1, 0.3), 2 * np.pi / rng.uniform(80, 160), rng.uniform(0, 6.3)
        self.a2, self.k2, self.p2 = rng.uniform(0.03, 0.1), 2 * np.pi / rng.uniform(20, 40), rng.uniform(0, 6.3)
        self.k3, self.p3 = 2 * np.pi / rng.uniform(20, 40), rng.uniform(0, 6.3)
        self.cross_x = cross_x
        # Let the ray caster bracket its search: height = plane + residual, residual in these bounds.
        self.plane = (self.sx, self.sy, 0.0)
        self.residual = (-self.a1 - self.a2 - 0.015 * ROAD_HALF - 1e-3, self.a1 + self.a2 + KERB + 1e-3)
        self.rough = None  # (k (n, 2), phase (n,), amplitude (n,)): surface texture, mesh world only

    def roughen(self, rng, amplitude: float):
        """Add a surface texture of about ``amplitude`` metres RMS (wavelengths 0.3 to 2 m, random
        directions) to what the sensor sees. Poses (ego, actors) stay on the smooth height, so the
        texture does not shake them."""
        n = 6
        ang = rng.uniform(0, np.pi, n)
        k = 2 * np.pi / rng.uniform(0.3, 2.0, n)
        amp = np.full(n, amplitude * np.sqrt(2.0 / n))
        self.rough = (np.stack([k * np.cos(ang), k * np.sin(ang)], 1), rng.uniform(0, 6.3, n), amp)
        self.residual = (self.residual[0] - amp.sum(), self.residual[1] + amp.sum())

    def height(self, x, y):
        ay = np.abs(y)
        z = (self.sx * x + self.sy * y + self.a1 * np.sin(self.k1 * x + self.p1)
             + self.a2 * np.sin(self.k2 * x + self.p2) * np.sin(self.k3 * y + self.p3))
        z = z - 0.015 * np.minimum(ay, ROAD_HALF)  # camber: the road crown drains to the kerbs
        side = _smoothstep(ay - ROAD_HALF) * _smoothstep(np.abs(x - self.cross_x) - CROSS_HALF)
        return z + KERB * side

    def __call__(self, x, y):
        """The surface the sensor sees: the height plus any texture."""
        z = self.height(x, y)
        if self.rough is not None:
            k, phase, amp = self.rough
            for j in range(len(amp)):
                z = z + amp[j] * np.sin(k[j, 0] * x + k[j, 1] * y + phase[j])
        return z


def _footprints_overlap(xy_a, yaw_a, size_a, xy_b, yaw_b, size_b) -> bool:
    """Separating-axis test of two oriented rectangles (centre, yaw, (length, width))."""
    def corners(xy, yaw, size):
        c, s = np.cos(yaw), np.sin(yaw)
        half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * np.asarray(size) / 2
        return half @ np.array([[c, s], [-s, c]]) + xy

    a, b = corners(xy_a, yaw_a, size_a), corners(xy_b, yaw_b, size_b)
    for poly in (a, b):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            n = np.array([-e[1], e[0]])
            if (a @ n).max() <= (b @ n).min() or (b @ n).max() <= (a @ n).min():
                return False
    return True


class StreetWorld:
    """Everything needed to render sweeps at any time ``t`` in ``[0, duration]``."""

    class_names = CLASS_NAMES

    def ground_reflectance(self, x, y):
        """Asphalt, brighter sidewalks, and retro-reflective lane markings (they stand out in intensity)."""
        ay = np.abs(y)
        r = np.where(ay > ROAD_HALF, 0.3, 0.12)
        near_cross = np.abs(x - self.cross_x) < CROSS_HALF
        dashed = (np.abs(ay - 3.5) < 0.08) & (np.mod(x, 9.0) < 3.0)      # lane dividers
        solid = (np.abs(ay - 0.15) < 0.08) | (np.abs(ay - 8.4) < 0.08)    # centre double line, bike lane edge
        crosswalk = (np.abs(ay - ROAD_HALF - 1.5) < 1.2) & near_cross & (np.mod(x, 1.2) < 0.6)
        marks = ((dashed | solid) & ~near_cross) | crosswalk
        return np.where(marks, 0.8, r)

    def __init__(self, rng: np.random.Generator, duration: float, cfg: StreetConfig = StreetConfig(),
                 horizon: float = 120.0):
        self.cfg = cfg
        if cfg.style not in ("boxes", "mesh"):
            raise ValueError(f"style must be 'boxes' or 'mesh', got {cfg.style!r}")
        if cfg.ego_route not in ("straight", "turn"):
            raise ValueError(f"ego_route must be 'straight' or 'turn', got {cfg.ego_route!r}")
        ego_speed = rng.uniform(5.0, 11.0) if cfg.ego_speed is None else float(cfg.ego_speed)
        turn = cfg.ego_route == "turn"
        if turn:
            ego_speed = min(ego_speed, 8.0)
        travel = ego_speed * duration
        self.x_lo, self.x_hi = -20.0, travel + 40.0  # where actors are spawned (around the ego's route)
        cross_x = rng.uniform(self.x_lo + 25, self.x_hi + 10)
        self.ego_lane = 1 if turn else 0  # index into the lanes of _spawn
        self.ego_turn_x = None
        if turn:
            # From the outer lane, right into the cross street, a third to a half of the way along.
            x_turn = max(6.0, travel * rng.uniform(0.3, 0.5))
            cross_x = x_turn + 5.25
            self.ego_turn_x = x_turn
        self.cross_x = cross_x
        self.terrain = Terrain(rng, cross_x)
        if turn:
            y0 = -5.25
            path = [(0.0, y0), (x_turn - 4, y0), (x_turn + 1, y0 - 1.0), (x_turn + 3.3, y0 - 5),
                    (x_turn + 3.5, y0 - 12), (x_turn + 3.5, y0 - 300)]
            self.ego = PathMotion(path, ego_speed, wobble=0.05, phase=rng.uniform(0, 6.3), smooth=4)
        else:
            self.ego = PathMotion([(0.0, -1.75), (travel + 1.0, -1.75)], ego_speed, wobble=0.05,
                                  phase=rng.uniform(0, 6.3), smooth=0)
        self.ego_speed = ego_speed
        self.static = self._static_structure(rng, -horizon - 10, travel + horizon + 10, cross_x)
        self.actors: list[Actor] = []
        self._spawn(rng, duration, cross_x)
        self._drop_pedestrian_overlaps(duration)
        self._clear_ego_path(duration)
        if cfg.style == "mesh":
            # Drawn after the layout, so a seed's streets are the same in both styles.
            mesh_rng = np.random.default_rng(rng.integers(2 ** 63))
            self._attach_meshes(mesh_rng)
            self.terrain.roughen(mesh_rng, amplitude=mesh_rng.uniform(0.004, 0.012))

    def _attach_meshes(self, rng):
        try:
            import embreex  # noqa: F401
            import trimesh  # noqa: F401
        except ImportError as exc:
            raise ImportError(f"style='mesh' needs the mesh extra (trimesh, embreex): pip install 'flowkit[mesh]' "
                              f"({exc})") from exc
        from flowkit.sim.meshes import actor_mesh

        for a in self.actors:
            a.mesh = actor_mesh(CLASS_NAMES[a.class_index], a.size, rng)

    # --- static structure -------------------------------------------------------------
    def _static_structure(self, rng, x0, x1, cross_x):
        parts = []
        self.frontage = []  # (x start, x end, signed y of the facade) for doorways
        for side in (-1.0, 1.0):
            x = x0
            while x < x1:
                length = rng.uniform(8, 35)
                if abs(x + length / 2 - cross_x) < CROSS_HALF + length / 2 + 4:
                    x = cross_x + CROSS_HALF + 4.5  # the cross street leaves an opening
                    continue
                front = SIDEWALK_OUT + rng.uniform(0.5, 3.5)
                if rng.random() < 0.15:  # a wall or fence instead of a building
                    h, depth = rng.uniform(1.2, 2.5), 0.3
                else:
                    h, depth = rng.uniform(4, 25), rng.uniform(8, 20)
                yc = side * (front + depth / 2)
                refl = rng.uniform(0.15, 0.6)
                if h > 8 and rng.random() < 0.5:  # a tall building: ground floor plus a set-back tower
                    base = rng.uniform(3.5, 6.0)
                    back = rng.uniform(1.0, 4.0)
                    parts.append(make_part(BOX, (x + length / 2, yc, base / 2 - 0.5), (length / 2, depth / 2, base / 2 + 0.5),
                                           reflect=refl))
                    parts.append(make_part(BOX, (x + length / 2, yc + side * back / 2, base + (h - base) / 2),
                                           (length / 2 - 0.3, (depth - back) / 2, (h - base) / 2), reflect=refl * 0.8))
                else:
                    parts.append(make_part(BOX, (x + length / 2, yc, h / 2 - 0.5), (length / 2, depth / 2, h / 2 + 0.5),
                                           reflect=refl))
                self.frontage.append((x, x + length, side * front))
                if rng.random() < 0.3:  # hedge in front
                    hh = rng.uniform(0.6, 1.3)
                    parts.append(make_part(BOX, (x + length / 2, side * (front - 0.5), hh / 2), (length / 2 - 0.5, 0.4, hh / 2 + 0.2),
                                           reflect=0.25, porosity=0.35))
                x += length + (rng.uniform(1.5, 6) if rng.random() < 0.4 else 0.0)
            # Poles (street lights, signs) near the kerb.
            x = x0 + rng.uniform(0, 20)
            while x < x1:
                if abs(x - cross_x) > CROSS_HALF:
                    h = rng.uniform(4, 8)
                    parts.append(make_part(CYLINDER, (x, side * 10.9, h / 2), (0.12, 0.12, h / 2 + 0.3), reflect=0.5))
                x += rng.uniform(15, 35)
        parts += self._clutter(rng, x0, x1, cross_x)
        # Trees: trunk + porous canopy, along the sidewalk.
        n_trees = int(self.cfg.trees * (x1 - x0) / 300.0)
        for _ in range(n_trees):
            x = rng.uniform(x0, x1)
            if abs(x - cross_x) < CROSS_HALF + 2:
                continue
            y = rng.choice([-1, 1]) * rng.uniform(11.2, 14.0)
            trunk, r = rng.uniform(2.0, 3.5), rng.uniform(1.3, 2.8)
            parts.append(make_part(CYLINDER, (x, y, trunk / 2), (0.18, 0.18, trunk / 2 + 0.3), reflect=0.3))
            parts.append(make_part(SPHERE, (x, y, trunk + 0.8 * r), (r, r, r), reflect=0.35, porosity=0.4))
        prims = Primitives.concat(parts)
        # Rest the structure on the terrain.
        prims.c[:, 2] += self.terrain(prims.c[:, 0], prims.c[:, 1])
        return prims

    def _clutter(self, rng, x0, x1, cross_x):
        """Street furniture and vegetation: background points of many shapes, as in real sweeps."""
        parts = []
        per_100m = lambda n: rng.poisson(n * self.cfg.clutter * (x1 - x0) / 100.0)
        def spot(y_lo, y_hi):
            while True:
                x = rng.uniform(x0, x1)
                if abs(x - cross_x) > CROSS_HALF + 1:
                    return x, rng.choice([-1.0, 1.0]) * rng.uniform(y_lo, y_hi)
        for _ in range(per_100m(6)):  # signs: post and plate
            x, y = spot(10.7, 11.0)
            h = rng.uniform(2.2, 3.0)
            parts.append(make_part(CYLINDER, (x, y, h / 2), (0.04, 0.04, h / 2 + 0.3), reflect=0.5))
            parts.append(make_part(BOX, (x, y, h + 0.3), (0.02, rng.uniform(0.3, 0.5), rng.uniform(0.25, 0.4)),
                                   yaw=rng.normal(0, 0.2), reflect=0.9))
        for _ in range(per_100m(8)):  # bins, benches, bollards, boxes
            x, y = spot(10.8, 14.0)
            l, w, h = rng.uniform(0.3, 1.8), rng.uniform(0.3, 0.6), rng.uniform(0.4, 1.2)
            parts.append(make_part(BOX, (x, y, h / 2), (l / 2, w / 2, h / 2 + 0.1), yaw=rng.normal(0, 0.1),
                                   reflect=rng.uniform(0.2, 0.6)))
        for _ in range(per_100m(10)):  # bushes
            x, y = spot(13.0, 15.5)
            r = rng.uniform(0.4, 1.1)
            parts.append(make_part(SPHERE, (x, y, 0.6 * r), (r, r, r), reflect=0.3, porosity=0.3))
        for _ in range(per_100m(0.6)):  # fences along the back of the sidewalk
            x, y = spot(14.3, 14.5)
            l = rng.uniform(5, 20)
            parts.append(make_part(BOX, (x, y, 0.5), (l / 2, 0.03, 0.7), reflect=0.4, porosity=0.5))
        for _ in range(per_100m(0.4)):  # bus shelters: roof on posts, glass back wall
            x, y = spot(12.5, 13.0)
            sy = np.sign(y)
            parts.append(make_part(BOX, (x, y, 2.5), (2.0, 0.9, 0.05), reflect=0.5))
            parts.append(make_part(BOX, (x, y + sy * 0.8, 1.2), (2.0, 0.03, 1.0), reflect=0.3, porosity=0.6))
            for dx in (-1.9, 1.9):
                parts.append(make_part(CYLINDER, (x + dx, y + sy * 0.8, 1.3), (0.05, 0.05, 1.5), reflect=0.5))
        return parts

    # --- actors ---------------------------------------------------------------------------
    def _add(self, class_name, parts_fn, motion, rng):
        owner = len(self.actors)
        out = parts_fn(rng, owner)
        parts, size = out[0], out[1]
        name = out[2] if len(out) > 2 else class_name
        self.actors.append(Actor(owner + 1, class_index(name), parts, size, motion))

    def _drop_pedestrian_overlaps(self, duration, radius: float = 0.3):
        """Leave out pedestrians who would walk through another actor (walkers do not steer around each other)."""
        times = np.arange(0.0, duration + 0.05, 0.2)
        ped = class_index("PEDESTRIAN")
        poses = [[a.motion.xy_yaw(t) for t in times] for a in self.actors]
        xy = np.array([[p for p, _ in row] for row in poses])          # (actors, T, 2)
        yaw = np.array([[y for _, y in row] for row in poses])         # (actors, T)
        is_ped = np.array([a.class_index == ped for a in self.actors])
        half = np.array([a.size[:2] for a in self.actors]) / 2
        dropped = np.zeros(len(self.actors), bool)
        for i in np.flatnonzero(is_ped):
            others = np.flatnonzero(~dropped)
            others = others[others != i]
            # Pedestrian i as a disc, everyone else as an oriented rectangle, in the other's frame.
            d = xy[i][None] - xy[others]                                 # (k, T, 2)
            c, s_ = np.cos(yaw[others]), np.sin(yaw[others])
            lx = np.abs(c * d[..., 0] + s_ * d[..., 1])
            ly = np.abs(-s_ * d[..., 0] + c * d[..., 1])
            hit = (lx < half[others, 0:1] + radius) & (ly < half[others, 1:2] + radius)
            # Only pedestrians met later in the list give way, so each pair drops one of the two.
            if hit.any(axis=1)[others > i].any() or hit.any(axis=1)[(others < i) & ~is_ped[others]].any():
                dropped[i] = True
        keep = [a for a, d in zip(self.actors, dropped) if not d]
        self._renumber(keep)

    def _renumber(self, keep):
        for i, a in enumerate(keep):  # track id = index + 1, as everywhere else
            a.track_id = i + 1
            a.parts.owner[:] = i
        self.actors = keep

    def _clear_ego_path(self, duration, ego_size=(4.9, 2.0), margin: float = 0.3):
        """Drop actors whose footprint would touch the ego's (nobody drives or walks through the ego)."""
        times = np.arange(0.0, duration + 0.05, 0.1)
        ego = [self.ego.xy_yaw(t) for t in times]
        keep = []
        for a in self.actors:
            clash = False
            for t, (exy, eyaw) in zip(times, ego):
                xy, yaw = a.motion.xy_yaw(t)
                if np.hypot(*(xy - exy)) > 10.0:
                    continue
                if _footprints_overlap(exy, eyaw, np.add(ego_size, margin), xy, yaw, a.size[:2]):
                    clash = True
                    break
            if not clash:
                keep.append(a)
        self._renumber(keep)

    @staticmethod
    def _near_turn(cyclist, x_car, v_car, x_turn) -> bool:
        """Whether a +x cyclist is near a right turn at ``x_turn`` while a car from ``x_car`` makes it."""
        t_turn = (x_turn - x_car) / max(v_car, 1e-6)
        return any(abs(cyclist.xy_yaw(t)[0][0] - (x_turn + 2.0)) <= 7.0 for t in (t_turn, t_turn + 0.5, t_turn + 1.0))

    def _lane_slots(self, rng, n, lo, hi, spacing):
        """Up to n positions in [lo, hi] at least ``spacing`` apart."""
        xs = []
        for _ in range(20 * n):
            if len(xs) == n:
                break
            x = rng.uniform(lo, hi)
            if all(abs(x - o) >= spacing for o in xs):
                xs.append(x)
        return xs

    def _spawn(self, rng, duration, cross_x):
        cfg, ego_v = self.cfg, self.ego_speed
        lo, hi = self.x_lo, self.x_hi
        # Cyclists in the bike lanes: one pace per lane (+-0.3 m/s) and spaced out, so nobody rides through anybody.
        right_cyclists = []  # the bike lane a right-turning car crosses
        n_side = np.bincount(rng.integers(0, 2, cfg.cyclists), minlength=2)
        for side, count in zip((-1.0, 1.0), n_side):
            direction = -side  # right-hand traffic
            pace = rng.uniform(*cfg.cyclist_speed)
            span = (lo, hi) if direction > 0 else (lo, hi + pace * duration)
            for x in self._lane_slots(rng, int(count), *span, spacing=10.0):
                v = float(np.clip(pace + rng.uniform(-0.3, 0.3), *cfg.cyclist_speed))
                path = [(x, side * 7.6 + rng.normal(0, 0.1)), (x + direction * 25, side * 7.6 + rng.normal(0, 0.1)),
                        (x + direction * 50, side * 7.6 + rng.normal(0, 0.1))]
                motion = PathMotion(path, v, wobble=0.04, phase=rng.uniform(0, 6.3))
                if side < 0 and self.ego_turn_x is not None and self._near_turn(motion, 0.0, ego_v, self.ego_turn_x):
                    continue  # the ego turns across this bike lane: keep it clear
                self._add("BICYCLIST", cyclist_parts, motion, rng)
                if side < 0:
                    right_cyclists.append(motion)
        # Lanes: (centre y, direction, lane speed). Cars in the ego's lane match its speed.
        v_other = rng.uniform(6, 10)
        v_inner, v_outer = (ego_v, v_other) if self.ego_lane == 0 else (v_other, ego_v)
        lanes = [(-1.75, 1, v_inner), (-5.25, 1, v_outer),
                 (1.75, -1, rng.uniform(8, 14)), (5.25, -1, rng.uniform(6, 12))]
        n_cars = cfg.moving_cars
        per_lane = np.bincount(rng.integers(0, 4, n_cars), minlength=4)
        trucks = np.bincount(rng.choice([1, 3], cfg.trucks), minlength=4) if cfg.trucks else np.zeros(4, int)
        turners = cfg.turning
        for li, (y, direction, v) in enumerate(lanes):
            # Oncoming traffic is spawned further ahead so that it passes the ego during the sequence.
            span = (lo - 30, hi + 60) if direction > 0 else (lo, hi + v * duration + 40)
            slots = self._lane_slots(rng, per_lane[li] + trucks[li], *span, spacing=14.0)
            if li == self.ego_lane:
                slots = [x for x in slots if abs(x) > 12.0]  # keep clear of the ego itself
            kinds = ["truck"] * min(trucks[li], len(slots)) + ["car"] * len(slots)
            x_turn = cross_x - 5.25
            for x, kind in zip(slots, kinds):
                speed = max(0.0, v + rng.uniform(-0.4, 0.4)) if li != self.ego_lane else v
                reaches_turn = x < x_turn - 5 < x + speed * duration
                if li == 1 and kind == "car" and turners > 0 and reaches_turn and speed > 0:
                    # Turn only when no cyclist is near the turn while the car crosses the bike lane.
                    reaches_turn = not any(self._near_turn(c, x, speed, x_turn) for c in right_cyclists)
                if li == 1 and kind == "car" and turners > 0 and reaches_turn:
                    # Right turn into the cross street; it drives out of the scene there.
                    turners -= 1
                    path = [(x, y), (x_turn - 4, y), (x_turn + 1, y - 1.0), (x_turn + 3.3, y - 5),
                            (x_turn + 3.5, y - 12), (x_turn + 3.5, y - 80)]
                    motion = PathMotion(path, speed, smooth=4)
                else:
                    path = [(x, y), (x + direction * 50.0, y)]
                    motion = PathMotion(path, speed, wobble=0.04, phase=rng.uniform(0, 6.3), smooth=0)
                if kind == "truck":
                    self._add("TRUCK", truck_parts, motion, rng)
                else:
                    self._add("REGULAR_VEHICLE", car_parts, motion, rng)
        # A row of construction cones closing part of a parking lane.
        if cfg.cones:
            side = float(rng.choice([-1.0, 1.0]))
            x0 = rng.uniform(lo, hi)
            if abs(x0 + 1.5 * cfg.cones - cross_x) < CROSS_HALF + 1.5 * cfg.cones + 8:
                x0 = cross_x + CROSS_HALF + 8  # not in the junction, where cars turn
            closed = (side, x0 - 4.0, x0 + 3.0 * cfg.cones + 1.0)
            for k in range(cfg.cones):
                self._add("CONSTRUCTION_CONE", cone_parts,
                          FixedMotion((x0 + 3.0 * k, side * 9.3), 0.0), rng)
        else:
            closed = (0.0, 0.0, 0.0)
        # Parked cars in the parking lanes.
        for x, side in zip(self._lane_slots(rng, cfg.parked_cars, lo - 30, hi + 50, 6.0),
                           rng.choice([-1.0, 1.0], cfg.parked_cars)):
            if abs(x - cross_x) < CROSS_HALF + 7:  # keep the junction and its crosswalks clear
                continue
            if side == closed[0] and closed[1] < x < closed[2]:  # the coned-off stretch
                continue
            yaw = 0.0 if side < 0 else np.pi
            self._add("REGULAR_VEHICLE", car_parts, FixedMotion((x, side * 9.3), yaw + rng.normal(0, 0.03)), rng)
        # Cross-street traffic: cars that drive up to the junction and wait there (foreground static
        # once stopped), queueing behind each other, the stop line behind the crosswalk.
        for side, count in zip((-1.0, 1.0), np.bincount(rng.integers(0, 2, cfg.cross_traffic), minlength=2)):
            # Right-hand traffic: on the cross street a car approaching from +y drives in -y at x = xc - 1.75.
            x = cross_x - side * 1.75
            starts, stops, prev = [], [], ROAD_HALF + 6.0
            for k in range(int(count)):
                stops.append(ROAD_HALF + 6.0 + 7.0 * k)
                prev = max(prev + 8.0, stops[-1] + rng.uniform(5.0, 40.0))
                starts.append(prev)
            # One speed for the queue (slow enough for the shortest stop), so no car catches up with the one ahead.
            decel = 2.5
            v = min([rng.uniform(5, 10)] + [np.sqrt(2 * decel * (a - b)) for a, b in zip(starts, stops)])
            for start, stop in zip(starts, stops):
                path = [(x, side * start), (x, side * (start - 60.0))]
                self._add("REGULAR_VEHICLE", car_parts, PathMotion(path, v, stop_at=start - stop, decel=decel, smooth=0), rng)
        # Pedestrians: wandering walkers on the sidewalks, groups, standers and road crossers.
        remaining = cfg.pedestrians
        while remaining > 0:
            group = 1
            if rng.random() < cfg.group_share and remaining >= 2:
                group = int(min(remaining, rng.integers(2, 4)))
            remaining -= group
            # The gait wobble (+-10 %) keeps the instantaneous speed inside pedestrian_speed.
            lo, hi = cfg.pedestrian_speed
            speed = 0.0 if rng.random() < cfg.standing_share else rng.uniform(lo / 0.9, max(lo / 0.9, hi / 1.1))
            crossing = speed > 0 and rng.random() < cfg.crossing_share
            door = speed > 0 and not crossing and rng.random() < cfg.door_share and self.frontage
            s_start = 0.0
            if door:
                path, s_start = self._door_path(rng, speed, duration)
            else:
                path = self._walk_path(rng, crossing, cross_x, speed * duration + 10)
            flip = rng.choice([-1.0, 1.0])
            for g in range(group):
                # Side by side: 0, then 0.7 m to one side, then 0.7 m to the other, a little staggered.
                lateral = 0.0 if g == 0 else flip * 0.7 * (1 if g == 1 else -1)
                stagger = 0.0 if g == 0 else rng.uniform(-0.3, 0.3)
                motion = PathMotion(path, speed, s0=s_start + stagger, wobble=0.1 if speed else 0.0, lateral=lateral,
                                    wobble_period=rng.uniform(1.0, 2.0), phase=rng.uniform(0, 6.3), smooth=3)
                self._add("PEDESTRIAN", pedestrian_parts, motion, rng)

    def _door_path(self, rng, speed, duration):
        """Out of a doorway onto the sidewalk, or along the sidewalk and in through a door.

        The walker is inside the building's box for part of the sequence, so
        the facade hides it: it appears or disappears as in a real street.
        """
        near = [f for f in self.frontage if f[1] > self.x_lo - 10 and f[0] < self.x_hi + 10 and f[1] - f[0] > 4]
        x0, x1, yf = near[rng.integers(len(near))] if near else self.frontage[rng.integers(len(self.frontage))]
        xd = rng.uniform(x0 + 1, x1 - 1)
        sy = np.sign(yf)
        inside = (xd, yf + sy * 3.0)
        door = (xd, yf - sy * 0.8)
        walk = rng.choice([-1.0, 1.0])
        out = [(xd + walk * 1.5, sy * 12.5 + rng.normal(0, 0.3)), (xd + walk * 6, sy * 12.0 + rng.normal(0, 0.5)),
               (xd + walk * 30, sy * 12.5)]
        pts = np.array([inside, door] + out, float)
        if rng.random() < 0.5:
            return pts, 0.0  # coming out: starts inside, emerges after about 4 m
        # Going in: the same route backwards, started so that the door is reached mid-sequence.
        pts = pts[::-1]
        to_door = np.linalg.norm(np.diff(pts[:-1], axis=0), axis=1).sum()
        return pts, max(0.0, to_door - speed * rng.uniform(0.3, 0.8) * duration)

    def _walk_path(self, rng, crossing, cross_x, length):
        """A wandering path: heading drifts at random, the walker stays on the sidewalk band.

        Crossers walk to the corner, cross the cross street on its crosswalk
        (where cars wait behind the stop line), and walk on. The band keeps
        0.7 m from the sidewalk edges so a group walking abreast stays on it.
        """
        side = rng.choice([-1.0, 1.0])
        band = (11.3, 13.7)
        if crossing:
            if self.ego_turn_x is not None:
                side = 1.0  # the ego turns through the crosswalk on the -y side
            sx = rng.choice([-1.0, 1.0])
            y = side * (ROAD_HALF + 1.5)
            start = (cross_x + sx * (CROSS_HALF + rng.uniform(2, 8)), side * rng.uniform(*band))
            pts = [start, (cross_x + sx * (CROSS_HALF + 0.8), y), (cross_x - sx * (CROSS_HALF + 0.8), y),
                   (cross_x - sx * (CROSS_HALF + 3.0), side * 12.5)]
            x, y, heading = pts[-1][0], pts[-1][1], (0.0 if sx < 0 else np.pi)
        else:
            x, y = rng.uniform(self.x_lo - 10, self.x_hi + 10), side * rng.uniform(*band)
            heading = rng.choice([0.0, np.pi]) + rng.normal(0, 0.2)
            pts = [(x, y)]
        for _ in range(int(length / 2) + 2):
            heading += rng.normal(0, 0.35)
            x += 2.0 * np.cos(heading)
            y = side * np.clip(abs(y + 2.0 * 0.5 * np.sin(heading)), *band)
            pts.append((x, y))
        return np.array(pts, float)

    # --- queries --------------------------------------------------------------------------
    def ego_pose(self, t: float) -> np.ndarray:
        """world <- ego: on the terrain, pitched and rolled by its slope."""
        p, yaw = self.ego.xy_yaw(t)
        h = self.terrain.height
        z = float(h(p[0], p[1]))
        e = 0.5
        c, s = np.cos(yaw), np.sin(yaw)
        fwd = (h(p[0] + e * c, p[1] + e * s) - h(p[0] - e * c, p[1] - e * s)) / (2 * e)
        left = (h(p[0] - e * s, p[1] + e * c) - h(p[0] + e * s, p[1] - e * c)) / (2 * e)
        pitch, roll = -np.arctan(fwd), np.arctan(left)
        Ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
        Rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
        T = yaw_transform(yaw, p[0], p[1], z)
        T[:3, :3] = T[:3, :3] @ Ry @ Rx
        return T

    def actor_poses(self, t: float) -> np.ndarray:
        return np.stack([a.pose(t, self.terrain) for a in self.actors]) if self.actors else np.zeros((0, 4, 4))

    def scene(self, poses: np.ndarray, center_xy, radius: float) -> Primitives:
        """Static structure plus actors placed by ``poses``, within ``radius`` of a point."""
        near = [a.parts.moved(P) for a, P in zip(self.actors, poses)
                if a.mesh is None and np.hypot(*(P[:2, 3] - center_xy)) < radius + 15]
        return Primitives.concat([self.static] + near)

    def actor_surface_distance(self, index: int, pose: np.ndarray, xyz_world: np.ndarray) -> np.ndarray:
        """Unsigned distance of world points to actor ``index``'s surface when placed at ``pose``."""
        from flowkit.sim.raycast import signed_distance
        return np.abs(signed_distance(self.actors[index].parts.moved(pose), xyz_world)).min(axis=1)
