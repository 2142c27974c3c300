"""The simulator's mesh world: shapes inside their boxes, exact flow labels on meshes and limbs,
glass, sensor effects, and a box world left as it was."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("trimesh")
pytest.importorskip("embreex")

from flowkit.sim import make_sequence  # noqa: E402
from flowkit.sim.classes import class_index  # noqa: E402
from flowkit.sim.mesh_cast import PosedMeshes, cast  # noqa: E402
from flowkit.sim.meshes import GLASS, VEHICLE_KINDS, cyclist_mesh, pedestrian_mesh, vehicle_mesh  # noqa: E402
from flowkit.sim.sensor import SensorConfig, make_sensor  # noqa: E402
from flowkit.sim.sequence import build_world  # noqa: E402

SIZES = {"sedan": (4.6, 1.85, 1.45), "suv": (4.8, 1.95, 1.75), "van": (5.2, 2.0, 2.1),
         "box_truck": (8.0, 2.4, 3.4), "truck": (7.5, 2.4, 3.2), "bus": (11.5, 2.55, 3.1)}


@pytest.mark.parametrize("kind", VEHICLE_KINDS)
def test_vehicle_fills_its_box_and_has_glass_and_wheels(kind):
    l, w, h = SIZES[kind]
    m = vehicle_mesh(np.random.default_rng(0), SIZES[kind], kind)
    lo, hi = m.vertices.min(axis=0), m.vertices.max(axis=0)
    assert np.all(lo >= [-l / 2 - 1e-6, -w / 2 - 1e-6, -1e-6]) and np.all(hi <= [l / 2 + 1e-6, w / 2 + 1e-6, h + 1e-6])
    assert hi[0] - lo[0] > 0.9 * l and hi[2] > 0.85 * h  # fills most of it (labels are a little loose)
    assert (m.face_material == GLASS).any()
    assert (m.vertices[:, 2] < 0.05).any()  # the tyres touch the ground


def test_vehicle_sides_are_curved_not_flat():
    # The box world's car side is one plane; a lofted body bulges: the body's half width at
    # mid height differs from that near the roof and near the sill.
    m = vehicle_mesh(np.random.default_rng(1), SIZES["sedan"], "sedan")
    mid = np.abs(m.vertices[:, 0]) < 0.3
    y, z = np.abs(m.vertices[mid, 1]), m.vertices[mid, 2]
    assert y[(z > 0.4) & (z < 0.9)].max() - y[z > 1.3].max() > 0.1


def test_limbs_swing_with_distance_walked():
    m = pedestrian_mesh(np.random.default_rng(0), (0.5, 0.6, 1.72))
    a, b = m.posed(0.0), m.posed(0.35)
    legs = np.isin(m.vert_part, [1, 2])
    torso = m.vert_part == 0
    assert np.abs(a[torso] - b[torso]).max() < 1e-9
    assert np.abs(a[legs] - b[legs]).max() > 0.1
    c = cyclist_mesh(np.random.default_rng(0), (1.8, 0.6, 1.85))
    assert np.abs(c.posed(0.0)[c.vert_part > 0] - c.posed(1.0)[c.vert_part > 0]).max() > 0.05


def _single(mesh, glass_return=None):
    g = np.where(mesh.face_material == GLASS, mesh.glass_return if glass_return is None else glass_return, 1.0)
    return PosedMeshes(mesh.vertices, mesh.faces, np.zeros(len(mesh.faces), np.int32), mesh.face_part,
                       mesh.face_material, mesh.face_reflect, g)


def test_glass_returns_sparsely_and_rays_go_on_behind_it():
    m = vehicle_mesh(np.random.default_rng(2), SIZES["van"], "van")
    scene = _single(m, glass_return=0.1)
    # A fan of rays at the van's window height, from 8 m to its side.
    az = np.linspace(-0.25, 0.25, 400)
    dirs = np.stack([np.sin(az), -np.cos(az), np.zeros_like(az)], 1)
    origin = np.array([0.0, 8.0, 1.6])
    t, face, _ = cast(scene, origin, dirs, np.random.default_rng(0))
    glass = face >= 0
    glass[glass] = m.face_material[face[glass]] == GLASS
    t_all, face_all, _ = cast(_single(m, glass_return=1.0), origin, dirs, np.random.default_rng(0))
    first_glass = face_all >= 0
    first_glass[first_glass] = m.face_material[face_all[first_glass]] == GLASS
    assert first_glass.sum() > 100
    share = glass[first_glass].mean()
    assert 0.02 < share < 0.35, share   # about 10 % at the near window, a few more behind it
    assert np.all(t[first_glass & ~glass] > t_all[first_glass & ~glass])  # the rest went on


def _mesh_world_frames(seed=4, **kw):
    return make_sequence(seed, frames=2, sensor="vlp32", style="mesh", noise=False, **kw)


def test_mesh_flow_labels_land_on_the_actor_at_the_next_time():
    import trimesh
    from scipy.spatial import cKDTree

    from flowkit.runtime.geometry import transform
    from flowkit.sim import mesh_cast

    world, cfg = build_world(4, 2, sensor="vlp32", style="mesh", noise=False)
    f0 = _mesh_world_frames()[0]
    dt = 1.0 / cfg.rate_hz
    checked = 0
    for track in np.unique(f0.instance[f0.instance > 0]):
        a = track - 1
        actor = world.actors[a]
        sel = f0.instance == track
        moving = np.linalg.norm(f0.flow_compensated[sel], axis=1) > 0.2
        if actor.mesh is None or moving.sum() < 30:
            continue
        P1 = actor.pose(dt, world.terrain)
        posed = mesh_cast.pose_meshes([actor], P1[None], dt, P1[:2, 3], 1.0)
        surface = trimesh.sample.sample_surface(trimesh.Trimesh(posed.vertices, posed.faces, process=False),
                                                200_000, seed=0)[0]
        tree = cKDTree(surface)
        # Frame 0's points + flow are in frame 1's ego coordinates; points alone are not there.
        q = transform(world.ego_pose(dt), f0.points[sel, :3] + f0.flow[sel])
        p = transform(world.ego_pose(0.0), f0.points[sel, :3])
        on, off = np.median(tree.query(q)[0]), np.median(tree.query(p)[0])
        assert on < 0.03 and off > 0.1, (track, on, off)
        checked += 1
        if checked >= 3:
            break
    assert checked >= 2


def test_parked_and_standing_actors_have_exactly_zero_motion():
    f0 = _mesh_world_frames()[0]
    world, _ = build_world(4, 2, sensor="vlp32", style="mesh", noise=False)
    still = [a.track_id for a in world.actors if a.mesh is not None and not hasattr(a.motion, "arc")]
    sel = np.isin(f0.instance, still)
    assert sel.sum() > 50
    assert np.all(f0.flow_compensated[sel] == 0.0)


def test_walkers_limbs_move_apart_from_their_torso():
    world, cfg = build_world(4, 2, sensor="vlp32", style="mesh", noise=False)
    f0 = _mesh_world_frames()[0]
    ped = class_index("PEDESTRIAN")
    spread = []
    for track in np.unique(f0.instance[(f0.classes == ped)]):
        sel = f0.instance == track
        if sel.sum() < 40 or np.linalg.norm(np.median(f0.flow_compensated[sel], axis=0)) < 0.05:
            continue
        spread.append(np.ptp(f0.flow_compensated[sel, 0]) + np.ptp(f0.flow_compensated[sel, 1]))
    assert spread, "no walking pedestrian close enough in this seed"
    assert max(spread) > 0.05  # not one rigid motion


def test_same_layout_in_both_styles_and_deterministic():
    boxes, _ = build_world(6, 2, sensor="vlp32")
    mesh, _ = build_world(6, 2, sensor="vlp32", style="mesh")
    assert len(boxes.actors) == len(mesh.actors)
    np.testing.assert_array_equal(boxes.actor_poses(0.3), mesh.actor_poses(0.3))
    a = make_sequence(6, frames=1, sensor="vlp16", style="mesh")[0]
    b = make_sequence(6, frames=1, sensor="vlp16", style="mesh")[0]
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.flow, b.flow)


def test_sensor_effects_change_the_sweep_and_are_validated():
    base = make_sequence(2, frames=1, sensor="vlp16", style="mesh", range_noise=0.0, dropout=0.0,
                         range_noise_per_m=0.0, grazing_dropout=0.0, dark_dropout=0.0, mixed_pixels=0.0)[0]
    lossy = make_sequence(2, frames=1, sensor="vlp16", style="mesh", range_noise=0.0, dropout=0.0,
                          range_noise_per_m=0.0, grazing_dropout=0.8, dark_dropout=0.8, mixed_pixels=0.0)[0]
    assert len(lossy.points) < 0.97 * len(base.points)
    mixed = make_sequence(2, frames=1, sensor="vlp16", style="mesh", range_noise=0.0, dropout=0.0,
                          range_noise_per_m=0.0, grazing_dropout=0.0, dark_dropout=0.0, mixed_pixels=1.0)[0]
    # The same rays return (a few blends land beyond the range limit); some end between two
    # surfaces, away from anything the clean sweep saw.
    from scipy.spatial import cKDTree

    assert abs(len(mixed.points) - len(base.points)) < 0.01 * len(base.points)
    d = cKDTree(base.points[:, :3]).query(mixed.points[:, :3])[0]
    assert (d > 0.1).mean() > 0.005, (d > 0.1).mean()
    for name in ("grazing_dropout", "dark_dropout", "mixed_pixels"):
        with pytest.raises(ValueError, match=name):
            SensorConfig(**{name: 1.5})
    for name in ("range_noise_per_m", "beam_bias", "beam_tilt"):
        with pytest.raises(ValueError, match=name):
            SensorConfig(**{name: -1.0})
    with pytest.raises(ValueError, match="style"):
        make_sequence(0, frames=1, style="lego")


def test_ouster_preset():
    cfg = make_sensor("os1_128")
    assert cfg.beams == 128 and cfg.n_rays == 128 * 1024


def test_road_texture_is_seen_but_does_not_shake_the_poses():
    boxes, _ = build_world(8, 2, sensor="vlp32")
    mesh, _ = build_world(8, 2, sensor="vlp32", style="mesh")
    np.testing.assert_array_equal(boxes.ego_pose(0.2), mesh.ego_pose(0.2))
    x, y = np.linspace(0, 20, 2000), np.full(2000, -3.0)
    texture = mesh.terrain(x, y) - boxes.terrain(x, y)
    assert 0.002 < texture.std() < 0.02
    np.testing.assert_array_equal(mesh.terrain.height(x, y), boxes.terrain(x, y))


def test_without_the_mesh_extra_the_error_names_it(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "embreex", None)  # as if not installed
    with pytest.raises(ImportError, match=r"flowkit\[mesh\]"):
        make_sequence(0, frames=1, sensor="vlp16", style="mesh")
