"""Static gate (flowkit.runtime.gate): motion the next cloud does not support becomes zero; real movers keep theirs."""
import numpy as np
import pytest

pytest.importorskip("scipy")

from scenes import box_faces, flat_wall, moved  # noqa: E402

from flowkit.runtime.gate import GateConfig, gate_config, static_gate  # noqa: E402

pytestmark = pytest.mark.runtime


def car(rng, n=1500):
    return box_faces(rng, n, 4.5, 1.8, 1.5, offset=[10, 3, 0])


def wall(rng, n=3000):
    return flat_wall(rng, n, -8.0)


def scene(rng, motion):
    """Frame t, frame t+1 (the car moved) and the car's rows."""
    xyz_t, xyz_t1, n_car = moved(rng, car, motion, wall)
    is_car = np.zeros(len(xyz_t), bool)
    is_car[:n_car] = True
    return xyz_t, xyz_t1, is_car


def test_phantom_motion_on_a_wall_is_removed_and_the_moving_car_keeps_its_motion():
    rng = np.random.default_rng(0)
    motion = np.array([1.0, 0.0, 0.0])
    xyz_t, xyz_t1, is_car = scene(rng, motion)
    net = np.zeros_like(xyz_t, dtype=np.float32)
    net[is_car] = 0.6 * motion               # a mover, under-predicted as networks do
    wall_rows = np.flatnonzero(~is_car)
    net[wall_rows] = [0.3, 0.0, 0.0]         # the wall "slides" along itself
    net[wall_rows[:500]] = [0.0, 0.2, 0.0]   # and part of it moves along the wall's normal
    out, gated = static_gate(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    assert gated >= 1
    np.testing.assert_array_equal(out[~is_car], 0.0)
    np.testing.assert_array_equal(out[is_car], net[is_car])
    assert out.dtype == np.float32


def test_identical_clouds_have_no_motion_left():
    rng = np.random.default_rng(1)
    xyz = np.vstack([car(rng), wall(rng)])
    net = rng.normal(0, 0.3, xyz.shape).astype(np.float32)
    out, _ = static_gate(xyz, xyz, net, np.ones(len(xyz), bool))
    slow = np.linalg.norm(net, axis=1) <= GateConfig().min_motion_m
    assert slow.sum() >= 5 and (~slow).sum() > 10
    np.testing.assert_array_equal(out, 0.0)  # slow rows are noise (zeroed), fast ones are not supported


def moving_car(seed):
    """A scene whose car moves 1 m along x, and a network that predicts exactly that motion on it."""
    rng = np.random.default_rng(seed)
    motion = np.array([1.0, 0.0, 0.0])
    xyz_t, xyz_t1, is_car = scene(rng, motion)
    net = np.zeros_like(xyz_t, dtype=np.float32)
    net[is_car] = motion
    return rng, xyz_t, xyz_t1, is_car, net


def test_slow_rows_are_set_to_zero_and_fast_supported_rows_kept():
    _, xyz_t, xyz_t1, is_car, net = moving_car(8)
    net[~is_car] = [0.03, 0.0, 0.02]  # the network's noise on the wall, below min_motion_m
    out, gated = static_gate(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    assert gated == 0
    np.testing.assert_array_equal(out[~is_car], 0.0)
    np.testing.assert_array_equal(out[is_car], net[is_car])
    # With a smaller min_motion_m the same rows are tested as a cluster, and refused.
    out, gated = static_gate(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool), GateConfig(min_motion_m=0.01))
    assert gated >= 1
    np.testing.assert_array_equal(out[~is_car], 0.0)


def test_rows_that_are_not_candidates_are_left_alone_and_nan_rows_are_ignored():
    rng = np.random.default_rng(2)
    xyz_t, xyz_t1, is_car = scene(rng, np.array([1.0, 0.0, 0.0]))
    net = np.full(xyz_t.shape, 0.3, np.float32)
    xyz_t[3] = np.nan
    net[4] = np.inf
    xyz_t1[5] = np.nan
    out, _ = static_gate(xyz_t, xyz_t1, net, np.zeros(len(xyz_t), bool))
    np.testing.assert_array_equal(out, net)
    out, _ = static_gate(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    assert np.isinf(out[4]).all()  # a non-finite row is never tested or joined to a cluster
    np.testing.assert_array_equal(out[3], net[3])


def test_nothing_to_match_against_leaves_the_flow_as_predicted():
    rng = np.random.default_rng(3)
    xyz_t, _, _ = scene(rng, np.zeros(3))
    net = np.full(xyz_t.shape, 0.3, np.float32)
    out, gated = static_gate(xyz_t, np.zeros((0, 3)), net, np.ones(len(xyz_t), bool))
    np.testing.assert_array_equal(out, net)
    assert gated == 0


def test_a_next_cloud_out_of_reach_supports_no_motion_and_far_points_do_not_change_the_answer():
    rng, xyz_t, xyz_t1, is_car, net = moving_car(4)
    candidates = np.ones(len(xyz_t), bool)
    # All of pc_t1 beyond the match radius of every test point: nothing is supported.
    out, gated = static_gate(xyz_t, xyz_t1 + [0.0, 0.0, 50.0], net, candidates)
    assert gated >= 1
    np.testing.assert_array_equal(out, 0.0)
    # Points of pc_t1 far from every test point change nothing (the gate only searches near them).
    far = rng.uniform(200, 300, (5000, 3))
    want, _ = static_gate(xyz_t, xyz_t1, net, candidates)
    got, _ = static_gate(xyz_t, np.vstack([xyz_t1, far]), net, candidates)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(want[is_car], net[is_car])


def test_the_result_does_not_depend_on_the_run_and_large_clusters_are_subsampled():
    rng = np.random.default_rng(4)
    xyz_t, xyz_t1, is_car = scene(rng, np.array([1.0, 0.0, 0.0]))
    net = np.where(is_car[:, None], 0.6, 0.2).astype(np.float32) * [1, 0, 0]
    a = static_gate(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    b = static_gate(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    np.testing.assert_array_equal(a[0], b[0])
    c = static_gate(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool), GateConfig(max_test_points=5000))
    np.testing.assert_array_equal(a[0], c[0])  # the same decision on every point of this scene


@pytest.mark.parametrize("kw", [{"min_motion_m": 0}, {"match_radius_m": float("nan")}, {"margin": 1.0},
                                {"margin": -0.1}, {"min_gain_m": -1}, {"max_test_points": 0},
                                {"cluster_radius_m": "1"}])
def test_bad_config_values_are_refused_by_name(kw):
    with pytest.raises(ValueError, match=f"GateConfig.{next(iter(kw))}"):
        GateConfig(**kw)


def test_gate_argument_is_checked():
    assert gate_config(False) is None and gate_config(None) is None
    assert gate_config(True) == GateConfig()
    assert gate_config(GateConfig(margin=0.2)).margin == 0.2
    with pytest.raises(TypeError, match="static_gate"):
        gate_config("yes")


def test_estimator_gate_is_on_by_default_and_can_be_turned_off(tmp_path):
    """With a network that moves everything, identical clouds come back static only with the gate."""
    pytest.importorskip("torch")
    from model_fixtures import export_tiny

    import flowkit

    path = tmp_path / "m.onnx"
    export_tiny(path, constant_flow=(0.5, 0.0, 0.0))
    rng = np.random.default_rng(5)
    pc = np.vstack([car(rng), wall(rng)]).astype(np.float32)
    on = flowkit.Estimator(path).predict_details(pc, pc)
    off = flowkit.Estimator(path, static_gate=False, refine=False).predict_details(pc, pc)
    assert off.predicted.sum() > 1000
    assert np.abs(off.object_flow[off.predicted]).max() > 0.4
    np.testing.assert_array_equal(on.object_flow, 0.0)
    assert on.gated_clusters >= 1 and off.gated_clusters == 0
    assert "gate" in on.timings_ms and "gate" not in off.timings_ms
    pc_nan = pc.copy()
    pc_nan[7] = np.nan
    flow = flowkit.Estimator(path).predict(pc_nan, pc)
    assert np.isnan(flow[7]).all() and np.isfinite(np.delete(flow, 7, axis=0)).all()
