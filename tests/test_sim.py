"""Ground-truth correctness, label consistency and determinism of the synthetic world."""
from __future__ import annotations

import numpy as np
import pytest

from flowkit.data.frame import Frame, ego_motion
from flowkit.runtime.geometry import rigid_flow, transform
from flowkit.sim import CLASS_NAMES, make_sequence, make_split, split_seeds
from flowkit.sim.sequence import build_world, render

pytestmark = pytest.mark.runtime

MOVING = 0.05  # m per frame (0.5 m/s at 10 Hz), the AV2 dynamic threshold


@pytest.fixture(scope="module")
def clean():
    """Four noise-free VLP-32 sweeps with the world that made them."""
    world, cfg = build_world(3, 4, noise=False)
    return world, cfg, render(world, cfg, 4, 3)


@pytest.fixture(scope="module")
def noisy():
    return make_sequence(5, frames=4)


def test_class_names_match_real_labels(real_pair_a):
    assert CLASS_NAMES == tuple(str(c) for c in real_pair_a["category_names"])


def test_class_names_are_the_av2_alphabetical_list():
    assert len(CLASS_NAMES) == 30 and list(CLASS_NAMES) == sorted(CLASS_NAMES)


def test_frames_have_the_documented_fields(noisy):
    for f in noisy:
        n = len(f.points)
        assert 20_000 < n < 60_000
        assert f.points.dtype == np.float32 and f.points.shape[1] == 4
        assert f.pose.shape == (4, 4) and f.pose.dtype == np.float64
        assert f.classes.shape == (n,) and f.classes.dtype == np.int16
        assert f.instance.shape == (n,) and f.instance.dtype == np.int32
        assert f.is_ground.dtype == bool and 0.2 < f.is_ground.mean() < 0.8
        assert f.flow.shape == (n, 3) and f.flow.dtype == np.float32
        assert f.flow_compensated.shape == (n, 3) and f.flow_compensated.dtype == np.float32
        assert f.boxes.shape[1] == 9 and len(f.boxes) > 5
        assert f.class_names == CLASS_NAMES
        assert np.isfinite(f.points).all() and np.isfinite(f.flow).all()
        assert (f.points[:, 3] >= 0).all() and (f.points[:, 3] <= 255).all()
    assert np.allclose(np.diff([f.timestamp for f in noisy]), 0.1)


def test_flow_is_ego_flow_plus_rotated_object_motion(noisy):
    for f, g in zip(noisy, noisy[1:]):
        T = ego_motion(f, g)
        expected = rigid_flow(T, f.xyz.astype(np.float64)) + f.flow_compensated @ T[:3, :3].T
        assert np.abs(expected - f.flow).max() < 1e-4
        assert not np.allclose(T, np.eye(4))  # the ego really moves


def _surface_errors(world, cfg, frames, moving_threshold):
    """Per moving instance: largest distance of points + flow to its true surface at t+1."""
    worst = []
    for k in range(len(frames) - 1):
        f, g = frames[k], frames[k + 1]
        poses = world.actor_poses((k + 1) / cfg.rate_hz)
        moving = np.linalg.norm(f.flow_compensated, axis=1) > moving_threshold
        world_next = transform(g.pose, (f.xyz + f.flow).astype(np.float64))
        for tid in np.unique(f.instance[moving]):
            sel = moving & (f.instance == tid)
            worst.append(world.actor_surface_distance(tid - 1, poses[tid - 1], world_next[sel]).max())
    return np.array(worst)


def test_moving_points_land_on_the_true_surface_without_noise(clean):
    worst = _surface_errors(*clean, MOVING)
    assert len(worst) > 20 and worst.max() < 1e-3


def test_tabletop_scene_has_exact_flow_too():
    world, cfg = build_world(1, 3, scene="tabletop", noise=False)
    frames = render(world, cfg, 3, 1)
    assert cfg.kind == "depth_camera" and frames[0].class_names == ("OBJECT",)
    worst = _surface_errors(world, cfg, frames, 0.002)  # 3 cm/s at 15 Hz
    assert len(worst) >= 3 and worst.max() < 1e-4
    f, g = frames[0], frames[1]
    T = ego_motion(f, g)
    assert np.abs(rigid_flow(T, f.xyz.astype(np.float64)) + f.flow_compensated @ T[:3, :3].T - f.flow).max() < 1e-5
    assert np.linalg.norm(f.xyz - [0, 0, cfg.mount_height], axis=1).max() <= cfg.max_range
    with pytest.raises(TypeError, match="unknown world option.*pedestrians"):
        make_sequence(1, frames=1, scene="tabletop", pedestrians=3)


def test_moving_points_land_on_the_objects_next_points_with_noise(noisy):
    medians = []
    for f, g in zip(noisy, noisy[1:]):
        moving = np.linalg.norm(f.flow_compensated, axis=1) > MOVING
        q = f.xyz + f.flow
        for tid in np.unique(f.instance[moving]):
            src = q[moving & (f.instance == tid)]
            dst = g.xyz[g.instance == tid]
            if len(src) < 10 or len(dst) < 10:
                continue
            d = np.sqrt(((src[:, None, :] - dst[None, :, :]) ** 2).sum(-1)).min(axis=1)
            medians.append(np.median(d))
    assert len(medians) > 10
    assert np.median(medians) < 0.15 and np.percentile(medians, 90) < 0.3


def test_static_points_have_zero_object_motion(noisy):
    for f in noisy:
        static = f.instance == 0
        assert np.abs(f.flow_compensated[static]).max() == 0.0
        assert (f.classes[static] == -1).all() and (f.classes[~static] >= 0).all()
        assert not f.is_ground[~static].any()


def test_parked_cars_are_labelled_and_still(noisy):
    f = noisy[0]
    car = CLASS_NAMES.index("REGULAR_VEHICLE")
    speeds = {}
    for tid in np.unique(f.instance[f.classes == car]):
        speeds[tid] = np.linalg.norm(f.flow_compensated[f.instance == tid], axis=1).max()
    assert any(v == 0.0 for v in speeds.values()) and any(v > MOVING for v in speeds.values())


def test_instances_have_one_class_and_sit_in_their_box(noisy):
    seen = {}
    for f in noisy:
        box_of = {int(b[8]): b for b in f.boxes}
        assert set(np.unique(f.instance[f.instance > 0])) == set(box_of)
        for tid in box_of:
            sel = f.instance == tid
            cls = np.unique(f.classes[sel])
            assert len(cls) == 1 and cls[0] == int(box_of[tid][7])
            assert seen.setdefault(tid, cls[0]) == cls[0]  # the class never changes over time
            x, y, z, l, w, h, yaw = box_of[tid][:7]
            p = f.xyz[sel].astype(np.float64) - [x, y, z]
            c, s = np.cos(yaw), np.sin(yaw)
            local = np.column_stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1], p[:, 2]])
            # 10 cm covers range noise and the box being yaw-only while the ego pitches.
            assert (np.abs(local) <= np.array([l, w, h]) / 2 + 0.1).all(), tid


def test_vulnerable_road_users_are_seen_near_the_ego():
    frames = make_sequence(11, frames=3)
    ped, cyc = CLASS_NAMES.index("PEDESTRIAN"), CLASS_NAMES.index("BICYCLIST")
    near = [np.abs(f.xyz[:, :2]).max(axis=1) <= 35.0 for f in frames]
    assert sum(((f.classes == ped) & m).sum() for f, m in zip(frames, near)) > 100
    assert sum(((f.classes == cyc) & m).sum() for f, m in zip(frames, near)) > 50


def test_deterministic_by_seed():
    a = make_sequence(7, frames=2, sensor="vlp16")
    b = make_sequence(7, frames=2, sensor="vlp16")
    c = make_sequence(8, frames=2, sensor="vlp16")
    for x, y in zip(a, b):
        for name in ("points", "pose", "classes", "instance", "boxes", "is_ground", "flow", "flow_compensated"):
            assert np.array_equal(getattr(x, name), getattr(y, name)), name
    assert a[0].points.shape != c[0].points.shape or not np.array_equal(a[0].points, c[0].points)


def test_sensor_options_change_the_sweep():
    base = make_sequence(2, frames=1, sensor="vlp16")[0]
    more = make_sequence(2, frames=1, sensor="vlp16", beams=32)[0]
    short = make_sequence(2, frames=1, sensor="vlp16", max_range=30.0)[0]
    assert len(more.points) > 1.6 * len(base.points)
    # Range is measured from the sensor, mounted 1.8 m above the ego origin; + range noise.
    assert np.linalg.norm(short.xyz - [0, 0, 1.8], axis=1).max() <= 30.0 + 0.15
    with pytest.raises(TypeError, match="unknown world option"):
        make_sequence(2, frames=1, beems=3)
    with pytest.raises(ValueError, match="frames"):
        make_sequence(2, frames=0)


def test_split_seeds_are_disjoint_and_stable():
    sets = {s: set(split_seeds(s, 1000)) for s in ("train", "val", "test")}
    assert not (sets["train"] & sets["val"]) and not (sets["train"] & sets["test"]) and not (sets["val"] & sets["test"])
    assert split_seeds("val", 3) == split_seeds("val", 3)
    assert split_seeds("train", 2, start=5) == split_seeds("train", 7)[5:]
    with pytest.raises(ValueError, match="split"):
        split_seeds("dev", 3)
    seed, seq = next(make_split("test", 1, frames=1, sensor="vlp16"))
    assert seed == split_seeds("test", 1)[0] and isinstance(seq[0], Frame)


def test_frame_validates_its_fields():
    pts = np.zeros((5, 3), np.float32)
    with pytest.raises(ValueError, match="flow must have shape"):
        Frame(points=pts, pose=np.eye(4), flow=np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError, match="pose"):
        Frame(points=pts, pose=np.eye(3))
    with pytest.raises(ValueError, match="points"):
        Frame(points=np.zeros((5, 2)), pose=np.eye(4))
    with pytest.raises(ValueError, match="boxes"):
        Frame(points=pts, pose=np.eye(4), boxes=np.zeros((2, 7)))
    f = Frame(points=pts, pose=np.eye(4))
    assert not f.labelled and f.label_dict() == {}


def test_ego_motion_maps_static_world_points_between_frames(noisy):
    f, g = noisy[0], noisy[1]
    T = f.ego_motion_to(g)
    assert np.allclose(T, ego_motion(f, g))
    static = (f.instance == 0) & ~f.is_ground
    p_world = transform(f.pose, f.xyz[static].astype(np.float64))
    # A static point keeps its world position: T p = inv(pose_t1) pose_t p.
    assert np.allclose(transform(T, f.xyz[static].astype(np.float64)), transform(np.linalg.inv(g.pose), p_world), atol=1e-4)
    assert np.allclose(f.xyz[static] + f.flow[static], transform(T, f.xyz[static].astype(np.float64)), atol=1e-4)


def test_actors_enter_and_leave_the_view():
    frames = make_sequence(12, frames=20, sensor="vlp16")
    seen = [set(np.unique(f.instance[f.instance > 0])) for f in frames]
    assert seen[0] - seen[-1] and seen[-1] - seen[0]  # some leave, some arrive


def _overlap(P, size_p, Q, size_q) -> bool:
    """Footprint overlap of two actors at poses P and Q (the world's own separating-axis test)."""
    from flowkit.sim.street import _footprints_overlap

    yaw = lambda M: np.arctan2(M[1, 0], M[0, 0])  # noqa: E731
    return _footprints_overlap(P[:2, 3], yaw(P), size_p[:2], Q[:2, 3], yaw(Q), size_q[:2])


def test_road_users_never_move_through_each_other():
    road_users = {CLASS_NAMES.index(n) for n in ("REGULAR_VEHICLE", "TRUCK", "BOX_TRUCK", "BUS", "BICYCLIST", "PEDESTRIAN")}
    checked = 0
    for seed in range(8):
        world, cfg = build_world(seed, 50)
        idx = [i for i, a in enumerate(world.actors) if a.class_index in road_users]
        for t in np.arange(0.0, 5.01, 0.25):
            poses = world.actor_poses(t)
            for n, i in enumerate(idx):
                for j in idx[n + 1:]:
                    if np.hypot(*(poses[i][:2, 3] - poses[j][:2, 3])) > 15:
                        continue
                    checked += 1
                    assert not _overlap(poses[i], world.actors[i].size, poses[j], world.actors[j].size), (seed, t, i, j)
    assert checked > 500


def test_turning_ego_keeps_exact_ground_truth():
    world, cfg = build_world(21, 30, sensor="vlp16", ego_route="turn", ego_speed=8.0, noise=False)
    frames = render(world, cfg, 30, 21)
    yaw = [np.arctan2(f.pose[1, 0], f.pose[0, 0]) for f in frames]
    assert np.degrees(abs(yaw[-1] - yaw[0])) > 60  # a right turn, not a lane change
    for f, g in zip(frames, frames[1:]):
        T = ego_motion(f, g)
        assert np.abs(rigid_flow(T, f.xyz.astype(np.float64)) + f.flow_compensated @ T[:3, :3].T - f.flow).max() < 1e-4
    worst = _surface_errors(world, cfg, frames, MOVING)
    assert len(worst) > 20 and worst.max() < 1e-3


def test_nothing_moves_through_the_ego():
    from flowkit.sim.street import _footprints_overlap
    for seed in range(4):
        for route in ("straight", "turn"):
            world, _ = build_world(seed, 50, ego_route=route)
            for t in np.arange(0.0, 5.01, 0.1):
                exy, eyaw = world.ego.xy_yaw(t)
                for a in world.actors:
                    xy, yaw = a.motion.xy_yaw(t)
                    if np.hypot(*(xy - exy)) < 10:
                        assert not _footprints_overlap(exy, eyaw, (4.9, 2.0), xy, yaw, a.size[:2]), (seed, route, t)
    with pytest.raises(ValueError, match="ego_route"):
        make_sequence(0, frames=1, ego_route="left")


def test_shorter_sequences_are_prefixes_and_the_last_flow_is_real():
    short = make_sequence(13, frames=2, sensor="vlp16")
    longer = make_sequence(13, frames=4, sensor="vlp16")
    for a, b in zip(short, longer):
        for name in ("points", "pose", "instance", "boxes", "flow", "flow_compensated"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
    # The short sequence's last flow is the true motion into a frame it never returned.
    f, g = short[-1], longer[2]
    T = ego_motion(f, g)
    assert np.abs(rigid_flow(T, f.xyz.astype(np.float64)) + f.flow_compensated @ T[:3, :3].T - f.flow).max() < 1e-4
    assert (np.linalg.norm(f.flow_compensated, axis=1) > MOVING).sum() > 100
