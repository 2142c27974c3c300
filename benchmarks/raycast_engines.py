"""Ray-casting engines for the simulator, timed on the same sweeps: flowkit's numpy caster against
triangle-mesh engines (trimesh with Embree through embreex; Open3D's RaycastingScene when installed).

    python benchmarks/raycast_engines.py [--seeds 3] [--sensor vlp32] [--repeats 5] [--ground-cell 1.0]

Each seed's street is built once; its primitives (boxes, vertical cylinders, spheres; porosity
off, so every engine sees solid shapes) and its terrain (a height field, as a triangle grid of
``--ground-cell`` metres for the mesh engines) are cast with one full sweep from the sensor's
first pose. Per engine: the median time of ``--repeats`` casts after one warm-up, the time to
build its acceleration structure (with the first cast: Embree builds it there), and its agreement with the numpy caster (the share of rays
whose hit / miss agrees and whose range differs by less than 5 cm; faceted cylinders and spheres
and the triangulated terrain differ a little). The CPU and thread count are printed with the table.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np


def primitive_mesh(prims, terrain, centre_xy, max_range: float, cell: float):
    """One triangle mesh ``(vertices, faces)`` of every primitive (world frame) and of the terrain
    around ``centre_xy`` (a grid of ``cell`` metres out to ``max_range``)."""
    import trimesh

    from flowkit.sim.raycast import BOX, CYLINDER

    parts = []
    for k in range(len(prims)):
        half = prims.size[k]
        if prims.kind[k] == BOX:
            m = trimesh.creation.box(extents=2 * half)
        elif prims.kind[k] == CYLINDER:
            m = trimesh.creation.cylinder(radius=half[0], height=2 * half[2], sections=24)
        else:
            m = trimesh.creation.icosphere(subdivisions=2, radius=half[0])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = prims.R[k], prims.c[k]
        m.apply_transform(T)
        parts.append(m)
    n = int(np.ceil(2 * max_range / cell)) + 1
    xs = centre_xy[0] + np.linspace(-max_range, max_range, n)
    ys = centre_xy[1] + np.linspace(-max_range, max_range, n)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), terrain(gx.ravel(), gy.ravel())], axis=1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    f = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    parts.append(trimesh.Trimesh(v, f, process=False))
    mesh = trimesh.util.concatenate(parts)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def engines():
    """``{name: build(vertices, faces) -> cast(origin, dirs) -> range (inf on a miss)}`` of the mesh engines present."""
    out = {}
    try:
        import trimesh
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        def build_embree(v, f):
            rmi = RayMeshIntersector(trimesh.Trimesh(v, f, process=False))

            def cast(origin, dirs):
                r = np.full(len(dirs), np.inf)
                tri, ray, loc = rmi.intersects_id(np.repeat(origin[None], len(dirs), 0), dirs,
                                                  multiple_hits=False, return_locations=True)
                r[ray] = np.linalg.norm(loc - origin, axis=1)
                return r
            return cast
        out["trimesh + embreex (Embree)"] = build_embree
    except ImportError:
        pass
    try:
        import open3d as o3d

        def build_o3d(v, f):
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))

            def cast(origin, dirs):
                rays = np.concatenate([np.repeat(origin[None], len(dirs), 0), dirs], 1).astype(np.float32)
                return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
            return cast
        out["Open3D RaycastingScene"] = build_o3d
    except ImportError:
        pass
    return out


def main(argv=None) -> int:
    from flowkit.bench import cpu_description, time_calls
    from flowkit.sim.raycast import MISS, cast, rotate
    from flowkit.sim.sequence import build_world
    from flowkit.sim.splits import split_seeds

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="VAL-split streets")
    ap.add_argument("--sensor", default="vlp32")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--ground-cell", type=float, default=1.0, help="terrain triangle grid for the mesh engines, m")
    args = ap.parse_args(argv)

    mesh_engines = engines()
    rows = {name: {"ms": [], "build_ms": [], "agree": []} for name in ["numpy (flowkit.sim.raycast)", *mesh_engines]}
    info = []
    for seed in split_seeds("val", args.seeds):
        world, cfg = build_world(seed, 2, sensor=args.sensor)
        E = world.ego_pose(0.0)
        origin = E[:3, 3] + E[:3, 2] * cfg.mount_height
        dirs = rotate(cfg.directions(), E[:3, :3])
        prims = world.scene(world.actor_poses(0.0), E[:2, 3], cfg.max_range)
        prims.porosity[:] = 0.0
        rng = np.random.default_rng(0)

        def numpy_cast():
            t, index, _ = cast(origin, dirs, prims, cfg.max_range, rng, world.terrain)
            return np.where((index != MISS) & (t <= cfg.max_range), t, np.inf)

        ref = numpy_cast()
        name0 = "numpy (flowkit.sim.raycast)"
        rows[name0]["ms"].append(time_calls(numpy_cast, repeats=args.repeats)[0].median_ms)
        rows[name0]["build_ms"].append(0.0)
        rows[name0]["agree"].append(1.0)
        t0 = time.perf_counter()
        v, f = primitive_mesh(prims, world.terrain, origin[:2], cfg.max_range, args.ground_cell)
        mesh_ms = 1e3 * (time.perf_counter() - t0)
        info.append(f"seed {seed}: {len(dirs)} rays, {len(prims)} primitives, {len(f)} triangles "
                    f"(meshing {mesh_ms:.0f} ms), {np.isfinite(ref).mean():.0%} of the rays hit")
        for name, build in mesh_engines.items():
            t0 = time.perf_counter()
            engine = build(v, f)
            r = engine(origin, dirs)
            rows[name]["build_ms"].append(1e3 * (time.perf_counter() - t0))
            r = np.where(r <= cfg.max_range, r, np.inf)
            both = np.isfinite(r) & np.isfinite(ref)
            close = np.zeros(len(r), bool)
            close[both] = np.abs(r[both] - ref[both]) < 0.05
            same = close | (~np.isfinite(r) & ~np.isfinite(ref))
            rows[name]["agree"].append(float(same.mean()))
            rows[name]["ms"].append(time_calls(lambda: engine(origin, dirs), repeats=args.repeats)[0].median_ms)

    print(f"CPU: {cpu_description()}, {os.cpu_count()} logical cores; "
          f"sensor {args.sensor}; {args.seeds} VAL streets; median of {args.repeats} casts per street")
    for line in info:
        print("  " + line)
    base = np.median(rows["numpy (flowkit.sim.raycast)"]["ms"])
    print("\n| engine | cast ms per sweep (median over streets) | x numpy | build + first cast ms | rays agreeing with numpy |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, r in rows.items():
        ms = float(np.median(r["ms"]))
        print(f"| {name} | {ms:.1f} | {ms / base:.2f} | {np.median(r['build_ms']):.0f} | {100 * np.mean(r['agree']):.1f} % |")
    if not mesh_engines:
        print("\nno mesh engine installed: pip install trimesh embreex (or open3d)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
