"""The ray caster and sensors against shapes whose answers are known in closed form."""
from __future__ import annotations

import numpy as np
import pytest

from flowkit.sim import CLASS_NAMES, make_sensor, make_sequence
from flowkit.sim.raycast import BOX, CYLINDER, MISS, SPHERE, Primitives, cast, ground_hit, make_part, signed_distance
from flowkit.sim.sensor import VLP32C_ELEVATIONS
from flowkit.sim.sequence import build_world

pytestmark = pytest.mark.runtime


def _rays(n=4000, seed=0):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("kind,half", [(BOX, (1.0, 0.5, 0.7)), (CYLINDER, (0.6, 0.6, 1.0)), (SPHERE, (0.8, 0.8, 0.8))])
def test_hits_lie_on_the_surface_and_misses_really_miss(kind, half):
    prims = make_part(kind, (2.5, 1.0, 0.5), half, yaw=0.4)
    prims.R = prims.R @ np.array([[[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]]])  # tilt too
    origin = np.zeros(3)
    dirs = _rays(20000)
    t, idx, normal = cast(origin, dirs, prims, 50.0, np.random.default_rng(0))
    hit = idx == 0
    assert 50 < hit.sum() < len(dirs) - 50 and (idx[~hit] == MISS).all()
    p = origin + t[hit, None] * dirs[hit]
    assert np.abs(signed_distance(prims, p)).max() < 1e-9
    assert np.allclose(np.linalg.norm(normal[hit], axis=1), 1.0)
    # A miss: no point along the ray up to 50 m is inside the shape.
    steps = np.linspace(0, 6, 601)
    inside = signed_distance(prims, (steps[:, None, None] * dirs[~hit][::10][None]).reshape(-1, 3)) < -1e-3
    assert not inside.any()
    # The hit is the first one: a little closer is still outside.
    assert (signed_distance(prims, origin + (t[hit, None] - 1e-3) * dirs[hit]) > 0).all()


def test_nearest_surface_occludes_the_ones_behind():
    front = make_part(BOX, (5.0, 0.0, 0.0), (0.5, 1.0, 1.0), owner=0)
    back = make_part(BOX, (10.0, 0.0, 0.0), (0.5, 3.0, 3.0), owner=1)
    dirs = _rays(20000)
    for prims in (Primitives.concat([front, back]), Primitives.concat([back, front])):
        t, idx, _ = cast(np.zeros(3), dirs, prims, 50.0, np.random.default_rng(0))
        owner = np.where(idx >= 0, prims.owner[np.maximum(idx, 0)], -1)
        assert ((owner == 0) | (owner == 1)).sum() > 100
        assert (t[owner == 0] < 5.0).all() and (t[owner == 1] >= 9.5).all()
        # Rays whose line passes through the front box never report the back one.
        through_front = signed_distance(front, 5.0 / np.maximum(dirs[:, :1], 1e-9) * dirs)[:, 0] <= 0
        assert not (through_front & (dirs[:, 0] > 0) & (owner == 1)).any()


def test_culling_gives_the_same_answer_as_brute_force():
    world, cfg = build_world(3, 1, sensor="vlp16")
    prims = world.scene(world.actor_poses(0.0), world.ego_pose(0.0)[:2, 3], cfg.max_range)
    prims.porosity[:] = 0.0  # porosity draws random numbers per tested ray, which culling changes
    E = world.ego_pose(0.0)
    origin = E[:3, 3] + E[:3, 2] * cfg.mount_height
    dirs = cfg.directions() @ E[:3, :3].T
    a = cast(origin, dirs, prims, cfg.max_range, np.random.default_rng(0), world.terrain)
    b = cast(origin, dirs, prims, cfg.max_range, np.random.default_rng(0), world.terrain, cull=False)
    assert np.array_equal(a[1], b[1]) and np.allclose(a[0], b[0], equal_nan=True)


def test_ground_hits_lie_on_the_height_field():
    world, cfg = build_world(4, 1)
    E = world.ego_pose(0.0)
    origin = E[:3, 3] + E[:3, 2] * cfg.mount_height
    dirs = cfg.directions() @ E[:3, :3].T
    t = ground_hit(origin, dirs, world.terrain, cfg.max_range)
    ok = np.isfinite(t)
    p = origin + t[ok, None] * dirs[ok]
    assert ok.sum() > 10000
    err = np.abs(p[:, 2] - world.terrain(p[:, 0], p[:, 1]))
    # The kerb is a 6 cm wide ramp: a handful of rays end within its bracket; elsewhere it is exact.
    assert np.median(err) < 1e-6 and np.mean(err < 1e-3) > 0.99 and err.max() < 0.16


def test_rendered_ground_points_follow_the_terrain_with_kerbs():
    world, cfg = build_world(5, 1, noise=False)
    from flowkit.sim.sequence import render
    f = render(world, cfg, 1, 5)[0]
    pw = f.xyz.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3]
    g = f.is_ground
    assert np.percentile(np.abs(pw[g, 2] - world.terrain(pw[g, 0], pw[g, 1])), 99) < 1e-3
    # Both the road and the raised sidewalks are seen, and all of it is background.
    side = np.abs(pw[g, 1]) > 11.0
    road = np.abs(pw[g, 1]) < 9.5
    assert side.sum() > 100 and road.sum() > 1000
    assert not (f.classes[g] >= 0).any()
    # The kerb: 15 cm up from the road edge to the sidewalk.
    x = np.linspace(-50, 50, 11)
    x = x[np.abs(x - world.terrain.cross_x) > 12]
    step = world.terrain(x, np.full_like(x, -10.6)) - world.terrain(x, np.full_like(x, -10.2))
    assert np.allclose(step, 0.15, atol=0.01)


def test_sensor_presets_and_validation():
    assert make_sensor("vlp32").n_rays == 32 * 1800
    assert make_sensor("vlp32").elevations == VLP32C_ELEVATIONS
    assert make_sensor("vlp32", beams=64).elevations is None  # a new beam count: even spacing
    assert make_sensor("vls128").n_rays == 128 * 1800
    el = np.degrees(np.arcsin(make_sensor("hdl64").directions()[:, 2]))
    assert abs(el.min() + 24.8) < 1e-6 and abs(el.max() - 2.0) < 1e-6
    cam = make_sensor("depth_camera", width=40, height=30)
    assert cam.directions().shape == (1200, 3)
    for bad in ({"dropout": 1.5}, {"fov": (10, -10)}, {"range_noise": -1}, {"beams": 0}, {"min_range": 500.0}):
        with pytest.raises(ValueError):
            make_sensor("vlp16", **bad)
    with pytest.raises(ValueError, match="unknown sensor preset"):
        make_sensor("hdl32e")


def test_range_noise_has_the_configured_sigma():
    f0 = make_sequence(6, frames=1, sensor="vlp16", noise=False)[0]
    f1 = make_sequence(6, frames=1, sensor="vlp16", range_noise=0.03, dropout=0.0)[0]
    # Same rays and same scene: the noisy sweep differs only along each ray.
    assert len(f0.points) == len(f1.points)
    sensor = np.array([0, 0, make_sensor("vlp16").mount_height])
    dr = np.linalg.norm(f1.xyz - sensor, axis=1) - np.linalg.norm(f0.xyz - sensor, axis=1)
    assert 0.027 < dr.std() < 0.033
    f2 = make_sequence(6, frames=1, sensor="vlp16", range_noise=0.0, dropout=0.3)[0]
    assert 0.65 < len(f2.points) / len(f0.points) < 0.75


def test_speeds_match_the_world_description():
    frames = make_sequence(9, frames=3, sensor="vlp16", pedestrians=40, cyclists=10)
    ped, cyc = CLASS_NAMES.index("PEDESTRIAN"), CLASS_NAMES.index("BICYCLIST")
    f = frames[0]
    for c, lo, hi in ((ped, 0.5, 2.0), (cyc, 3.0 * 0.95, 7.0 * 1.05)):
        speeds = [np.linalg.norm(f.flow_compensated[f.instance == i], axis=1).mean() * 10.0
                  for i in np.unique(f.instance[f.classes == c])]
        moving = [s for s in speeds if s > 0.0]
        assert len(moving) >= 3
        assert min(moving) >= lo - 0.05 and max(moving) <= hi + 0.05, (CLASS_NAMES[c], moving)


def test_depth_camera_noise_grows_with_depth_squared():
    clean = make_sequence(3, frames=1, scene="tabletop", noise=False)[0]
    noisy = make_sequence(3, frames=1, scene="tabletop", range_noise=0.002, dropout=0.0)[0]
    assert len(clean.points) == len(noisy.points)
    cam = make_sensor("depth_camera")
    eye = np.array([0, 0, cam.mount_height])
    r = np.linalg.norm(clean.xyz - eye, axis=1)
    dr = np.linalg.norm(noisy.xyz - eye, axis=1) - r
    z = dr / (0.002 * r * r)  # standardized by the model's sigma
    assert 0.9 < z.std() < 1.1
    near, far = r < np.percentile(r, 20), r > np.percentile(r, 80)
    assert dr[far].std() > 2 * dr[near].std()
