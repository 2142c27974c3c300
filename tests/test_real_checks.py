"""flowkit.eval.real_checks: the label-free real-data figures mean what they say; the shipped default passes them."""
import numpy as np
import pytest

pytest.importorskip("scipy")

from flowkit.eval import real_checks as rc  # noqa: E402

pytestmark = pytest.mark.runtime


def yaw(deg, t):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = t
    return T


def static_pair(rng, T):
    """Frame t: walls around the sensor; frame t+1: the same walls seen after the ego motion T."""
    n = 4000
    world = np.concatenate([
        np.stack([rng.uniform(-30, 30, n), np.full(n, 10.0), rng.uniform(0, 3, n)], 1),
        np.stack([rng.uniform(-30, 30, n), np.full(n, -10.0), rng.uniform(0, 3, n)], 1)])
    pc_t = world
    pc_t1 = world @ T[:3, :3].T + T[:3, 3]
    return rc.RawPair("synthetic", "none", pc_t.astype(np.float32), pc_t1.astype(np.float32), T)


def test_ego_only_flow_is_no_phantom_motion_and_moved_rows_are_counted():
    rng = np.random.default_rng(0)
    T = yaw(2.0, [-0.8, 0.05, 0.0])
    pair = static_pair(rng, T)
    p = pair.pc_t.astype(np.float64)
    ego = p @ T[:3, :3].T + T[:3, 3] - p
    r = rc.phantom_check(ego, pair)
    assert r["moving_share"] == 0.0
    assert r["chamfer_m"] == pytest.approx(r["chamfer_ego_m"]) and r["chamfer_m"] < 1e-5
    flow = ego.copy()
    flow[::10] += [0.0, 0.0, 0.5]  # every tenth point "moves" 0.5 m up
    r = rc.phantom_check(flow, pair)
    assert r["moving_share"] == pytest.approx(0.1, abs=0.01)
    assert r["chamfer_m"] > r["chamfer_ego_m"] + 0.01  # the moved points left their surface


def test_bad_input_is_refused_by_name():
    rng = np.random.default_rng(1)
    pair = static_pair(rng, np.eye(4))
    with pytest.raises(ValueError, match="shape"):
        rc.phantom_check(np.zeros((3, 3)), pair)
    pair.ego_motion = None
    with pytest.raises(ValueError, match="ego motion"):
        rc.phantom_check(np.zeros(pair.pc_t[:, :3].shape), pair)


def test_raw_pairs_reads_clips_and_their_poses(tmp_path):
    assert rc.raw_pairs(tmp_path, tmp_path) == []
    rng = np.random.default_rng(2)
    poses = np.stack([np.eye(4), yaw(5.0, [1.0, 0.2, 0.0])])
    pts = [rng.normal(size=(50, 4)).astype(np.float32) for _ in range(2)]
    np.savez(tmp_path / "ouster_os1_128_3frames.npz", points_0=pts[0], points_1=pts[1], poses=poses,
             timestamps=np.array([0.0, 0.1]))
    np.savez(tmp_path / "kitti_hdl64_6frames.npz", points_0=pts[0], points_1=pts[1], timestamps=np.array([0.0, 0.1]))
    pairs = {p.name.split(":")[0]: p for p in rc.raw_pairs(tmp_path, tmp_path)}
    assert set(pairs) == {"ouster_os1_128_3frames", "kitti_hdl64_6frames"}
    o = pairs["ouster_os1_128_3frames"]
    # frame 1 <- frame 0 from world <- sensor poses
    np.testing.assert_allclose(o.ego_motion, np.linalg.inv(poses[1]) @ poses[0], atol=1e-12)
    assert pairs["kitti_hdl64_6frames"].ego_motion is None
    np.testing.assert_array_equal(o.pc_t, pts[0])
    assert rc.raw_pairs(tmp_path, tmp_path, frames=(1, 2)) == []  # no clip here has a frame 2
    assert [p.name for p in rc.raw_pairs(tmp_path, tmp_path, frames=(1, 0))] == ["kitti_hdl64_6frames:1-0",
                                                                             "ouster_os1_128_3frames:1-0"]


def test_shipped_default_has_little_phantom_motion_on_every_real_raw_pair():
    """The issue's bar: 3 % or less of the points move in real street sweeps (truly moving: a few %)."""
    import flowkit
    from flowkit.runtime.paths import CHECKOUT_MODEL

    pairs = rc.raw_pairs()
    if not pairs:
        pytest.skip("real data not found (FLOWKIT_REAL_DATA / FLOWKIT_REAL_CLIPS)")
    if CHECKOUT_MODEL is None or not CHECKOUT_MODEL.exists():
        pytest.skip("shipped model not found")
    est = flowkit.Estimator(CHECKOUT_MODEL, num_threads=2)
    for p in pairs:
        p = rc.with_ego_motion(p)
        share = rc.phantom_check(est.predict(p.pc_t, p.pc_t1, ego_motion=p.ego_motion), p)["moving_share"]
        assert share <= 0.03, (p.name, share)


def test_shipped_default_gives_real_vehicles_their_speed_on_pair_a():
    """Pair a's moving vehicles at 0.9-1.1x their true speed (the network alone gives about half)."""
    import flowkit
    from flowkit.eval.evaluation import DEFAULT_REAL_PAIR, evaluate, pairs_from_real
    from flowkit.runtime.paths import CHECKOUT_MODEL

    if not DEFAULT_REAL_PAIR.exists():
        pytest.skip("real pair a not found (FLOWKIT_REAL_DATA)")
    if CHECKOUT_MODEL is None or not CHECKOUT_MODEL.exists():
        pytest.skip("shipped model not found")
    pairs = list(pairs_from_real())
    est = flowkit.Estimator(CHECKOUT_MODEL, num_threads=2, remove_ground=False)  # its ground is already removed
    rows = {r["category"]: r for r in rc.speed_table(est.predict, pairs)}
    for name in ("REGULAR_VEHICLE", "LARGE_VEHICLE"):
        assert 0.9 <= rows[name]["speed_ratio"] <= 1.1 and rows[name]["cosine"] > 0.95, rows[name]
    net = flowkit.Estimator(CHECKOUT_MODEL, num_threads=2, remove_ground=False, refine=False)
    assert rc.speed_table(net.predict, pairs)[-1]["speed_ratio"] < 0.8  # what the refinement fixes
    assert evaluate(est.predict, pairs, name="default").bucketed.mean_dynamic_norm_epe <= 0.40
