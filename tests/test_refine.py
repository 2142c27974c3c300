"""Rigid refinement (flowkit.runtime.refine): recovers rigid motion the network under-predicts, leaves the rest."""
import numpy as np
import pytest

pytest.importorskip("scipy")

from scenes import box_faces, flat_wall, moved, ringed_person  # noqa: E402

from flowkit.runtime.refine import RefineConfig, _batched_kabsch, clusters, refine  # noqa: E402

pytestmark = pytest.mark.runtime


def kabsch(src, dst):
    """Reference single-group fit (SVD of the cross-covariance), independent of the batched one."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    r = vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
    return r, cd - r @ cs


def vehicle(rng, n=1500, length=10.0, width=2.5, height=3.0):
    return box_faces(rng, n, length, width, height)


def wall(rng, n=1500):
    return flat_wall(rng, n, 8.0)


def scene(rng, motion):
    """Frame t, frame t+1 (independent samples of the same surfaces) and the true flow of frame t."""
    xyz_t, xyz_t1, n_car = moved(rng, vehicle, motion, wall)
    true = np.zeros_like(xyz_t)
    true[:n_car] = motion
    return xyz_t, xyz_t1, true


def test_recovers_the_speed_of_an_under_predicted_vehicle_and_leaves_static_points():
    rng = np.random.default_rng(0)
    motion = np.array([1.0, 0.05, 0.0])
    xyz_t, xyz_t1, true = scene(rng, motion)
    net = (0.7 * true).astype(np.float32)  # the network's direction is right, its speed 30 % low
    out, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    car = np.linalg.norm(true, axis=1) > 0
    assert taken == 1
    err = np.linalg.norm(out[car] - motion, axis=1)
    assert np.median(err) < 0.03 and err.max() < 0.1  # fitted on 200 of 1500 independently sampled points
    assert np.linalg.norm(net[car] - motion, axis=1).min() > 0.29  # it really was wrong before
    np.testing.assert_array_equal(out[~car], net[~car])
    assert out.dtype == np.float32


def test_rows_that_are_not_candidates_or_too_slow_keep_the_network_flow():
    rng = np.random.default_rng(1)
    xyz_t, xyz_t1, true = scene(rng, np.array([1.0, 0.0, 0.0]))
    net = (0.7 * true).astype(np.float32)
    out, taken = refine(xyz_t, xyz_t1, net, np.zeros(len(xyz_t), bool))
    assert taken == 0
    np.testing.assert_array_equal(out, net)
    slow = (0.1 * true).astype(np.float32)  # 0.1 m/frame: below min_motion_m
    out, taken = refine(xyz_t, xyz_t1, slow, np.ones(len(xyz_t), bool))
    assert taken == 0
    np.testing.assert_array_equal(out, slow)


def test_a_fit_with_nothing_to_register_onto_is_refused():
    rng = np.random.default_rng(2)
    xyz_t, _, true = scene(rng, np.array([1.0, 0.0, 0.0]))
    far = wall(rng) + np.array([0.0, 30.0, 0.0])  # pc_t1 holds nothing near the vehicle
    out, taken = refine(xyz_t, far, 0.7 * true, np.ones(len(xyz_t), bool))
    assert taken == 0
    np.testing.assert_array_equal(out, (0.7 * true).astype(np.float32))


def test_neighbours_moving_at_different_speeds_are_fitted_apart():
    rng = np.random.default_rng(3)
    a_t = vehicle(rng, length=4.5, width=1.8, height=1.5)
    b_t = vehicle(rng, length=4.5, width=1.8, height=1.5) + np.array([0.0, 2.3, 0.0])  # 0.5 m beside a
    va, vb = np.array([1.2, 0.0, 0.0]), np.array([0.5, 0.0, 0.0])
    a_t1 = vehicle(rng, length=4.5, width=1.8, height=1.5) + va
    b_t1 = vehicle(rng, length=4.5, width=1.8, height=1.5) + np.array([0.0, 2.3, 0.0]) + vb
    xyz_t, xyz_t1 = np.vstack([a_t, b_t]), np.vstack([a_t1, b_t1])
    net = np.vstack([np.tile(0.8 * va, (len(a_t), 1)), np.tile(0.8 * vb, (len(b_t), 1))])
    label = clusters(xyz_t, 1.0, net, RefineConfig().max_flow_diff_m)
    assert len(set(label[: len(a_t)])) == 1 and len(set(label[len(a_t):])) == 1
    assert label[0] != label[-1]
    assert len(set(clusters(xyz_t, 1.0))) == 1  # by position alone they are one cluster
    out, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    assert taken == 2
    assert np.abs(out[: len(a_t)] - va).max() < 0.06
    assert np.abs(out[len(a_t):] - vb).max() < 0.06


def test_batched_kabsch_recovers_a_rotation_and_never_reflects():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(50, 3))
    c, s = np.cos(0.3), np.sin(0.3)
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    got_r, got_t, _ = _batched_kabsch(src, src @ r.T + [1, 2, 3], np.zeros(50, int), np.ones(50), 1)
    np.testing.assert_allclose(got_r[0], r, atol=1e-9)
    np.testing.assert_allclose(got_t[0], [1, 2, 3], atol=1e-9)
    flat = np.c_[rng.normal(size=(20, 2)), np.zeros(20)]  # planar points: a reflection would fit too
    mirrored = flat * [1, -1, 1]
    assert np.linalg.det(_batched_kabsch(flat, mirrored, np.zeros(20, int), np.ones(20), 1)[0][0]) > 0


def test_same_input_gives_the_same_output():
    rng = np.random.default_rng(5)
    xyz_t, xyz_t1, true = scene(rng, np.array([0.8, -0.2, 0.0]))
    a = refine(xyz_t, xyz_t1, 0.7 * true, np.ones(len(xyz_t), bool))
    b = refine(xyz_t, xyz_t1, 0.7 * true, np.ones(len(xyz_t), bool))
    np.testing.assert_array_equal(a[0], b[0])


def person(rng, n=400, centre=(0.0, 0.0)):
    """Points on a 0.5 m wide, 1.7 m tall upright cylinder."""
    a, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 1.7, n)
    return np.stack([centre[0] + 0.25 * np.cos(a), centre[1] + 0.25 * np.sin(a), z], axis=1)


def test_search_finds_a_small_mover_the_network_left_static():
    rng = np.random.default_rng(6)
    walk = np.array([0.12, 0.05, 0.0])
    ped_t, ped_t1 = person(rng, centre=(3.0, 4.0)), person(rng, centre=(3.0, 4.0)) + walk
    post_t, post_t1 = person(rng, centre=(-4.0, 2.0)), person(rng, centre=(-4.0, 2.0))  # static, same size
    xyz_t = np.vstack([ped_t, post_t, wall(rng)])
    xyz_t1 = np.vstack([ped_t1, post_t1, wall(rng)])
    net = np.zeros_like(xyz_t, dtype=np.float32)  # the network sees nothing move
    out, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    assert taken == 1
    ped = np.arange(len(ped_t))
    assert np.median(np.linalg.norm(out[ped] - walk, axis=1)) < 0.03
    np.testing.assert_array_equal(out[len(ped_t):], 0.0)  # the post and the wall stay put
    off, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool), RefineConfig(search=False))
    assert taken == 0
    np.testing.assert_array_equal(off, net)
    # Rows that are not candidates (the network did not see them) are never searched.
    out, taken = refine(xyz_t, xyz_t1, net, np.zeros(len(xyz_t), bool))
    assert taken == 0
    np.testing.assert_array_equal(out, net)


def test_search_fits_a_small_mover_the_network_moves_too_slowly():
    """A walker the network moves at half its speed, below the movers' min_motion_m: the movers'
    fit leaves it alone, and the search (``search_below_m``) fits it; below that it keeps the
    network's motion."""
    rng = np.random.default_rng(7)
    walk = np.array([0.14, 0.06, 0.0])
    ped_t, ped_t1 = person(rng, centre=(3.0, 4.0)), person(rng, centre=(3.0, 4.0)) + walk
    xyz_t, xyz_t1 = np.vstack([ped_t, wall(rng)]), np.vstack([ped_t1, wall(rng)])
    net = np.zeros_like(xyz_t, dtype=np.float32)
    ped = np.arange(len(ped_t))
    net[ped] = 0.5 * walk  # 0.076 m: above STATIC_M, below min_motion_m
    out, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    assert taken == 1
    assert np.median(np.linalg.norm(out[ped] - walk, axis=1)) < 0.03
    np.testing.assert_array_equal(out[len(ped_t):], 0.0)
    # Searching the rows at rest only (the earlier rule) keeps the under-predicted motion.
    rest_only, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool), RefineConfig(search_below_m=0.05))
    assert taken == 0
    np.testing.assert_array_equal(rest_only, net)


def walker(rng, leg_angle, n=500, centre=(0.0, 0.0)):
    """A torso (0.9-1.7 m) over two legs that swing about the hip by +-``leg_angle`` rad."""
    body = person(rng, n, centre)
    body = body[body[:, 2] > 0.9]
    legs = []
    for side, a in ((-1, leg_angle), (1, -leg_angle)):
        s = rng.uniform(0, 0.9, n // 4)  # distance down the leg from the hip
        leg = np.stack([s * np.sin(a), np.full_like(s, side * 0.1), 0.9 - s * np.cos(a)], axis=1)
        legs.append(leg + rng.normal(0, 0.03, leg.shape) + [centre[0], centre[1], 0.0])
    return np.vstack([body] + legs)


def test_search_fits_a_walker_whose_legs_swing():
    rng = np.random.default_rng(11)
    walk = np.array([0.13, 0.0, 0.0])
    ped_t, ped_t1 = walker(rng, -0.35, centre=(3.0, 4.0)), walker(rng, 0.35, centre=(3.0, 4.0)) + walk
    xyz_t, xyz_t1 = np.vstack([ped_t, wall(rng)]), np.vstack([ped_t1, wall(rng)])
    net = np.zeros_like(xyz_t, dtype=np.float32)
    out, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    assert taken == 1
    torso = np.flatnonzero(ped_t[:, 2] > 0.95)
    assert np.median(np.linalg.norm(out[torso] - walk, axis=1)) < 0.04
    np.testing.assert_array_equal(out[len(ped_t):], 0.0)
    # A rigid fit turns the walker to follow its legs: refused past max_rotation_deg, or off course.
    rigid, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool), RefineConfig(search_rotation=True))
    assert taken == 0 or np.median(np.linalg.norm(rigid[torso] - walk, axis=1)) > np.median(
        np.linalg.norm(out[torso] - walk, axis=1))


def test_search_fits_move_a_cluster_horizontally_only_by_default():
    """A walker seen on four scan rings whose heights on it drop by 5 cm between the sweeps (its
    range changed): a free fit follows the rings down, the default fit moves it horizontally."""
    rng = np.random.default_rng(16)
    walk = np.array([0.12, 0.0, 0.0])
    rings = np.array([0.3, 0.75, 1.2, 1.65])

    def near_half(centre, heights):  # the half of the person that faces a sensor at -x
        p = ringed_person(rng, centre, rings=heights, per_ring=25)
        return p[p[:, 0] - centre[0] < 0.05]

    ped_t, ped_t1 = near_half((3.0, 4.0), rings), near_half((3.12, 4.0), rings - 0.05)
    xyz_t, xyz_t1 = np.vstack([ped_t, wall(rng)]), np.vstack([ped_t1, wall(rng)])
    net = np.zeros_like(xyz_t, dtype=np.float32)
    ped = np.arange(len(ped_t))
    out, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    assert taken == 1
    np.testing.assert_array_equal(out[ped, 2], 0.0)
    assert np.linalg.norm(np.median(out[ped], axis=0) - walk) < 0.02
    free, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool), RefineConfig(search_vertical=True))
    assert taken == 1 and np.median(free[ped, 2]) < -0.03


def test_batched_kabsch_without_vertical_motion_keeps_each_centroid_height():
    rng = np.random.default_rng(17)
    src = rng.normal(size=(60, 3))
    group = np.repeat([0, 1], 30)
    c, s_ = np.cos(0.2), np.sin(0.2)
    tilt = np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])  # a turn about x moves the centroid in z
    dst = src @ tilt.T + [0.3, 0.1, 0.5]
    for rotate in (True, False):
        r, t, _ = _batched_kabsch(src, dst, group, np.ones(60), 2, rotate=rotate, vertical=False)
        for k in range(2):
            cs = src[group == k].mean(axis=0)
            assert abs((r[k] @ cs + t[k])[2] - cs[2]) < 1e-12
        full = _batched_kabsch(src, dst, group, np.ones(60), 2, rotate=rotate)
        np.testing.assert_allclose(t[:, :2], full[1][:, :2], atol=1e-12)  # the horizontal part is the free fit's
        np.testing.assert_allclose(r, full[0], atol=1e-12)


def test_search_refuses_a_slide_along_a_line():
    """A rail sampled afresh matches itself shifted along its length: that motion is not observable."""
    rng = np.random.default_rng(8)

    def rail(n=300):  # a 2 m rail at 0.8 m, a few centimetres thick, with gaps between samples
        x = np.sort(rng.choice(np.arange(0.0, 2.0, 0.1), n)) + rng.normal(0, 0.004, n)
        return np.stack([x + 3.0, 4.0 + rng.normal(0, 0.01, n), 0.8 + rng.normal(0, 0.01, n)], axis=1)

    xyz_t, xyz_t1 = np.vstack([rail(), wall(rng)]), np.vstack([rail() + [0.05, 0, 0], wall(rng)])
    out, taken = refine(xyz_t, xyz_t1, np.zeros_like(xyz_t), np.ones(len(xyz_t), bool))
    assert taken == 0
    np.testing.assert_array_equal(out, 0.0)


def test_search_refuses_a_small_cluster_with_nothing_to_register_onto():
    rng = np.random.default_rng(7)
    xyz_t = np.vstack([person(rng), wall(rng)])
    xyz_t1 = wall(rng)  # the person left the view: no fit may invent a motion for it
    out, taken = refine(xyz_t, xyz_t1, np.zeros_like(xyz_t), np.ones(len(xyz_t), bool))
    assert taken == 0
    np.testing.assert_array_equal(out, 0.0)


@pytest.mark.parametrize("kw", [dict(min_motion_m=0), dict(cluster_radius_m=float("nan")), dict(trim=0),
                                dict(trim=1.5), dict(min_points=0), dict(iterations=2.5), dict(max_rotation_deg=-1),
                                dict(start_scales=()), dict(start_scales=(1.0, -1.0)), dict(start_scales=1.0),
                                dict(start_margin=1.0), dict(start_margin=-0.1), dict(search=1), dict(search_vertical=1),
                                dict(search_radius_m=0), dict(search_min_points=0), dict(search_ratio=0),
                                dict(search_ratio=1.5), dict(search_min_gain_m=-0.01), dict(search_max_motion_m=np.inf),
                                dict(search_min_cost_spacing=-1), dict(search_rotation=0), dict(search_runs=0),
                                dict(search_runs=10), dict(search_runs=2.0), dict(search_below_m=0),
                                dict(search_below_m=float("nan")), dict(search_below_m=np.inf),
                                dict(search_below_m=0.7), dict(search_offset_ratio=0),
                                dict(search_offset_ratio=float("nan")), dict(search_offset_ratio="1"),
                                dict(start_cost_ratio=0.5), dict(start_cost_ratio=float("nan")),
                                dict(start_cost_ratio="2")])
def test_bad_config_values_are_refused_by_name(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        RefineConfig(**kw)


# -- through the runtime -------------------------------------------------------------------------------------
SHIPPED = __import__("pathlib").Path(__file__).resolve().parents[1] / "models" / "zeroflow.onnx"


@pytest.fixture(scope="module")
def sim_pair():
    from flowkit.eval.evaluation import pairs_from_sim

    return next(iter(pairs_from_sim("test", 1, frames=2)))


@pytest.fixture(scope="module")
def shipped():
    if not SHIPPED.exists():
        pytest.skip(f"shipped model not found at {SHIPPED}")
    import flowkit

    return flowkit.Estimator(SHIPPED, num_threads=1, refine=False), flowkit.Estimator(SHIPPED, num_threads=1)


def test_estimator_refine_is_closer_to_the_truth_on_moving_vehicles(shipped, sim_pair):
    from flowkit.eval.evaluation import compensate

    plain, refined = shipped
    args = (sim_pair.pc_t, sim_pair.pc_t1)
    a = plain.predict_details(*args, ego_motion=sim_pair.ego_motion)
    b = refined.predict_details(*args, ego_motion=sim_pair.ego_motion)
    true = sim_pair.compensated_gt()
    names = np.array(sim_pair.class_names + ("BACKGROUND",))[sim_pair.classes]
    vehicles = np.isin(names, ["REGULAR_VEHICLE", "BUS", "TRUCK", "BOX_TRUCK"]) & (np.linalg.norm(true, axis=1) > 0.2)
    assert vehicles.sum() > 500
    err = [np.linalg.norm(compensate(p.flow, sim_pair.pc_t, sim_pair.ego_motion)[vehicles] - true[vehicles], axis=1).mean()
           for p in (a, b)]
    assert err[1] < 0.8 * err[0], err
    assert b.refined_clusters >= 1 and a.refined_clusters == 0
    assert "refine" in b.timings_ms and "refine" not in a.timings_ms
    # Only rows the network saw change (its movers, and the small slow or static clusters the search
    # fits); the ego part is untouched.
    changed = np.any(a.flow != b.flow, axis=1)
    assert changed.any() and not changed[~b.predicted].any()
    np.testing.assert_array_equal(a.ego_flow, b.ego_flow)
    # With only the rows at rest searched, the rows between the two thresholds keep their motion.
    import flowkit
    from flowkit.runtime.refine import STATIC_M

    rest_only = flowkit.Estimator(SHIPPED, num_threads=1, refine=RefineConfig(search_below_m=STATIC_M))
    c = rest_only.predict_details(*args, ego_motion=sim_pair.ego_motion)
    changed = np.any(a.flow != c.flow, axis=1)
    speed = np.linalg.norm(a.object_flow[changed], axis=1)
    assert ((speed > RefineConfig().min_motion_m) | (speed <= STATIC_M)).all()


def test_estimator_refine_keeps_nan_rows_nan_and_leaves_the_inputs_alone(shipped, sim_pair):
    _, refined = shipped
    pc_t, pc_t1 = sim_pair.pc_t.copy(), sim_pair.pc_t1.copy()
    pc_t[5] = np.nan
    pc_t1[7] = np.inf  # a bad row in pc_t1 must not reach the nearest-neighbour search
    before = pc_t.copy(), pc_t1.copy()
    flow = refined.predict(pc_t, pc_t1, ego_motion=sim_pair.ego_motion)
    assert np.isnan(flow[5]).all() and np.isfinite(np.delete(flow, 5, axis=0)).all()
    np.testing.assert_array_equal(pc_t, before[0])
    np.testing.assert_array_equal(pc_t1, before[1])


def test_estimator_refine_argument_is_checked():
    import flowkit

    if not SHIPPED.exists():
        pytest.skip(f"shipped model not found at {SHIPPED}")
    with pytest.raises(TypeError, match="refine"):
        flowkit.Estimator(SHIPPED, refine="yes")
    est = flowkit.Estimator(SHIPPED, refine=RefineConfig(min_points=50))
    assert est.refine.min_points == 50
    assert flowkit.Estimator(SHIPPED).refine == RefineConfig()  # on by default
    assert flowkit.Estimator(SHIPPED, refine=False).refine is None
    with pytest.raises(TypeError, match="remove_ground"):
        flowkit.Estimator(SHIPPED, remove_ground="false")
    with pytest.raises(ValueError, match="num_threads"):
        flowkit.Estimator(SHIPPED, num_threads=True)
    with pytest.raises(ValueError, match="num_threads"):
        flowkit.Estimator(SHIPPED, num_threads=10**6)
    with pytest.raises(TypeError, match="path"):
        flowkit.Estimator(3)
    assert flowkit.Estimator(None).path == flowkit.Estimator().path  # None: the default model


def test_stream_with_refine_matches_predict_with_refine(sim_pair):
    """Estimator.stream() carries refine over; on a common-frame pair it equals predict."""
    import flowkit
    from flowkit.runtime.geometry import transform

    if not all(p.exists() for p in (SHIPPED, SHIPPED.with_name("zeroflow.encoder.onnx"))):
        pytest.skip("shipped model or its streaming pair not found")
    est = flowkit.Estimator(SHIPPED, num_threads=1, refine=True)
    pc_t = transform(sim_pair.ego_motion, sim_pair.pc_t[:, :3].astype(np.float64)).astype(np.float32)
    want = est.predict_details(pc_t, sim_pair.pc_t1)
    stream = est.stream()
    assert stream.refine == est.refine
    stream.push(pc_t)
    got = stream.push_details(sim_pair.pc_t1)
    assert got.refined_clusters == want.refined_clusters >= 1
    assert "refine" in got.timings_ms
    np.testing.assert_allclose(got.flow, want.flow, atol=1e-4)


def test_two_threads_give_the_flow_of_one_with_refined_clusters(sim_pair, monkeypatch):
    """On two threads the steps' tree is built while the network (or the stream's decoder) runs;
    the flow, with clusters refined and searched, is the one-thread flow, and the steps get that
    tree rather than building their own."""
    import flowkit
    import flowkit.runtime.estimator as estimator_module
    import flowkit.runtime.stream as stream_module
    from flowkit.runtime.geometry import transform
    from flowkit.runtime.steps import after_network

    if not all(p.exists() for p in (SHIPPED, SHIPPED.with_name("zeroflow.encoder.onnx"))):
        pytest.skip("shipped model or its streaming pair not found")
    trees = []

    def spy(*args, tree=None, **kwargs):
        trees.append(tree)
        return after_network(*args, tree=tree, **kwargs)

    monkeypatch.setattr(estimator_module, "after_network", spy)
    monkeypatch.setattr(stream_module, "after_network", spy)
    one, two = flowkit.Estimator(SHIPPED, num_threads=1), flowkit.Estimator(SHIPPED, num_threads=2)
    two._parallel = True  # the overlap even on a one-core machine
    args = (sim_pair.pc_t, sim_pair.pc_t1)
    want = one.predict_details(*args, ego_motion=sim_pair.ego_motion)
    got = two.predict_details(*args, ego_motion=sim_pair.ego_motion)
    assert trees[0] is None and trees[1] is not None
    assert got.refined_clusters == want.refined_clusters >= 1
    np.testing.assert_array_equal(got.flow, want.flow)
    pc_t = transform(sim_pair.ego_motion, sim_pair.pc_t[:, :3].astype(np.float64)).astype(np.float32)
    flows = []
    for est in (one, two):
        stream = est.stream()
        stream._parallel = est._parallel
        stream.push(pc_t)
        flows.append(stream.push_details(sim_pair.pc_t1))
    assert trees[2] is None and trees[3] is not None
    assert flows[1].refined_clusters == flows[0].refined_clusters >= 1
    np.testing.assert_array_equal(flows[1].flow, flows[0].flow)


def test_a_vehicle_predicted_at_half_its_speed_is_recovered():
    rng = np.random.default_rng(6)
    motion = np.array([1.2, 0.0, 0.0])
    xyz_t, xyz_t1, true = scene(rng, motion)
    net = (0.5 * true).astype(np.float32)
    car = np.linalg.norm(true, axis=1) > 0
    out, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    assert taken == 1
    assert np.median(np.linalg.norm(out[car] - motion, axis=1)) < 0.03


def test_a_turning_vehicle_is_fitted_with_its_rotation_and_refused_past_the_limit():
    rng = np.random.default_rng(7)
    yaw = np.radians(6.0)
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    car_t = vehicle(rng, length=4.5, width=1.8, height=1.5)
    car_t1 = vehicle(rng, length=4.5, width=1.8, height=1.5) @ rot.T + [1.0, 0.3, 0.0]
    true = car_t @ rot.T + [1.0, 0.3, 0.0] - car_t
    net = (0.7 * true).astype(np.float32)
    everything = np.ones(len(car_t), bool)
    out, taken = refine(car_t, car_t1, net, everything)
    assert taken == 1
    assert np.median(np.linalg.norm(out - true, axis=1)) < 0.05
    out, taken = refine(car_t, car_t1, net, everything, RefineConfig(max_rotation_deg=1.0))
    assert taken == 0
    np.testing.assert_array_equal(out, net)


def test_a_fit_farther_than_allowed_from_the_network_is_refused():
    rng = np.random.default_rng(8)
    motion = np.array([1.2, 0.0, 0.0])
    xyz_t, xyz_t1, true = scene(rng, motion)
    net = (0.3 * true).astype(np.float32)  # 0.36 m predicted, 0.84 m short
    everything = np.ones(len(xyz_t), bool)
    out, taken = refine(xyz_t, xyz_t1, net, everything, RefineConfig(max_change_m=0.1))
    assert taken == 0  # the allowance is max(0.1 m, 0.36 m): less than the 0.84 m needed
    np.testing.assert_array_equal(out, net)
    assert refine(xyz_t, xyz_t1, net, everything)[1] == 1  # the default allowance (1 m) takes it


def test_a_fast_vehicle_under_predicted_by_half_is_fixed():
    """The allowance grows with the predicted motion: 3 m/frame (108 km/h) predicted at 1.65 m."""
    rng = np.random.default_rng(9)
    motion = np.array([3.0, 0.0, 0.0])
    xyz_t, xyz_t1, true = scene(rng, motion)
    car = np.linalg.norm(true, axis=1) > 0
    out, taken = refine(xyz_t, xyz_t1, (0.55 * true).astype(np.float32), np.ones(len(xyz_t), bool))
    assert taken == 1
    assert np.median(np.linalg.norm(out[car] - motion, axis=1)) < 0.05


def test_a_flat_wall_the_network_slides_along_itself_is_left_alone():
    """Along a flat surface every shift matches about as well; the fit must not take over there."""
    rng = np.random.default_rng(10)
    xyz_t, xyz_t1 = wall(rng, 3000), wall(rng, 3000)
    net = np.tile(np.float32([0.25, 0.0, 0.0]), (len(xyz_t), 1))
    out, _ = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    assert np.abs(out[:, 0] - 0.25).max() < 0.05 and np.abs(out[:, 1:]).max() < 0.05


def test_batched_kabsch_matches_kabsch_per_group_and_never_reflects():
    rng = np.random.default_rng(11)
    src = rng.normal(size=(60, 3))
    flat = np.c_[rng.normal(size=(30, 2)), np.zeros(30)]
    src[30:] = flat
    dst = src.copy()
    dst[:30] = src[:30] @ kabsch(src[:3], src[:3])[0].T + [0.5, 0, 0]  # group 0: a translation
    dst[30:] = flat * [1, -1, 1]                                         # group 1: a mirror image
    group = np.repeat([0, 1], 30)
    r, t, n = _batched_kabsch(src, dst, group, np.ones(60), 2)
    for k in range(2):
        want_r, want_t = kabsch(src[group == k], dst[group == k])
        np.testing.assert_allclose(r[k], want_r, atol=1e-9)
        np.testing.assert_allclose(t[k], want_t, atol=1e-9)
    assert (np.linalg.det(r) > 0).all() and list(n) == [30, 30]


def test_near_any_keeps_every_point_within_reach_of_an_anchor():
    from scipy.spatial import cKDTree

    from flowkit.runtime.refine import _near_any

    rng = np.random.default_rng(12)
    q = rng.uniform(-30, 30, (5000, 3))
    anchors = rng.uniform(-10, 10, (40, 3))
    kept = _near_any(q, anchors, 2.0)
    near = q[cKDTree(anchors).query(q, distance_upper_bound=2.0)[0] <= 2.0]
    kept_set = {tuple(r) for r in kept}
    assert all(tuple(r) in kept_set for r in near) and len(near) > 20
    assert len(kept) < len(q) / 4  # and it does leave the rest out


def test_non_finite_rows_never_join_a_cluster():
    rng = np.random.default_rng(13)
    xyz_t, xyz_t1, true = scene(rng, np.array([1.0, 0.0, 0.0]))
    net = (0.7 * true).astype(np.float32)
    net[0] = np.inf
    xyz_t[1] = np.nan
    xyz_t1[2] = np.nan
    out, taken = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    assert taken == 1
    assert np.isinf(out[0]).all() and np.array_equal(out[1], net[1])
    car = np.linalg.norm(true, axis=1) > 0
    car[:2] = False
    assert np.median(np.linalg.norm(out[car] - [1.0, 0, 0], axis=1)) < 0.03


def test_group_median_and_bounds_equal_the_per_group_numpy_answers():
    from flowkit.runtime.refine import group_bounds, group_median

    rng = np.random.default_rng(4)
    k = 40
    group = np.repeat(np.arange(k), rng.integers(1, 9, k))  # odd and even counts, ones included
    rng.shuffle(group)
    values = rng.normal(size=(len(group), 3)).round(1)  # ties inside groups too, and -0.0
    values[rng.random(values.shape) < 0.1] *= -0.0
    values[3, 2] = np.nan  # NaN in a group makes its median NaN, as np.median
    values[7, 0] = 1e308  # a huge middle value must not overflow
    want = np.stack([np.median(values[group == i], axis=0) for i in range(k)])
    got = group_median(values, group, k)
    assert np.isnan(got).sum() == 1 and np.array_equal(got.view(np.int64), want.view(np.int64))  # bit for bit
    with pytest.raises(ValueError, match="every one"):
        group_median(values, group, k + 1)  # group k has no row
    lo, hi = group_bounds(values[:, :2], group, k)
    assert np.array_equal(lo, np.stack([values[group == i, :2].min(axis=0) for i in range(k)]))
    assert np.array_equal(hi, np.stack([values[group == i, :2].max(axis=0) for i in range(k)]))


@pytest.mark.parametrize("radius", [0.5, 1.0, 0.3])
def test_clusters_are_the_components_of_voxels_whose_centres_lie_within_the_radius(radius):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(14)
    # Clumps and loose points, negative coordinates included: many components of many sizes.
    centres = rng.uniform(-20, 20, (60, 3))
    pts = np.concatenate([centres[rng.integers(0, 60, 3000)] + rng.normal(0, 0.4, (3000, 3)),
                          rng.uniform(-25, 25, (500, 3))])
    got = clusters(pts, radius)
    # The same components from a brute-force pair search on the voxel centres (integer voxel units,
    # so the boundary case of centres exactly two voxels apart is decided without rounding).
    cell = np.floor(pts / (0.5 * radius)).astype(np.int64)
    uniq, inv = np.unique(cell, axis=0, return_inverse=True)
    pairs = cKDTree(uniq.astype(float)).query_pairs(2.0, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(uniq), len(uniq)))
    want = connected_components(graph, directed=False)[1][inv.reshape(-1)]
    # Same partition (labels may be numbered differently).
    assert len(set(got)) == len(set(want)) > 50
    assert len(set(zip(got, want))) == len(set(got))


def test_a_shared_tree_over_the_whole_next_cloud_gives_the_same_refinement():
    from flowkit.runtime.neighbours import PointTree

    rng = np.random.default_rng(15)
    xyz_t, xyz_t1, true = scene(rng, np.array([0.9, 0.3, 0.0]))
    person_t = person(rng, centre=(-6.0, 4.0))
    xyz_t = np.concatenate([xyz_t, person_t])
    xyz_t1 = np.concatenate([xyz_t1, person_t + [0.3, 0.0, 0.0]])
    net = np.concatenate([0.7 * true, np.zeros_like(person_t)]).astype(np.float32)
    cand = np.ones(len(xyz_t), bool)
    want, n_want = refine(xyz_t, xyz_t1, net, cand)
    got, n_got = refine(xyz_t, xyz_t1, net, cand, tree=PointTree(xyz_t1))
    assert n_got == n_want == 2
    np.testing.assert_array_equal(got, want)


def test_unique_keys_are_numpys_unique_and_inverse():
    from flowkit.runtime.refine import unique_keys

    rng = np.random.default_rng(21)
    for keys in (rng.integers(0, 1000, 5000), rng.integers(0, 1 << 40, 3000), np.array([7]), np.zeros(0, np.int64),
                 np.array([5, 5, 5]), rng.integers(1 << 55, 1 << 60, 100)):  # the last: no room for row bits
        want, inverse = np.unique(keys, return_inverse=True)
        got, got_inverse = unique_keys(keys)
        assert np.array_equal(got, want) and np.array_equal(got_inverse, inverse.reshape(-1))
        assert got.dtype == np.int64 and got_inverse.dtype == np.int64


def test_the_search_runs_from_an_offset_only_where_it_matches_better_than_rest():
    """With search_offset_ratio=inf every cluster also runs from its best offset (the rule before);
    the default leaves the run out for clusters that match best at rest, and finds the walker all the same."""
    import flowkit.runtime.refine as R

    rng = np.random.default_rng(6)
    walk = np.array([0.25, 0.1, 0.0])  # far enough that the offset towards it matches better than rest
    ped_t = person(rng, centre=(3.0, 4.0))
    ped_t1 = person(rng, centre=(3.0, 4.0)) + walk
    posts_t = [person(rng, centre=(-4.0 - 3 * i, 2.0)) for i in range(3)]
    posts_t1 = [person(rng, centre=(-4.0 - 3 * i, 2.0)) for i in range(3)]
    xyz_t, xyz_t1 = np.vstack([ped_t, *posts_t]), np.vstack([ped_t1, *posts_t1])
    net = np.zeros_like(xyz_t, dtype=np.float32)
    seen = []
    real = R._best_run

    def spy(src, group, k, clusters_of_run, starts, tree, cfg):
        seen.append([len(c) for c in clusters_of_run])
        return real(src, group, k, clusters_of_run, starts, tree, cfg)

    R._best_run = spy
    try:
        always, n_always = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool), RefineConfig(search_offset_ratio=np.inf))
        default, n_default = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool))
    finally:
        R._best_run = real
    (k_always, runs_always), (k_default, runs_default) = seen
    assert k_always == k_default == 4 and runs_always == 4
    assert 1 <= runs_default < 4  # the walker's offset run is kept, some static post's is left out
    assert n_always == n_default == 1
    ped = np.arange(len(ped_t))
    for out in (always, default):
        assert np.median(np.linalg.norm(out[ped] - walk, axis=1)) < 0.03
        np.testing.assert_array_equal(out[len(ped_t):], 0.0)


def test_best_run_takes_each_clusters_best_end_among_the_runs_it_is_in():
    from flowkit.runtime.neighbours import PointTree
    from flowkit.runtime.refine import SEARCH_MATCH_M, _best_run, _icp

    rng = np.random.default_rng(22)
    a, b = person(rng, centre=(0.0, 0.0)), person(rng, centre=(5.0, 0.0))
    shift = np.array([0.2, 0.0, 0.0])
    tree = PointTree(np.vstack([person(rng, centre=(0.0, 0.0)) + shift, person(rng, centre=(5.0, 0.0)) + shift]))
    src, group = np.vstack([a, b]), np.r_[np.zeros(len(a), int), np.ones(len(b), int)]
    cfg = RefineConfig(match_radius_m=SEARCH_MATCH_M)
    starts = np.array([[0.0, 0, 0], [0.0, 0, 0], [0.15, 0, 0]])  # run 0: both at rest; run 1: cluster 1 only
    _, t, cost = _best_run(src, group, 2, [np.arange(2), np.array([1])], starts, tree, cfg)
    # Each result is the ICP of that cluster from the start that ended best, run on its own.
    for g, tried in ((0, [starts[0]]), (1, [starts[1], starts[2]])):
        ends = [_icp(src[group == g], np.zeros((group == g).sum(), int), s[None], tree, cfg,
                     rotate=cfg.search_rotation, vertical=cfg.search_vertical) for s in tried]
        pick = int(np.argmin([e[3][0] for e in ends]))
        np.testing.assert_allclose(t[g], ends[pick][1][0], atol=1e-12)
        np.testing.assert_allclose(cost[g], ends[pick][3][0], atol=1e-12)


def test_teachers_labels_run_every_offset_and_keep_the_keys_of_the_stores_made_before():
    from dataclasses import asdict

    from flowkit.runtime.refine import LABEL_REFINE, label_settings

    later = {"search_offset_ratio", "start_cost_ratio"}
    differ = {k for k, v in asdict(LABEL_REFINE).items() if asdict(RefineConfig())[k] != v}
    assert differ == later and all(getattr(LABEL_REFINE, k) == np.inf for k in later)
    # At inf the fields are left out of the label key: the rules (and the key) before they existed.
    assert set(label_settings()) == set(asdict(RefineConfig())) - later | {"fixed"}


def test_the_movers_fit_runs_from_the_starts_that_match_near_the_best_and_finds_the_same_motion():
    """A vehicle the network moves at half its speed: with start_cost_ratio=inf ICP runs from every
    start (the rule before); the default leaves out the starts that match far worse than the best."""
    import flowkit.runtime.refine as R

    rng = np.random.default_rng(3)
    truth = np.array([1.2, 0.3, 0.0])
    xyz_t, xyz_t1, true = scene(rng, truth)
    net = (0.5 * true).astype(np.float32)
    groups_run = []
    real = R._icp

    def spy(src, group, start, *a, **k):
        groups_run.append(len(start))
        return real(src, group, start, *a, **k)

    R._icp = spy
    try:
        every, _ = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool),
                          RefineConfig(start_cost_ratio=np.inf, search=False))
        some, _ = refine(xyz_t, xyz_t1, net, np.ones(len(xyz_t), bool), RefineConfig(search=False))
    finally:
        R._icp = real
    assert groups_run[1] < groups_run[0]  # fewer runs
    car = np.abs(true).sum(axis=1) > 0
    for out in (every, some):
        assert np.median(np.linalg.norm(out[car] - truth, axis=1)) < 0.05
    np.testing.assert_allclose(some, every, atol=1e-6)


def test_some_runs_are_the_runs_of_all_for_the_groups_that_run():
    from flowkit.runtime.neighbours import PointTree
    from flowkit.runtime.refine import _icp, _some_runs, _trimmed_cost

    rng = np.random.default_rng(23)
    src = np.vstack([person(rng, centre=(0.0, 0.0)), person(rng, centre=(6.0, 0.0))])
    tree = PointTree(np.vstack([person(rng, centre=(0.3, 0.0)), person(rng, centre=(6.3, 0.1))]))
    cfg = RefineConfig()
    n = len(src) // 2
    rows, group = np.vstack([src, src]), np.r_[np.zeros(n, int), np.ones(n, int), np.full(n, 2), np.full(n, 3)]
    starts = np.array([[0.0, 0, 0], [0.0, 0, 0], [0.3, 0, 0], [0.3, 0.1, 0]])
    first = _trimmed_cost(tree, rows + starts[group], group, 4, cfg)
    r_all, t_all, c0_all, c_all = _icp(rows, group, starts, tree, cfg)
    np.testing.assert_array_equal(first[0], c0_all)
    run = np.array([True, False, True, False])
    r, t, c = _some_runs(rows, group, starts, run, tree, cfg, first)
    np.testing.assert_array_equal(r[run], r_all[run])
    np.testing.assert_array_equal(t[run], t_all[run])
    np.testing.assert_array_equal(c[run], c_all[run])
    assert np.isinf(c[~run]).all() and np.array_equal(t[~run], starts[~run])


@pytest.mark.parametrize("offset", [(0, 0, 1), (0, 0, 2), (0, 1, -1), (0, 2, 0), (1, -1, 1), (2, 0, 0), (1, 1, 1)])
def test_two_voxels_one_stencil_offset_apart_are_one_cluster_and_three_apart_are_not(offset):
    """Every offset of the stencil links two voxels, the last of the sorted keys included; 3 voxels apart
    (beyond the radius) they stay apart."""
    radius = 0.5
    voxel = 0.5 * radius
    a = np.array([[0.1, 0.1, 0.1]]) * voxel
    for step, same in ((np.array(offset), True), (3 * np.eye(3)[int(np.argmax(np.abs(offset)))], False)):
        pts = np.vstack([a, a + step * voxel])
        for label in (clusters(pts, radius), clusters(pts[::-1], radius)):  # either voxel's key the last
            assert bool(label[0] == label[1]) == same


def test_components_number_as_scipy_and_predict_imports_no_scipy():
    """The numpy components are scipy's, label for label; a default predict then imports no scipy."""
    import subprocess
    import sys

    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from flowkit.runtime.refine import components

    rng = np.random.default_rng(24)
    for n, m in ((1, 0), (5, 0), (200, 150), (3000, 4000), (3000, 200)):
        a, b = rng.integers(0, n, m), rng.integers(0, n, m)
        if m:  # and a long chain in shuffled order: the slowest case for label propagation
            order, path = rng.permutation(n), np.arange(n - 1)
            a, b = np.r_[a, order[path]], np.r_[b, order[path + 1]]
        want = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)[1]
        assert np.array_equal(components(n, a, b), want)
    code = ("import sys, numpy as np, flowkit; from flowkit.sim.pairs import street_pair; a, b, _ = street_pair(20000); "
            "flowkit.Estimator(num_threads=1).predict(a, b); print(sorted(m for m in sys.modules if m.startswith('scipy')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"
