"""Baselines: conventions, known-motion recovery, bad input."""
from __future__ import annotations

import numpy as np
import pytest

from flowkit.eval import baselines as B
from flowkit.eval import methods
from flowkit.runtime.geometry import rigid_flow, transform, yaw_transform


def _world(seed=0, n=3000):
    """Walls and boxes above a flat ground, plus one car-sized block that moves."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-30, 30, (n, 2)), rng.normal(0, 0.01, n)]
    walls = np.c_[rng.uniform(-30, 30, n // 2), np.full(n // 2, 12.0) + rng.normal(0, 0.02, n // 2),
                  rng.uniform(0.2, 4, n // 2)]
    walls2 = np.c_[np.full(n // 2, -15.0), rng.uniform(-10, 10, n // 2), rng.uniform(0.2, 3, n // 2)]
    # The block's back face (a plane across the motion), so a nearest neighbour is the moved face.
    car = np.c_[np.full(600, 5.0), rng.uniform(-1, 1, 600), rng.uniform(0.3, 1.6, 600)]
    return ground, np.r_[walls, walls2], car


def test_zero_flow_is_ego_motion_only():
    pc = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
    T = yaw_transform(0.1, 1.0, 0.5)
    np.testing.assert_array_equal(B.zero_flow(pc, pc), np.zeros((100, 3), np.float32))
    out = B.zero_flow(pc, pc, ego_motion=T)
    assert out.dtype == np.float32 and out.shape == (100, 3)
    np.testing.assert_allclose(out, rigid_flow(T, pc[:, :3].astype(np.float64)), atol=1e-5)


def test_nearest_neighbor_follows_a_moving_block_and_truncates():
    ground, static, car = _world()
    move = np.array([0.8, 0.0, 0.0])
    far = np.array([[0.0, -25.0, 1.0]])  # a lone point with no partner within 2 m
    pc_t = np.r_[ground, static, car, far]
    pc_t1 = np.r_[ground, static, car + move]
    T = yaw_transform(0.02, 1.2, 0.1)
    # Express the second cloud in the next ego frame; the flow must include the ego part.
    flow = B.nearest_neighbor_flow(pc_t, transform(T, pc_t1), ego_motion=T)
    ego = rigid_flow(T, pc_t)
    obj = flow - ego
    car_rows = slice(len(ground) + len(static), len(ground) + len(static) + len(car))
    # Face points match the displaced face (ego part removed, in the next frame's axes); walls themselves.
    assert np.median(np.linalg.norm(obj[car_rows] - T[:3, :3] @ move, axis=1)) < 0.15
    assert np.median(np.linalg.norm(obj[len(ground):car_rows.start], axis=1)) < 0.1
    np.testing.assert_allclose(obj[-1], 0, atol=1e-5)               # truncated at 2 m
    from flowkit.runtime.ground import ground_mask
    is_ground = ground_mask(pc_t)
    assert is_ground[: len(ground)].mean() > 0.9
    np.testing.assert_allclose(obj[is_ground], 0, atol=1e-5)         # ground: ego only


def test_icp_recovers_ego_motion_from_scratch():
    ground, static, _ = _world(1)
    pc_t = np.r_[ground, static]
    T = yaw_transform(0.03, 0.9, -0.2)
    flow = B.icp_flow(pc_t, transform(T, pc_t))
    err = np.linalg.norm(flow - rigid_flow(T, pc_t), axis=1)
    assert np.median(err) < 0.02, np.median(err)
    # Given the true ego motion, ICP only has to confirm it.
    flow = B.icp_flow(pc_t, transform(T, pc_t), ego_motion=T)
    assert np.median(np.linalg.norm(flow - rigid_flow(T, pc_t), axis=1)) < 0.01


def test_nan_rows_in_give_nan_rows_out_and_bad_input_is_named():
    ground, static, car = _world(2, 1000)
    pc = np.r_[ground, static, car]
    pc[5] = np.nan
    for key in ("zero", "nn", "icp"):
        out = methods.build(key)(pc, pc)
        assert np.isnan(out[5]).all() and np.isfinite(np.delete(out, 5, axis=0)).all()
    with pytest.raises(ValueError, match="pc_t1"):
        B.nearest_neighbor_flow(pc, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="ego_motion"):
        B.icp_flow(pc, pc, ego_motion=np.eye(3))
    with pytest.raises(TypeError, match="pc_t"):
        B.zero_flow(np.array([["a", "b", "c"]]), pc)
    # Empty clouds work: nothing to match, ego-only flow.
    assert B.nearest_neighbor_flow(np.zeros((0, 3)), pc).shape == (0, 3)
    np.testing.assert_array_equal(B.icp_flow(pc[10:20], np.zeros((0, 3))), 0)


def test_real_pair_nn_beats_zero_on_cars(real_pair_a):
    from flowkit.eval import metrics as M

    d = real_pair_a
    scores = {}
    for name in ("zero", "nn"):
        flow = methods.build(name)(d["pc0"], d["pc1"])
        m = M.BucketedEPE(list(d["category_names"]))
        m.update(d["pc0"], d["flow"], flow, d["classes"].astype(int), mask=d["flow_valid"])
        scores[name] = m.result().per_class["CAR"][1]
    assert scores["zero"] == 1.0
    assert scores["nn"] < 0.8  # nearest neighbour follows most of the car motion


def test_the_method_registry_builds_every_core_method_and_names_the_rest():
    ground, static, car = _world(3, 500)
    pc = np.r_[ground, static, car]
    for key in ("zero", "nn", "icp", "trackflow"):
        flow = methods.build(key, threads=1)(pc, pc)
        assert flow.shape == pc.shape and flow.dtype == np.float32, key
        assert methods.label(key) == methods.METHODS[key].label
    # On data without ground the ground filter is off: with it, ground rows get ego-only flow.
    shifted = pc + np.float32([0.3, 0, 0])
    with_filter = methods.build("nn")(pc, shifted)
    without = methods.build("nn", ground_removed=True)(pc, shifted)
    g = slice(0, len(ground))
    assert np.mean(np.all(with_filter[g] == 0, axis=1)) > 0.9
    assert np.mean(np.all(np.abs(without[g] - [0.3, 0, 0]) < 1e-3, axis=1)) > 0.9
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        methods.build("nope")
