"""Procedural triangle meshes of street actors, for the simulator's mesh world.

The box world builds every actor from a few boxes and cylinders, so a car is a perfect L in a
bird's-eye view and every surface is a plane. Real cars are curved: their sides bulge, the cabin
is narrower than the body, glass returns few points, and the wheels show under wheel arches.
A network trained on boxes learns boxes. This module builds, for each actor's labelled box:

- vehicles (sedan, SUV, van, box truck, truck, bus): a lofted body whose cross-sections are
  superellipses (rounded corners), with a hood, a windshield, a roof, a rear window and a
  tumblehome above the belt line; glass faces; wheels under wheel arches; mirrors;
- pedestrians: torso, head, two legs and two arms as capsules; legs and arms swing with the
  distance walked, and each limb is its own part, so flow labels follow the limb;
- cyclists: two wheels, a frame and a rider whose legs turn with the cranks.

Every mesh lives in its actor's frame (x forward, origin on the ground under the box centre)
and fits inside the labelled box, a little inside it for vehicles, as real labels are drawn. ``ActorMesh.posed(arc)`` gives the vertices after the
articulation for a distance ``arc`` travelled; rigid actors have one part.
Needs trimesh (the ``mesh`` extra); casting uses Embree through embreex.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BODY, GLASS, TYRE, SKIN = 0, 1, 2, 3

# Share of rays that return from a glass face (the rest pass through it): real windows give a
# few sparse returns, and the returns behind them (seats, the far side) show through.
GLASS_RETURN = (0.05, 0.3)


@dataclass
class ActorMesh:
    vertices: np.ndarray    # (V, 3) actor frame, rest pose
    faces: np.ndarray       # (F, 3) int64
    vert_part: np.ndarray   # (V,) int: which articulated part moves each vertex
    face_material: np.ndarray  # (F,) int8: BODY, GLASS, TYRE or SKIN
    face_reflect: np.ndarray   # (F,) reflectivity in [0, 1]
    pivots: np.ndarray      # (P, 3) pivot of each part (actor frame)
    amplitude: np.ndarray   # (P,) swing amplitude about the actor's y axis, rad (0: rigid)
    phase: np.ndarray       # (P,) phase offset, rad
    cycle_m: float = 1.4    # distance travelled per swing cycle, m
    glass_return: float = 0.15

    @property
    def face_part(self) -> np.ndarray:
        return self.vert_part[self.faces[:, 0]]

    def part_transforms(self, arc: float) -> np.ndarray:
        """(P, 4, 4) actor <- part-at-rest transforms after travelling ``arc`` metres."""
        ang = self.amplitude * np.sin(2 * np.pi * arc / self.cycle_m + self.phase)
        c, s = np.cos(ang), np.sin(ang)
        T = np.tile(np.eye(4), (len(ang), 1, 1))
        T[:, 0, 0], T[:, 0, 2], T[:, 2, 0], T[:, 2, 2] = c, s, -s, c  # rotation about y
        T[:, :3, 3] = self.pivots - np.einsum("pij,pj->pi", T[:, :3, :3], self.pivots)
        return T

    def posed(self, arc: float) -> np.ndarray:
        T = self.part_transforms(arc)[self.vert_part]
        return np.einsum("vij,vj->vi", T[:, :3, :3], self.vertices) + T[:, :3, 3]


def _merge(parts):
    """``[(vertices, faces, part, material, reflect), ...]`` -> one mesh's arrays."""
    vs, fs, vp, fm, fr = [], [], [], [], []
    n = 0
    for v, f, part, material, reflect in parts:
        vs.append(v)
        fs.append(f + n)
        vp.append(np.full(len(v), part, np.int32))
        fm.append(np.broadcast_to(np.asarray(material, np.int8), (len(f),)))
        fr.append(np.broadcast_to(np.asarray(reflect, float), (len(f),)))
        n += len(v)
    return np.vstack(vs), np.vstack(fs).astype(np.int64), np.concatenate(vp), np.concatenate(fm), np.concatenate(fr)


def _trimesh_part(mesh, T=None):
    if T is not None:
        mesh.apply_transform(T)
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)


def _place(R=np.eye(3), t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


ROT_Y_AXLE = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # cylinder axis z -> y


def _loft(xs, half_w, z_lo, z_hi, belt, tumble, n_around: int = 28, power: float = 5.0):
    """A closed body lofted along x: at each station a superellipse of exponent ``power`` spanning
    ``[-half_w, half_w] x [z_lo, z_hi]``, narrowed above the belt line to ``tumble`` of its width.
    Returns vertices, faces and each face's (station, angle) position for materials."""
    th = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    c, s = np.cos(th), np.sin(th)
    e = 2.0 / power
    uy = np.sign(c) * np.abs(c) ** e   # -1..1 across
    uz = np.sign(s) * np.abs(s) ** e   # -1..1 up
    zc = 0.5 * (z_lo + z_hi)
    hz = 0.5 * (z_hi - z_lo)
    z = zc[:, None] + hz[:, None] * uz[None]
    above = np.clip((z - belt[:, None]) / np.maximum(z_hi - belt, 1e-3)[:, None], 0.0, 1.0)
    width = half_w[:, None] * (1.0 - (1.0 - tumble) * above)
    y = width * uy[None]
    x = np.broadcast_to(xs[:, None], z.shape)
    v = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    n_st = len(xs)
    a = np.arange(n_around)
    b = (a + 1) % n_around
    faces = []
    where = []
    for k in range(n_st - 1):
        p, q = k * n_around, (k + 1) * n_around
        faces.append(np.stack([p + a, q + a, q + b], 1))
        faces.append(np.stack([p + a, q + b, p + b], 1))
        where += [(k, a), (k, a)]
    # End caps: fans around a centre vertex.
    caps = []
    for k, sign in ((0, -1), (n_st - 1, 1)):
        centre = len(v) + len(caps)
        caps.append([xs[k], 0.0, zc[k]])
        p = k * n_around
        f = np.stack([np.full(n_around, centre), p + b, p + a], 1) if sign > 0 else \
            np.stack([np.full(n_around, centre), p + a, p + b], 1)
        faces.append(f)
        where.append((k, a))
    v = np.vstack([v, np.array(caps)])
    station = np.concatenate([np.full(len(w[1]), w[0]) for w in where])
    angle = np.concatenate([w[1] for w in where])
    return v, np.vstack(faces), station, th[angle]


VEHICLE_KINDS = ("sedan", "suv", "van", "box_truck", "truck", "bus")


def vehicle_mesh(rng: np.random.Generator, size, kind: str) -> ActorMesh:
    """A vehicle filling the labelled box ``size`` (l, w, h)."""
    import trimesh

    if kind not in VEHICLE_KINDS:
        raise ValueError(f"vehicle kind must be one of {VEHICLE_KINDS}, got {kind!r}")
    # Human-drawn boxes are loose: real bodies sit a few centimetres to decimetres inside them.
    l = float(size[0]) - 2 * rng.uniform(0.03, 0.15)
    w = float(size[1]) - 2 * rng.uniform(0.02, 0.1)
    h = float(size[2]) - rng.uniform(0.0, 0.08)
    paint = rng.uniform(0.2, 0.75)
    r_wheel = float(np.clip(0.17 * h + 0.08, 0.3, 0.55))
    clearance = rng.uniform(0.15, 0.25) + (0.1 if kind in ("truck", "box_truck", "bus") else 0.0)
    n_st = 44
    xs = np.linspace(-l / 2, l / 2, n_st)
    u = xs / (l / 2)  # -1 rear .. 1 front
    # Profile of the top edge along x, as (u, height share) knots per kind.
    profiles = {
        "sedan": [(-1, 0.55), (-0.9, 0.66), (-0.55, 0.68), (-0.3, 1.0), (0.2, 1.0), (0.45, 0.64), (0.9, 0.6), (1, 0.5)],
        "suv": [(-1, 0.75), (-0.92, 1.0), (0.3, 1.0), (0.5, 0.7), (0.92, 0.64), (1, 0.55)],
        "van": [(-1, 0.9), (-0.95, 1.0), (0.55, 1.0), (0.8, 0.62), (0.96, 0.58), (1, 0.5)],
        "bus": [(-1, 0.95), (-0.97, 1.0), (0.97, 1.0), (1, 0.92)],
        "box_truck": [(-1, 1.0), (0.55, 1.0), (0.56, 0.78), (0.85, 0.76), (0.97, 0.5), (1, 0.45)],
        "truck": [(-1, 1.0), (0.6, 1.0), (0.61, 0.8), (0.88, 0.78), (0.98, 0.5), (1, 0.45)],
    }
    knots = np.array(profiles[kind])
    top_share = np.interp(u, knots[:, 0], knots[:, 1]) * rng.uniform(0.97, 1.0)
    z_hi = np.maximum(top_share * h, clearance + 0.3)
    belt_share = {"sedan": 0.62, "suv": 0.6, "van": 0.55, "bus": 0.35, "box_truck": 0.5, "truck": 0.5}[kind]
    belt = np.minimum(np.full(n_st, belt_share * h), z_hi - 0.05)
    # Rounded nose and tail: the width tapers over the last few decimetres.
    end = np.clip((np.abs(xs) - (l / 2 - 0.35)) / 0.35, 0.0, 1.0)
    half_w = (w / 2 - 0.02) * np.sqrt(np.clip(1.0 - 0.6 * end ** 2, 0.2, 1.0))
    # Wheel arches: the lower edge rises over each axle.
    axles = np.array([-0.33, 0.33]) * l if l < 7 else np.array([-0.4, -0.27, 0.38]) * l
    z_lo = np.full(n_st, clearance)
    for ax in axles:
        d = np.abs(xs - ax)
        arch = np.sqrt(np.clip((r_wheel + 0.06) ** 2 - d ** 2, 0.0, None))
        z_lo = np.maximum(z_lo, np.where(d < r_wheel + 0.06, r_wheel + arch * 0.9, 0.0))
    z_lo = np.minimum(z_lo, z_hi - 0.2)
    tumble = 0.82 if kind in ("sedan", "suv", "van") else 0.97
    v, f, station, angle = _loft(xs, half_w, z_lo, z_hi, belt, tumble, power=rng.uniform(4.0, 7.0))
    # Glass: faces above the belt line (with a frame margin) on the cabin stations.
    face_z = v[f].mean(axis=1)[:, 2]
    zs_hi = z_hi[station]
    cabin = z_hi[station] > belt[station] + 0.25  # the windshield's slope included
    glass = cabin & (face_z > belt[station] + 0.06) & (face_z < zs_hi - 0.06)
    if kind in ("box_truck", "truck"):
        glass &= u[station] > 0.6  # only the cab has windows
    if kind == "bus":
        glass &= face_z < zs_hi - 0.35
    parts = [(v, f, 0, np.where(glass, GLASS, BODY), np.where(glass, 0.1, paint))]
    for ax in axles:
        for side in (-1, 1):
            wheel = trimesh.creation.cylinder(radius=r_wheel, height=0.22, sections=18)
            wv, wf = _trimesh_part(wheel, _place(ROT_Y_AXLE, (ax, side * (w / 2 - 0.15), r_wheel)))
            parts.append((wv, wf, 0, TYRE, 0.05))
    if kind != "bus":
        # At the front end of the roof (the A pillar), or near the front of a truck's cab.
        x_m = xs[np.flatnonzero(top_share > 0.85).max()] if kind in ("sedan", "suv", "van") else 0.85 * l / 2
        for side in (-1, 1):
            mirror = trimesh.creation.box(extents=(0.12, 0.14, 0.12))
            mv, mf = _trimesh_part(mirror, _place(t=(x_m - 0.1, side * (w / 2 - 0.05), belt_share * h + 0.05)))
            parts.append((mv, mf, 0, BODY, paint))
    V, F, vp, fm, fr = _merge(parts)
    # Keep it inside the labelled box (mirrors may stick out by the AV2 convention; clip them in).
    V[:, 1] = np.clip(V[:, 1], -w / 2, w / 2)
    return ActorMesh(V, F, vp, fm, fr, pivots=np.zeros((1, 3)), amplitude=np.zeros(1), phase=np.zeros(1),
                     glass_return=rng.uniform(*GLASS_RETURN))


def _capsule(radius, length, base, tip_down: bool = True):
    """A capsule from ``base`` (its top end) hanging ``length`` down (or up)."""
    import trimesh

    m = trimesh.creation.capsule(height=max(length - 2 * radius, 1e-3), radius=radius, count=[8, 8])
    # trimesh's capsule spans z in [-r, height + r]... centre it, then hang it from its top.
    zmin, zmax = m.vertices[:, 2].min(), m.vertices[:, 2].max()
    off = -zmax if tip_down else -zmin
    return _trimesh_part(m, _place(t=(base[0], base[1], base[2] + off)))


def pedestrian_mesh(rng: np.random.Generator, size) -> ActorMesh:
    """Torso, head, legs and arms, scaled to the box height; legs and arms swing."""
    import trimesh

    h = float(size[2])
    s = h / 1.72
    cloth = rng.uniform(0.15, 0.5)
    hip, shoulder = 0.92 * s, 1.42 * s
    torso = trimesh.creation.capsule(height=0.42 * s, radius=0.15 * s, count=[10, 10])
    torso.apply_scale([0.75, 1.2, 1.0])
    tv, tf = _trimesh_part(torso, _place(t=(0.0, 0.0, hip + 0.34 * s)))  # trimesh's capsule is centred
    head = trimesh.creation.icosphere(subdivisions=1, radius=0.11 * s)
    hv, hf = _trimesh_part(head, _place(t=(0.0, 0.0, h - 0.11 * s)))
    parts = [(tv, tf, 0, SKIN, cloth), (hv, hf, 0, SKIN, rng.uniform(0.2, 0.45))]
    pivots = [(0.0, 0.0, hip)]
    for k, side in enumerate((-1, 1)):
        lv, lf = _capsule(0.07 * s, hip, (0.0, side * 0.1 * s, hip))
        parts.append((lv, lf, 1 + k, SKIN, cloth * 0.8))
        pivots.append((0.0, side * 0.1 * s, hip))
    for k, side in enumerate((-1, 1)):
        av, af = _capsule(0.045 * s, 0.62 * s, (0.0, side * 0.24 * s, shoulder))
        parts.append((av, af, 3 + k, SKIN, cloth))
        pivots.append((0.0, side * 0.24 * s, shoulder))
    V, F, vp, fm, fr = _merge(parts)
    leg, arm = rng.uniform(0.3, 0.45), rng.uniform(0.2, 0.35)
    phase0 = rng.uniform(0, 2 * np.pi)
    # Legs in antiphase; each arm swings against the leg on its side.
    amplitude = np.array([0.0, leg, leg, arm, arm])
    phase = phase0 + np.array([0.0, 0.0, np.pi, np.pi, 0.0])
    return ActorMesh(V, F, vp, fm, fr, pivots=np.array(pivots), amplitude=amplitude, phase=phase,
                     cycle_m=rng.uniform(1.2, 1.6) * s)


def cyclist_mesh(rng: np.random.Generator, size) -> ActorMesh:
    """A bicycle (wheels, frame) and its rider; the rider's legs turn with the cranks."""
    import trimesh

    l, h = float(size[0]), float(size[2])
    r = 0.34
    frame = rng.uniform(0.2, 0.6)
    parts = []
    for x in (-l / 2 + r + 0.05, l / 2 - r - 0.05):
        wheel = trimesh.creation.cylinder(radius=r, height=0.04, sections=20)
        wv, wf = _trimesh_part(wheel, _place(ROT_Y_AXLE, (x, 0.0, r)))
        parts.append((wv, wf, 0, TYRE, 0.08))
    for a, b in (((-0.5, 0.35), (0.0, 0.85)), ((0.0, 0.85), (0.45, 0.8)), ((-0.5, 0.35), (0.45, 0.8)),
                 ((0.45, 0.8), (0.52, 1.05))):
        p0, p1 = np.array([a[0], 0.0, a[1]]), np.array([b[0], 0.0, b[1]])
        tube = trimesh.creation.cylinder(radius=0.025, segment=np.stack([p0, p1]), sections=6)
        tv, tf = _trimesh_part(tube)
        parts.append((tv, tf, 0, BODY, frame))
    seat = 0.95
    cloth = rng.uniform(0.15, 0.5)
    torso = trimesh.creation.capsule(height=0.4, radius=0.15, count=[10, 10])
    torso.apply_scale([0.8, 1.15, 1.0])
    lean = np.radians(rng.uniform(20, 40))
    Rl = np.array([[np.cos(lean), 0, np.sin(lean)], [0, 1, 0], [-np.sin(lean), 0, np.cos(lean)]])
    hip = np.array([-0.05, 0.0, seat + 0.05])
    tv, tf = _trimesh_part(torso, _place(Rl, hip + Rl @ np.array([0.0, 0.0, 0.35])))  # centred capsule
    parts.append((tv, tf, 0, SKIN, cloth))
    head = trimesh.creation.icosphere(subdivisions=1, radius=0.12)
    top = hip + Rl @ np.array([0.0, 0.0, 0.72])
    hv, hf = _trimesh_part(head, _place(t=(top[0] + 0.05, 0.0, min(top[2] + 0.08, h - 0.12))))
    parts.append((hv, hf, 0, SKIN, cloth))
    pivots = [(0.0, 0.0, seat)]
    for k, side in enumerate((-1, 1)):
        lv, lf = _capsule(0.065, seat - 0.15, (-0.05, side * 0.12, seat))
        parts.append((lv, lf, 1 + k, SKIN, cloth * 0.8))
        pivots.append((-0.05, side * 0.12, seat))
    V, F, vp, fm, fr = _merge(parts)
    V[:, 2] = np.minimum(V[:, 2], h)
    amplitude = np.array([0.0, 0.35, 0.35])
    phase = rng.uniform(0, 2 * np.pi) + np.array([0.0, 0.0, np.pi])
    # One crank turn per ~5 m ridden (a middle gear).
    return ActorMesh(V, F, vp, fm, fr, pivots=np.array(pivots), amplitude=amplitude, phase=phase,
                     cycle_m=rng.uniform(4.0, 6.0))


def vehicle_kind(class_name: str, size, rng) -> str:
    if class_name == "BUS":
        return "bus"
    if class_name == "BOX_TRUCK":
        return "box_truck"
    if class_name == "TRUCK":
        return "truck"
    l, _, h = size
    if h > 1.9 or l > 5.2:
        return "van"
    return str(rng.choice(["sedan", "sedan", "suv", "van"] if h > 1.6 else ["sedan", "sedan", "suv"]))


def actor_mesh(class_name: str, size, rng: np.random.Generator) -> ActorMesh | None:
    """The mesh of one actor of ``class_name`` filling its box ``size``; None for the classes that
    keep their primitives (cones)."""
    if class_name in ("REGULAR_VEHICLE", "BOX_TRUCK", "TRUCK", "BUS", "LARGE_VEHICLE"):
        return vehicle_mesh(rng, size, vehicle_kind(class_name, size, rng))
    if class_name == "PEDESTRIAN":
        return pedestrian_mesh(rng, size)
    if class_name == "BICYCLIST":
        return cyclist_mesh(rng, size)
    return None
