"""Casting the mesh world's actors with Embree (trimesh + embreex), and their per-part motion.

The static street (buildings, vegetation, terrain) stays in the primitive caster of
:mod:`flowkit.sim.raycast`; actors with a mesh are posed per frame, merged into one triangle
soup and cast with Embree; the renderer keeps the nearer of the two hits per ray.
``benchmarks/raycast_engines.py`` measured Embree against the numpy caster on the same sweeps.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowkit.sim.meshes import GLASS

MESH = -3  # primitive index reported for rays whose nearest hit is an actor mesh


@dataclass
class PosedMeshes:
    """Every meshed actor near the sensor, posed in the world at one time."""
    vertices: np.ndarray   # (V, 3) world
    faces: np.ndarray      # (F, 3)
    owner: np.ndarray      # (F,) actor index
    part: np.ndarray       # (F,) articulated part of that actor
    material: np.ndarray   # (F,) int8
    reflect: np.ndarray    # (F,)
    glass_return: np.ndarray  # (F,) chance that a ray hitting this face returns (1 unless glass)

    def __len__(self) -> int:
        return len(self.faces)


def arc_length(motion, t: float) -> float:
    """Distance travelled by ``t`` (drives the limbs' swing); 0 for fixed poses."""
    return float(motion.arc(t)) if hasattr(motion, "arc") else 0.0


def pose_meshes(actors, poses: np.ndarray, t: float, center_xy, radius: float) -> PosedMeshes:
    vs, fs, owner, part, mat, refl, glass = [], [], [], [], [], [], []
    n = 0
    for a_idx, (actor, P) in enumerate(zip(actors, poses)):
        m = actor.mesh
        if m is None or np.hypot(*(P[:2, 3] - center_xy)) >= radius + 15:
            continue
        v = m.posed(arc_length(actor.motion, t)) @ P[:3, :3].T + P[:3, 3]
        vs.append(v)
        fs.append(m.faces + n)
        n += len(v)
        owner.append(np.full(len(m.faces), a_idx, np.int32))
        part.append(m.face_part)
        mat.append(m.face_material)
        refl.append(m.face_reflect)
        glass.append(np.where(m.face_material == GLASS, m.glass_return, 1.0))
    if not vs:
        return PosedMeshes(np.zeros((0, 3)), np.zeros((0, 3), np.int64), *(np.zeros(0, d) for d in
                           (np.int32, np.int32, np.int8, float, float)))
    return PosedMeshes(np.vstack(vs), np.vstack(fs), *(np.concatenate(x) for x in (owner, part, mat, refl, glass)))


def cast(scene: PosedMeshes, origin: np.ndarray, dirs: np.ndarray, rng: np.random.Generator,
         max_passes: int = 3):
    """Nearest returning hit per ray: ``(t, face, normal)``; ``t`` inf and ``face`` -1 on a miss.

    A ray that hits glass returns with that face's ``glass_return`` chance; otherwise it goes on
    from just behind the glass (at most ``max_passes`` surfaces per ray).
    """
    n = len(dirs)
    t = np.full(n, np.inf)
    face = np.full(n, -1, np.int64)
    normal = np.zeros((n, 3))
    if len(scene) == 0 or n == 0:
        return t, face, normal
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    mesh = trimesh.Trimesh(scene.vertices, scene.faces, process=False)
    caster = RayMeshIntersector(mesh)
    todo = np.arange(n)
    start = np.repeat(np.asarray(origin, float)[None], n, axis=0)
    travelled = np.zeros(n)
    for _ in range(max_passes):
        if len(todo) == 0:
            break
        tri, ray, loc = caster.intersects_id(start[todo], dirs[todo], multiple_hits=False, return_locations=True)
        if len(ray) == 0:
            break
        rays = todo[ray]
        dist = travelled[rays] + np.einsum("ij,ij->i", loc - start[rays], dirs[rays])
        passes = rng.random(len(rays)) >= scene.glass_return[tri]
        done = ~passes
        t[rays[done]] = dist[done]
        face[rays[done]] = tri[done]
        # Go on from 1 cm behind the glass.
        go = rays[passes]
        start[go] = loc[passes] + 0.01 * dirs[go]
        travelled[go] = dist[passes] + 0.01
        todo = go
    hit = face >= 0
    tri_v = scene.vertices[scene.faces[face[hit]]]
    nrm = np.cross(tri_v[:, 1] - tri_v[:, 0], tri_v[:, 2] - tri_v[:, 0])
    normal[hit] = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return t, face, normal


def part_motion(actor, P0: np.ndarray, P1: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """(parts, 4, 4) world motion t0 -> t1 of each articulated part of a meshed actor placed at
    ``P0`` / ``P1``: the actor's rigid motion composed with each limb's swing."""
    m = actor.mesh
    T0 = P0 @ m.part_transforms(arc_length(actor.motion, t0))
    T1 = P1 @ m.part_transforms(arc_length(actor.motion, t1))
    M = T1 @ np.linalg.inv(T0)
    # A part that did not move (a parked car, a standing walker) gets exactly zero motion, as in
    # the box world, not the rounding error of T1 @ inv(T0).
    M[np.all(T0 == T1, axis=(1, 2))] = np.eye(4)
    return M
