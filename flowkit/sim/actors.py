"""Street actors: rigid bodies made of primitives, each with a labelled box and a motion.

Every actor is built in its own frame (origin on the ground under the box
centre, x forward) and placed by its motion's pose at any time.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowkit.runtime.geometry import yaw_transform
from flowkit.sim.raycast import BOX, CYLINDER, SPHERE, Primitives, make_part


@dataclass
class Actor:
    track_id: int
    class_index: int
    parts: Primitives           # in the actor's frame (origin on the ground, under the box centre)
    size: np.ndarray            # l, w, h of the labelled box
    motion: object              # PathMotion or FixedMotion
    mesh: object = None         # flowkit.sim.meshes.ActorMesh in the mesh world (then parts are not cast)

    def pose(self, t: float, terrain) -> np.ndarray:
        p, yaw = self.motion.xy_yaw(t)
        return yaw_transform(yaw, p[0], p[1], float(terrain.height(p[0], p[1])))  # not on the texture


def car_parts(rng, owner):
    l, w = rng.uniform(4.0, 5.0), rng.uniform(1.75, 1.95)
    hb = rng.uniform(0.7, 0.9)
    hc = rng.uniform(0.45, 0.6)
    refl = rng.uniform(0.2, 0.75)  # paint; below the retro-reflective range
    parts = [make_part(BOX, (0, 0, 0.2 + hb / 2), (l / 2, w / 2, hb / 2), reflect=refl, owner=owner),
             make_part(BOX, (-0.15 * l, 0, 0.2 + hb + hc / 2), (0.27 * l, w / 2 - 0.12, hc / 2), reflect=refl * 0.6,
                       owner=owner)]
    # Wheels make the low side of the car visible below the body, as in real sweeps.
    for sx in (-0.33 * l, 0.33 * l):
        for sy in (-w / 2 + 0.15, w / 2 - 0.15):
            wheel = make_part(CYLINDER, (0, 0, 0), (0.33, 0.33, 0.11), reflect=0.1, owner=owner)
            wheel.R = np.array([[[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]])  # axle along y
            wheel.c = np.array([[sx, sy, 0.33]])
            parts.append(wheel)
    return Primitives.concat(parts), np.array([l, w, 0.2 + hb + hc])


def truck_parts(rng, owner):
    kind = rng.choice(["BOX_TRUCK", "TRUCK", "BUS"])
    refl = rng.uniform(0.25, 0.75)
    if kind == "BUS":
        l, w, h = rng.uniform(10.5, 12.5), 2.55, rng.uniform(3.0, 3.3)
        parts = [make_part(BOX, (0, 0, 0.3 + (h - 0.3) / 2), (l / 2, w / 2, (h - 0.3) / 2), reflect=refl, owner=owner)]
    else:
        l, w, h = rng.uniform(6.5, 9.0), rng.uniform(2.3, 2.5), rng.uniform(3.0, 3.8)
        cab = 2.0
        parts = [make_part(BOX, (l / 2 - cab / 2, 0, 0.4 + (h * 0.75 - 0.4) / 2), (cab / 2, w / 2 - 0.05, (h * 0.75 - 0.4) / 2),
                           reflect=refl, owner=owner),
                 make_part(BOX, (-cab / 2 - 0.1, 0, 0.8 + (h - 0.8) / 2), ((l - cab - 0.2) / 2, w / 2, (h - 0.8) / 2),
                           reflect=rng.uniform(0.3, 0.75), owner=owner)]
    return Primitives.concat(parts), np.array([l, w, h]), kind


def pedestrian_parts(rng, owner):
    s = rng.uniform(0.85, 1.1)
    parts = [make_part(BOX, (0, 0, 0.43 * s), (0.13, 0.18, 0.43 * s), reflect=0.3, owner=owner),       # legs
             make_part(CYLINDER, (0, 0, 1.15 * s), (0.19, 0.19, 0.3 * s), reflect=0.4, owner=owner),   # torso
             make_part(SPHERE, (0, 0, 1.58 * s), (0.12 * s,) * 3, reflect=0.35, owner=owner)]          # head
    return Primitives.concat(parts), np.array([0.5, 0.6, 1.72 * s])


def cone_parts(rng, owner):
    # A cone as a stack of two cylinders (wide base, narrower top).
    parts = [make_part(CYLINDER, (0, 0, 0.15), (0.16, 0.16, 0.15), reflect=0.7, owner=owner),
             make_part(CYLINDER, (0, 0, 0.5), (0.09, 0.09, 0.2), reflect=0.9, owner=owner)]
    return Primitives.concat(parts), np.array([0.36, 0.36, 0.7])


def cyclist_parts(rng, owner):
    # Bike and rider are one instance, as AV2 labels BICYCLIST.
    parts = [make_part(BOX, (0, 0, 0.5), (0.85, 0.12, 0.38), reflect=0.35, owner=owner),             # bicycle
             make_part(CYLINDER, (-0.1, 0, 1.25), (0.2, 0.2, 0.32), reflect=0.4, owner=owner),        # rider
             make_part(SPHERE, (0.0, 0, 1.72), (0.13,) * 3, reflect=0.4, owner=owner)]                # head
    return Primitives.concat(parts), np.array([1.8, 0.6, 1.85])
