"""benchmarks/raycast_engines.py: the mesh of the simulator's primitives casts like the primitives."""
import numpy as np
import pytest

from scripts import load_script


def test_the_mesh_engine_agrees_with_the_numpy_caster_on_a_street():
    pytest.importorskip("trimesh")
    pytest.importorskip("embreex")
    from flowkit.sim.raycast import MISS, cast, rotate
    from flowkit.sim.sequence import build_world
    from flowkit.sim.splits import split_seeds

    bench = load_script("benchmarks/raycast_engines.py")
    world, cfg = build_world(split_seeds("val", 1)[0], 2)
    E = world.ego_pose(0.0)
    origin = E[:3, 3] + E[:3, 2] * cfg.mount_height
    dirs = rotate(cfg.directions()[::7], E[:3, :3])
    prims = world.scene(world.actor_poses(0.0), E[:2, 3], cfg.max_range)
    prims.porosity[:] = 0.0
    t, index, _ = cast(origin, dirs, prims, cfg.max_range, np.random.default_rng(0), world.terrain)
    ref = np.where((index != MISS) & (t <= cfg.max_range), t, np.inf)
    v, f = bench.primitive_mesh(prims, world.terrain, origin[:2], cfg.max_range, 1.0)
    r = bench.engines()["trimesh + embreex (Embree)"](v, f)(origin, dirs)
    r = np.where(r <= cfg.max_range, r, np.inf)
    both = np.isfinite(r) & np.isfinite(ref)
    assert (np.isfinite(r) == np.isfinite(ref)).mean() > 0.97
    # Boxes and flat ground are exact; faceted cylinders, spheres and the terrain grid differ by centimetres.
    assert np.median(np.abs(r[both] - ref[both])) < 0.005 and (np.abs(r[both] - ref[both]) < 0.05).mean() > 0.95
