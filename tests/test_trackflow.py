"""TrackFlow: boxes, tracker on synthetic box streams, detectors, rigid flow, API."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("filterpy")
pytest.importorskip("scipy")

import flowkit  # noqa: E402
from flowkit.runtime.geometry import rigid_flow, yaw_transform  # noqa: E402
from flowkit.trackflow import (  # noqa: E402
    Boxes,
    GeometricDetector,
    OnnxDetector,
    PrecomputedDetector,
    Tracker,
    TrackFlow,
    box_motion,
    giou_matrix,
    rigid_point_flow,
)
from flowkit.trackflow.boxes import CAR, PEDESTRIAN  # noqa: E402


# ----------------------------------------------------------------- scene builders
def box_surface(params, n, rng):
    """n points on the side faces and top of an oriented box (x,y,z,l,w,h,yaw)."""
    x, y, z, l, w, h, yaw = params
    face = rng.integers(0, 5, n)
    u, v = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n)
    local = np.zeros((n, 3))
    local[:, 0] = np.select([face == 0, face == 1], [0.5, -0.5], u) * l
    local[:, 1] = np.select([face == 2, face == 3], [0.5, -0.5], np.where(face < 2, u, v)) * w
    local[:, 2] = np.where(face == 4, 0.5, v) * h
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return local @ R.T + [x, y, z]


def ground(rng, n=6000, half=30.0):
    xy = rng.uniform(-half, half, (n, 2))
    return np.column_stack([xy, rng.normal(0, 0.02, n)])


def scene(rng, objects, n_per_m2=60):
    """Ground plane plus box-shaped objects; returns points and per-point object index (-1 ground)."""
    parts, ids = [ground(rng)], [np.full(6000, -1)]
    for k, p in enumerate(objects):
        area = 2 * (p[3] + p[4]) * p[5] + p[3] * p[4]
        n = max(30, int(area * n_per_m2))
        parts.append(box_surface(p, n, rng))
        ids.append(np.full(n, k))
    return np.concatenate(parts).astype(np.float32), np.concatenate(ids)


def det(params, label=CAR, score=1.0):
    return Boxes.from_params(np.atleast_2d(params), label=np.full(len(np.atleast_2d(params)), label), score=np.full(len(np.atleast_2d(params)), score))


# ------------------------------------------------------------------- boxes
def test_boxes_roundtrip_and_validation():
    arr = np.array([[1, 2, 0.5, 4, 2, 1.5, 3.5, 0.9, 2, 7]], float)
    b = Boxes.from_array(arr)
    assert len(b) == 1 and b.track_id[0] == 7 and b.label[0] == 2
    assert -np.pi <= b.yaw[0] < np.pi  # wrapped
    np.testing.assert_allclose(Boxes.from_array(b.to_array()).params, b.params)
    with pytest.raises(ValueError, match=r"shape \(M, 7..10\)"):
        Boxes.from_array(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="non-positive"):
        Boxes.from_array([[0, 0, 0, 0, 1, 1, 0]])
    with pytest.raises(ValueError, match="NaN"):
        Boxes.from_array([[0, 0, np.nan, 1, 1, 1, 0]])
    with pytest.raises(TypeError, match="numeric"):
        Boxes.from_array(np.array([["a"] * 7]))
    sim = Boxes.from_sim(np.array([[0, 0, 1, 4.5, 2, 1.6, 0.1, 1, 42]]), class_names=["BACKGROUND", "REGULAR_VEHICLE"])
    assert sim.label[0] == CAR and sim.track_id[0] == 42


def test_points_in_box_transform_and_giou():
    rng = np.random.default_rng(0)
    b = Boxes.from_params([[0, 0, 0, 4, 2, 1.5, 0.3], [1.5, 0.5, 0, 1, 1, 2, 0.0], [10, 0, 0, 1, 1, 1, 0]])
    pts = rng.uniform(-4, 4, (4000, 3))
    idx, exact = b.point_box_index(pts), b.contains(pts)
    assert ((idx >= 0) == exact.any(axis=1)).all()
    assert exact[np.arange(len(pts))[idx >= 0], idx[idx >= 0]].all()
    # corners lie on the box surface: every corner is inside a 1 mm larger box
    assert b.enlarged(1e-3, 1e-3, 1e-3).contains(b.corners().reshape(-1, 3)).any(axis=1).all()
    T = yaw_transform(0.7, 3.0, -2.0, 0.5)
    back = b.transformed(T).transformed(np.linalg.inv(T))
    np.testing.assert_allclose(back.params, b.params, atol=1e-9)
    moved = b.transformed(T)
    assert (moved.point_box_index(pts @ T[:3, :3].T + T[:3, 3]) == idx).all()
    # GIoU of axis-aligned 2 m cubes 1 m apart: IoU = 4/12, hull = union -> 1/3.
    g = giou_matrix(Boxes.from_params([[0, 0, 0, 2, 2, 2, 0]]), Boxes.from_params([[1, 0, 0, 2, 2, 2, 0], [3, 0, 0, 2, 2, 2, 0]]))
    np.testing.assert_allclose(g[0, 0], 1 / 3, atol=1e-9)
    np.testing.assert_allclose(g[0, 1], -4 / 20, atol=1e-9)  # 1 m gap: IoU 0, hull 20, union 16
    assert giou_matrix(b, b).diagonal().min() == pytest.approx(1.0)


# ----------------------------------------------------------------- tracker
@pytest.mark.parametrize("metric", ["distance", "giou"])
def test_constant_velocity_target_is_tracked(metric):
    rng = np.random.default_rng(1)
    tr = Tracker(metric=metric)
    v = np.array([0.8, 0.3, 0.0])  # m/frame (8 m/s at 10 Hz)
    ids = []
    for k in range(25):
        c = np.array([0.0, 0.0, 0.8]) + k * v + rng.normal(0, 0.05, 3)
        out = tr.update(det([*c, 4.5, 1.9, 1.6, np.arctan2(v[1], v[0]) + rng.normal(0, 0.03)]))
        assert len(out) == 1
        ids.append(int(out.track_id[0]))
    assert len(set(ids)) == 1
    np.testing.assert_allclose(tr.tracks[0].velocity, v, atol=0.08)
    np.testing.assert_allclose(out.center[0], [0, 0, 0.8] + 24 * v, atol=0.15)


@pytest.mark.parametrize("metric,algorithm", [("distance", "hungarian"), ("giou", "hungarian"), ("distance", "greedy")])
def test_crossing_pair_keeps_identities(metric, algorithm):
    # Two pedestrians on crossing diagonals meet at the origin at frame 10.
    tr = Tracker(metric=metric, algorithm=algorithm)
    va, vb = np.array([0.12, 0.10]), np.array([0.12, -0.10])
    first = None
    for k in range(21):
        pa, pb = (k - 10) * va, (k - 10) * vb
        boxes = np.array([[*pa, 0.9, 0.6, 0.6, 1.8, 0.0], [*pb, 0.9, 0.6, 0.6, 1.8, 0.0]])
        order = [1, 0] if k % 2 else [0, 1]  # detector order must not matter
        out = tr.update(det(boxes[order], label=PEDESTRIAN))
        assert len(out) == 2
        # identify which reported box is A by its position
        ida = int(out.track_id[np.argmin(np.linalg.norm(out.center[:, :2] - pa, axis=1))])
        idb = int(out.track_id[np.argmin(np.linalg.norm(out.center[:, :2] - pb, axis=1))])
        if k == 10:
            continue  # both at the origin: positions cannot tell them apart
        if first is None:
            first = (ida, idb)
        assert (ida, idb) == first, f"identity swap at frame {k}"
    assert len(tr.tracks) == 2


@pytest.mark.parametrize("metric", ["distance", "giou"])
def test_missed_detection_is_bridged(metric):
    tr = Tracker(max_age=2, metric=metric)
    v = np.array([0.5, 0.0, 0.0])
    reported = []
    for k in range(12):
        c = np.array([0.0, 0.0, 0.8]) + k * v
        boxes = det([*c, 4.5, 1.9, 1.6, 0.0]) if k not in (6, 7) else Boxes.empty()
        out = tr.update(boxes)
        reported.append(out)
    ids = {int(o.track_id[0]) for o in reported}
    assert len(ids) == 1, "the track must survive two missed frames"
    for k in (6, 7):  # coasting: the predicted box is reported with score 0
        assert len(reported[k]) == 1 and reported[k].score[0] == 0.0
        np.testing.assert_allclose(reported[k].center[0, 0], k * 0.5, atol=0.1)
    # one more missed frame than max_age deletes the track
    for _ in range(3):
        tr.update(Boxes.empty())
    assert tr.tracks == []


def test_min_hits_hides_one_frame_false_positives():
    tr = Tracker(min_hits=3)
    for k in range(8):
        boxes = [[k * 0.5, 0, 0.8, 4.5, 1.9, 1.6, 0.0]]
        if k == 5:
            boxes.append([20.0, 20.0, 0.8, 4.5, 1.9, 1.6, 0.0])  # appears once
        if k >= 4:
            boxes.append([-10.0, 5.0, 0.8, 4.5, 1.9, 1.6, 0.0])  # appears at frame 4 and stays
        out = tr.update(det(boxes))
        ys = sorted(out.center[:, 1].round().tolist())
        if k < 3:
            assert ys == [0.0]  # the first min_hits frames report every track
        elif k in (4, 5):
            assert ys == [0.0], f"frame {k}: unconfirmed tracks must not be reported, got {ys}"
        elif k >= 6:
            assert ys == [0.0, 5.0]


def test_yaw_flip_is_fixed():
    tr = Tracker()
    for k in range(6):
        yaw = 0.0 if k % 2 == 0 else np.pi - 0.02  # detector flips the heading every other frame
        tr.update(det([k * 0.5, 0, 0.8, 4.5, 1.9, 1.6, yaw]))
    assert abs(tr.tracks[0].params[6]) < 0.05 and len(tr.tracks) == 1


# --------------------------------------------------------------- detectors
def test_geometric_detector_finds_boxes():
    rng = np.random.default_rng(2)
    car = [8.0, 3.0, 0.8, 4.5, 1.9, 1.6, 0.4]
    ped = [-5.0, -4.0, 0.9, 0.6, 0.6, 1.8, 0.0]
    wall = [0.0, 20.0, 1.5, 30.0, 0.3, 3.0, 0.0]
    pts, _ = scene(rng, [car, ped, wall])
    boxes = GeometricDetector()(pts)
    assert len(boxes) >= 2
    for truth, label in ((car, CAR), (ped, PEDESTRIAN)):
        d = np.linalg.norm(boxes.center[:, :2] - truth[:2], axis=1)
        k = int(np.argmin(d))
        assert d[k] < 0.2, f"no box near {truth[:2]}"
        assert boxes.label[k] == label
        assert abs(boxes.size[k, 0] - truth[3]) < 0.3 and abs(boxes.size[k, 1] - truth[4]) < 0.3
    k = int(np.argmin(np.linalg.norm(boxes.center[:, :2] - car[:2], axis=1)))
    yaw_err = (boxes.yaw[k] - car[6] + np.pi / 2) % np.pi - np.pi / 2  # heading is known modulo pi
    assert abs(yaw_err) < np.radians(4)
    # the 30 m wall is structure, not an object
    assert not (np.abs(boxes.center[:, 1] - 20.0) < 1.0).any()


def _closeness_fit(xy, angles=45):
    """The L-shape closeness fit of one cluster, written out plainly (the reference)."""
    th = np.linspace(0.0, np.pi / 2, angles, endpoint=False)
    best = None
    for k, t in enumerate(th):
        e1, e2 = np.array([np.cos(t), np.sin(t)]), np.array([-np.sin(t), np.cos(t)])
        c1, c2 = xy @ e1, xy @ e2
        d1 = np.minimum(c1.max() - c1, c1 - c1.min())
        d2 = np.minimum(c2.max() - c2, c2 - c2.min())
        score = (1.0 / np.maximum(np.minimum(d1, d2), 0.01)).sum()
        if best is None or score > best[0] + 1e-9 * abs(best[0]):
            l, w = np.ptp(c1), np.ptp(c2)
            centre = 0.5 * (c1.max() + c1.min()) * e1 + 0.5 * (c2.max() + c2.min()) * e2
            best = (score, centre, l, w, t)
    _, centre, l, w, yaw = best
    if w > l:
        l, w, yaw = w, l, yaw + np.pi / 2
    return np.array([centre[0], centre[1], l, w, yaw])


def test_batched_box_fits_match_one_cluster_at_a_time():
    from flowkit.trackflow.detection import fit_box_bev, fit_boxes_bev

    rng = np.random.default_rng(5)
    clusters = []
    for n in rng.integers(1, 300, 60):
        car = box_surface([0, 0, 0, rng.uniform(0.5, 6), rng.uniform(0.5, 2.5), 1.5, rng.uniform(-3, 3)], n, rng)
        clusters.append(np.round(car[:, :2], 2))  # on a 1 cm grid: ties between headings are common
    batched = np.stack(fit_boxes_bev(np.concatenate(clusters), [len(c) for c in clusters]), axis=1)
    one_by_one = np.array([fit_box_bev(c) for c in clusters])
    np.testing.assert_array_equal(batched, one_by_one)  # bit for bit: the detector's boxes must not change
    reference = np.array([_closeness_fit(c) for c in clusters])
    np.testing.assert_allclose(one_by_one, reference, atol=1e-9)


def test_3d_split_of_many_clusters_matches_one_at_a_time():
    rng = np.random.default_rng(6)
    det = GeometricDetector()
    # Tall clutter: a tree over a car, two poles, and a scatter that falls apart into many voxel pieces.
    tree = np.vstack([box_surface([0, 0, 0.8, 4.5, 1.9, 1.6, 0.3], 400, rng),
                      rng.normal([0, 0, 5.0], [1.5, 1.5, 0.8], (300, 3))])
    poles = np.vstack([rng.normal([x, 12.0, 3.0], [0.05, 0.05, 1.5], (80, 3)) for x in (-6.0, -5.4)])
    scatter = rng.uniform([20, -10, 0], [40, 10, 6], (500, 3))
    pts = np.vstack([tree, poles, scatter])
    sizes = [len(tree), len(poles), len(scatter)]
    # Rows out of order, as the far-fragment join hands them over (a union of several clusters).
    groups = [rng.permutation(np.arange(a, a + n)) for a, n in zip(np.cumsum([0] + sizes[:-1]), sizes)]
    got = det._split_3d(pts, groups)
    want = [[idx[sub] for sub in det._groups(pts[idx], True)] for idx in groups]
    assert [len(g) for g in got] == [len(g) for g in want] and len(want[2]) > 10
    for g, w in zip(got, want):
        for a, b in zip(g, w):
            np.testing.assert_array_equal(a, b)


def _tiny_onnx_detector():
    """ONNX graph: points (N, 3) -> per-axis minimum and maximum (1, 3) each."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("points", TensorProto.FLOAT, ["N", 3])
    lo = helper.make_tensor_value_info("lo", TensorProto.FLOAT, [1, 3])
    hi = helper.make_tensor_value_info("hi", TensorProto.FLOAT, [1, 3])
    nodes = [
        helper.make_node("ReduceMin", ["points"], ["lo"], axes=[0], keepdims=1),
        helper.make_node("ReduceMax", ["points"], ["hi"], axes=[0], keepdims=1),
    ]
    graph = helper.make_graph(nodes, "aabb_detector", [x], [lo, hi])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def test_onnx_detector_adapter(tmp_path):
    model = _tiny_onnx_detector()
    path = tmp_path / "det.onnx"
    path.write_bytes(model.SerializeToString())

    def pre(points):
        return {"points": np.ascontiguousarray(points[:, :3], dtype=np.float32)}

    def post(outputs, points):  # one axis-aligned box around everything, score 0.9
        lo, hi = outputs[0][0].astype(float), outputs[1][0].astype(float)
        return np.array([[*(lo + hi) / 2, *np.maximum(hi - lo, 0.1), 0.0, 0.9, CAR]])

    rng = np.random.default_rng(3)
    car = [2.0, 1.0, 0.8, 4.0, 2.0, 1.5, 0.0]
    pts = box_surface(car, 500, rng).astype(np.float32)
    detector = OnnxDetector(path, pre, post, num_threads=1)
    boxes = detector(pts)
    assert len(boxes) == 1 and boxes.label[0] == CAR
    np.testing.assert_allclose(boxes.center[0], (pts.min(0) + pts.max(0)) / 2, atol=1e-5)
    np.testing.assert_allclose(boxes.size[0], car[3:6], atol=0.05)
    # the same model as an in-memory ModelProto; a weak score is filtered out
    weak = lambda o, p: post(o, p) * [1, 1, 1, 1, 1, 1, 1, 0.1, 1]  # noqa: E731  score 0.09
    assert len(OnnxDetector(model, pre, weak, min_score=0.2)(pts)) == 0
    # end to end: the whole cloud is one box that moves 0.3 m in x
    flow = TrackFlow(detector, refine=False).predict(pts, pts + [0.3, 0, 0])
    np.testing.assert_allclose(flow, np.tile([0.3, 0, 0], (len(pts), 1)), atol=1e-3)
    with pytest.raises(FileNotFoundError):
        OnnxDetector(tmp_path / "missing.onnx", pre, post)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="bad.onnx is not a readable ONNX model"):
        OnnxDetector(bad, pre, post)
    with pytest.raises(TypeError, match="callables"):
        OnnxDetector(path, None, post)


def test_precomputed_detector():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(100, 3)), rng.normal(size=(120, 3))
    ba, bb = det([0, 0, 0, 1, 1, 1, 0]), det([[1, 1, 0, 1, 1, 1, 0], [5, 5, 0, 2, 2, 2, 0]])
    d = PrecomputedDetector([ba, bb], points=[a, b])
    assert len(d(b)) == 2 and len(d(a)) == 1  # any order
    with pytest.raises(KeyError, match="no boxes"):
        d(a + 1.0)
    seq = PrecomputedDetector([ba, bb.to_array()])
    assert len(seq(a)) == 1 and len(seq(a)) == 2
    with pytest.raises(IndexError):
        seq(a)


# -------------------------------------------------------------- rigid flow
def test_rigid_flow_for_known_box_motion():
    rng = np.random.default_rng(5)
    b0 = Boxes.from_params([[5.0, 2.0, 0.8, 4.0, 2.0, 1.6, 0.3]])
    # rotate 5 deg about the box centre and translate 0.6 m
    b1 = Boxes.from_params([[5.5, 2.33, 0.8, 4.0, 2.0, 1.6, 0.3 + np.radians(5)]])
    M = box_motion(b0, b1)
    inside = box_surface(b0.params[0], 300, rng) * [0.98, 0.98, 1.0] + [5.0 * 0.02, 2.0 * 0.02, 0]
    outside = rng.uniform(-20, 20, (300, 3)) + [0, 40, 0]
    xyz = np.concatenate([inside, outside])
    E = yaw_transform(-0.02, -1.0, 0.05)  # ego drove 1 m forward and turned slightly
    flow, which = rigid_point_flow(xyz, b0, M, margin=0.2, ego_motion=E)
    assert (which[:300] == 0).all() and (which[300:] == -1).all()
    expected_in = rigid_flow(E @ M[0], inside)
    np.testing.assert_allclose(flow[:300], expected_in, atol=1e-5)
    np.testing.assert_allclose(flow[300:], rigid_flow(E, outside), atol=1e-4)
    # the box corners at t land on the box corners at t+1 (motion is about the centre)
    c0 = b0.corners()[0]
    np.testing.assert_allclose(c0 @ M[0, :3, :3].T + M[0, :3, 3], b1.corners()[0], atol=1e-9)


# ---------------------------------------------------------------- pipeline
def _moving_pair(rng, ego=None):
    car0 = [8.0, 3.0, 0.8, 4.5, 1.9, 1.6, 0.4]
    ped0 = [-5.0, -4.0, 0.9, 0.6, 0.6, 1.8, 0.0]
    parked = [3.0, -8.0, 0.8, 4.4, 1.8, 1.5, 1.2]
    car_m = yaw_transform(0.0, 0.9 * np.cos(0.4), 0.9 * np.sin(0.4))  # 9 m/s along its heading
    ped_m = yaw_transform(0.0, 0.12, 0.0)
    pts0, ids0 = scene(rng, [car0, ped0, parked])
    gt_obj = np.zeros_like(pts0, dtype=np.float64)
    for k, (obj, Mk) in enumerate(((car0, car_m), (ped0, ped_m))):
        c = np.array(obj[:3])
        sel = ids0 == k
        local = pts0[sel] - c
        gt_obj[sel] = local @ Mk[:3, :3].T + c + Mk[:3, 3] - pts0[sel]
    moved = pts0 + gt_obj
    # a fresh sample of the same surfaces at t+1 (different points, like a new sweep)
    car1 = list(car0)
    car1[0] += car_m[0, 3]
    car1[1] += car_m[1, 3]
    ped1 = list(ped0)
    ped1[0] += 0.12
    pts1, _ = scene(rng, [car1, ped1, parked])
    E = np.eye(4) if ego is None else ego
    pts1 = pts1 @ E[:3, :3].T.astype(np.float32) + E[:3, 3].astype(np.float32)
    gt = (moved @ E[:3, :3].T + E[:3, 3]) - pts0
    return pts0, pts1, gt, ids0


def test_predict_moving_objects_with_ego_motion():
    rng = np.random.default_rng(6)
    E = yaw_transform(-0.01, -1.0, 0.0)  # ego forward 1 m: the world moves back in the t+1 frame
    pts0, pts1, gt, ids = _moving_pair(rng, E)
    tf = TrackFlow()
    flow = tf.predict(pts0, pts1, ego_motion=E)
    assert flow.shape == pts0.shape and flow.dtype == np.float32
    err = np.linalg.norm(flow - gt, axis=1)
    assert np.median(err[ids == 0]) < 0.05, "moving car"
    assert np.median(err[ids == 1]) < 0.05, "walking pedestrian"
    assert np.median(err[ids == 2]) < 0.05, "parked car"
    assert np.median(err[ids == -1]) < 1e-4, "ground gets ego-only flow"
    # without the ego motion the same clouds look like everything moved
    flow_no_ego = tf.predict(pts0, pts1)
    assert np.median(np.linalg.norm(flow_no_ego - gt, axis=1)[ids == -1]) > 0.5
    info = tf.last_info
    assert set(info["timings_ms"]) >= {"detect", "track", "flow"}


def test_stream_matches_world_frame_and_bridges():
    rng = np.random.default_rng(7)
    tf = TrackFlow(max_age=2)
    car = np.array([0.0, 5.0, 0.8, 4.5, 1.9, 1.6, 0.0])
    pose = np.eye(4)
    outs, errs = [], []
    for k in range(6):
        c = car.copy()
        c[0] += 0.8 * k
        pts_world, ids = scene(rng, [c])
        # ego drives +1 m/frame in x: points in the ego frame = pose^-1 world
        pose = yaw_transform(0.0, 1.0 * k, 0.0)
        pts = (pts_world - pose[:3, 3]).astype(np.float32)
        f = tf.step(pts, pose=pose)
        outs.append(f)
        if f is not None:
            # previous frame's car points moved 0.8 m in the world, the ego 1 m:
            sel = prev_ids == 0
            errs.append(np.median(np.linalg.norm(f[sel] - [-0.2, 0, 0], axis=1)))
            ground_err = np.median(np.linalg.norm(f[prev_ids == -1] - [-1.0, 0, 0], axis=1))
            assert ground_err < 1e-4
        prev_ids = ids
    assert outs[0] is None and all(o is not None for o in outs[1:])
    assert max(errs) < 0.05
    # predict_sequence gives the same flows from poses or from ego motions
    clouds, poses = [], []
    for k in range(4):
        c = car.copy()
        c[0] += 0.8 * k
        poses.append(yaw_transform(0.02 * k, 1.0 * k, 0.1 * k))
        world, _ = scene(np.random.default_rng(k), [c])
        clouds.append((world - poses[-1][:3, 3]) @ poses[-1][:3, :3])
    by_pose = TrackFlow().predict_sequence(clouds, poses=poses)
    egos = [np.linalg.inv(poses[k + 1]) @ poses[k] for k in range(3)]
    by_ego = TrackFlow().predict_sequence(clouds, ego_motions=egos)
    assert len(by_pose) == 3
    for fp, fe in zip(by_pose, by_ego):
        np.testing.assert_allclose(fp, fe, atol=1e-4)
    with pytest.raises(ValueError, match="not both"):
        TrackFlow().step(clouds[0], np.eye(4), pose=np.eye(4))
    seq = TrackFlow().predict_sequence([np.zeros((0, 3))] * 3)
    assert len(seq) == 2 and seq[0].shape == (0, 3)


# -------------------------------------------------------------- bad input
def test_bad_inputs():
    tf = TrackFlow()
    good = np.random.default_rng(8).normal(size=(50, 3)).astype(np.float32)
    with pytest.raises(ValueError, match=r"pc_t must have shape \(N, 3\).*shape=\(50, 2\)"):
        tf.predict(good[:, :2], good)
    with pytest.raises(TypeError, match="pc_t1 must hold numbers"):
        tf.predict(good, np.array([["a", "b", "c"]]))
    with pytest.raises(ValueError, match="ego_motion"):
        tf.predict(good, good, ego_motion=np.eye(3))
    with pytest.raises(ValueError, match="ego_motion rotation"):
        tf.predict(good, good, ego_motion=np.diag([2.0, 1, 1, 1]))
    with pytest.raises(TypeError, match="detector must be callable"):
        TrackFlow(detector="pointpillars")
    with pytest.raises(ValueError, match="metric"):
        TrackFlow(metric="iou2d")
    with pytest.raises(TypeError):
        TrackFlow(no_such_option=1)
    with pytest.raises(TypeError, match="Boxes"):
        Tracker().update(np.zeros((1, 7)))
    with pytest.raises(ValueError, match="ego_motions needs 2"):
        tf.predict_sequence([good] * 3, ego_motions=[np.eye(4)])
    # a detector returning garbage is named
    with pytest.raises(ValueError, match="detector output"):
        TrackFlow(detector=lambda p: np.zeros((2, 3))).predict(good, good)
    # empty clouds
    assert tf.predict(np.zeros((0, 3)), good).shape == (0, 3)
    assert np.allclose(tf.predict(good, np.zeros((0, 3))), 0.0)


def test_nan_rows_in_nan_rows_out_and_dtypes():
    rng = np.random.default_rng(9)
    pts0, pts1, gt, ids = _moving_pair(rng)
    ref = TrackFlow().predict(pts0, pts1)
    bad = pts0.astype(np.float64)
    rows = np.array([5, 100, len(bad) - 1])
    bad[rows[0], 0] = np.nan
    bad[rows[1], 2] = np.inf
    bad[rows[2]] = np.nan
    flow = TrackFlow().predict(bad, np.vstack([pts1, [[np.nan] * 3]]))
    assert np.isnan(flow[rows]).all()
    keep = np.setdiff1d(np.arange(len(bad)), rows)
    assert np.isfinite(flow[keep]).all()
    assert np.median(np.linalg.norm(flow[keep] - ref[keep], axis=1)) < 1e-3
    # float16 and extra columns are accepted
    f16 = TrackFlow().predict(np.column_stack([pts0, np.ones(len(pts0))]).astype(np.float16), pts1)
    assert f16.shape == pts0.shape and f16.dtype == np.float32


def test_top_level_export():
    assert flowkit.TrackFlow is TrackFlow


# ------------------------------------------------------------ sim world
@pytest.fixture(scope="module")
def sim_pair():
    sim = pytest.importorskip("flowkit.sim")
    return sim.make_sequence(5, frames=2)


def test_ground_truth_boxes_reproduce_sim_flow(sim_pair):
    # The oracle path: the sim's own boxes through TrackFlow give its exact flow,
    # which checks the box, motion and flow conventions end to end.
    a, b = sim_pair
    tf = TrackFlow(PrecomputedDetector.from_frames(sim_pair))
    err = np.linalg.norm(tf.predict(a.points, b.points, ego_motion=a.ego_motion_to(b)) - a.flow, axis=1)
    obj = a.instance > 0
    assert obj.sum() > 1000
    assert np.median(err[obj]) < 1e-3 and np.percentile(err[obj], 95) < 0.01
    assert np.median(err[~obj]) < 1e-4


def test_geometric_detector_on_ray_cast_frame(sim_pair):
    a = sim_pair[0]
    truth = Boxes.from_sim(a.boxes, a.class_names)
    found = GeometricDetector()(a.points)
    counts = np.array([(a.instance == t).sum() for t in truth.track_id])
    near = (np.abs(truth.center[:, :2]).max(axis=1) < 25) & (counts >= 50)
    assert near.sum() >= 10
    d = np.linalg.norm(truth.center[near, None, :2] - found.center[None, :, :2], axis=2).min(axis=1)
    assert (d < 1.0).mean() >= 0.75, f"recall within 1 m: {(d < 1.0).mean():.2f}"


# ------------------------------ box checks, AV2 label mapping, GIoU, quality benchmark
@pytest.mark.parametrize("spread", [20.0, 5000.0])  # a small grid of cells, and boxes far apart
def test_point_box_index_is_the_nearest_containing_box_and_inside_any_agrees(spread):
    rng = np.random.default_rng(int(spread))
    m, n = 30, 4000
    params = np.c_[rng.uniform(-spread, spread, (m, 2)), rng.uniform(-1, 1, m), rng.uniform(0.5, 8, (m, 3)),
                   rng.uniform(-4, 4, m)]
    b = Boxes.from_params(params)
    pts = np.c_[rng.uniform(-spread, spread, (n, 2)), rng.uniform(-2, 2, n)]
    pts[:m, :2] = params[:, :2] + rng.normal(0, 0.5, (m, 2))  # some points in every box
    pts[m:m + 5] = np.nan
    for margin in (0.0, 1.4):
        exact = b.enlarged(margin, margin, 0.2).contains(pts)
        d2 = ((pts[:, None, :2] - b.center[None, :, :2]) ** 2).sum(axis=2)
        want = np.where(exact.any(axis=1), np.where(exact, d2, np.inf).argmin(axis=1), -1)
        want[m:m + 5] = -1
        got = b.point_box_index(pts, margin=margin, margin_z=0.2)
        assert (want >= 0).sum() >= m // 2
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(b.inside_any(pts, margin=margin, margin_z=0.2), want >= 0)
    assert not Boxes.empty().inside_any(pts).any() and not b.inside_any(np.zeros((0, 3))).any()


def test_point_box_index_on_cell_and_box_edges_far_offsets_and_empty_cases():
    # Axis-aligned boxes on whole metres, with points exactly on box faces and 1 m cell edges.
    for offset in (0.0, 1e6, 1e12):
        b = Boxes.from_params([[offset + 2.0, 3.0, 0.0, 2.0, 2.0, 2.0, 0.0], [offset + 5.0, 3.0, 0.0, 2.0, 4.0, 2.0, 0.0]])
        xs = offset + np.array([0.0, 1.0, 1.5, 2.0, 3.0, 3.5, 4.0, 5.0, 6.0, 7.0])
        pts = np.array([[x, y, z] for x in xs for y in (1.0, 2.0, 3.0, 4.0, 5.0) for z in (-1.0, 0.0, 1.0)])
        want = b.contains(pts)
        got = b.point_box_index(pts)
        np.testing.assert_array_equal(got >= 0, want.any(axis=1))
        assert want[np.flatnonzero(got >= 0), got[got >= 0]].all()
        np.testing.assert_array_equal(b.inside_any(pts), got >= 0)
    b = Boxes.from_params([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.3]])
    for pts in (np.full((4, 3), np.nan), np.array([[50.0, 50.0, 0.0], [-50.0, 3.0, 0.0]]),
                np.array([[np.inf, 0.0, 0.0], [3e38, 0.0, 0.0]])):
        assert (b.point_box_index(pts) == -1).all() and not b.inside_any(pts).any()


def test_box_refinement_pieces_give_each_box_the_same_result_on_a_subset():
    """TrackFlow's refinement fits and scores only some boxes; that is exact only while a box's
    fit and cost depend on its own points alone."""
    from flowkit.runtime.neighbours import PointTree
    from flowkit.trackflow.rigid import alignment_costs, refine_motions

    rng = np.random.default_rng(3)
    k = 12
    centres = rng.uniform(-20, 20, (k, 3))
    sizes = rng.integers(3, 60, k)
    seg = np.repeat(np.arange(k), sizes)
    src = centres[seg] + rng.normal(0, 0.6, (len(seg), 3))
    dst = np.vstack([src + [0.3, -0.1, 0.02], rng.uniform(-25, 25, (500, 3))])
    tree = PointTree(dst)
    M0 = np.tile(np.eye(4), (k, 1, 1))
    M0[:, :3, 3] = rng.normal(0, 0.1, (k, 3))
    rotate = rng.random(k) < 0.5
    full_M, full_ok = refine_motions(src, seg, tree, dst, M0, rotate=rotate, vertical=rotate)
    full_cost = alignment_costs(src, seg, tree, full_M)
    pick = rng.random(k) < 0.5
    on = pick[seg]
    sub = (np.cumsum(pick) - 1)[seg[on]]
    M, ok = refine_motions(src[on], sub, tree, dst, M0[pick], rotate=rotate[pick], vertical=rotate[pick])
    np.testing.assert_array_equal(M, full_M[pick])
    np.testing.assert_array_equal(ok, full_ok[pick])
    np.testing.assert_array_equal(alignment_costs(src[on], sub, tree, full_M[pick]), full_cost[pick])


def test_the_detector_shares_its_bev_cells_between_both_clusterings_without_changing_them():
    from flowkit.trackflow.detection import GeometricDetector

    rng = np.random.default_rng(4)
    det = GeometricDetector()
    # Far strips of one car (gaps under 2 x far_gap cells) and a near block.
    strips = [np.c_[rng.uniform(40.0 + 1.6 * i, 40.9 + 1.6 * i, 200), rng.uniform(5, 6.8, 200),
                    rng.uniform(-1.2, 0.2, 200)] for i in range(3)]
    pts = np.vstack(strips + [np.c_[rng.uniform(5, 9, 800), rng.uniform(-1, 1, 800), rng.uniform(-1.5, 0, 800)]])
    cells = det._cells(pts, False)
    grid = cells[1].copy()
    plain, n_plain = det._components(pts, False, cells=cells)
    bridged, n_bridged = det._components(pts, False, bridge=True, cells=cells)
    np.testing.assert_array_equal(cells[1], grid)  # the bridged clustering did not grow the shared grid
    np.testing.assert_array_equal(plain, det._components(pts, False)[0])
    np.testing.assert_array_equal(bridged, det._components(pts, False, bridge=True)[0])
    assert n_bridged < n_plain  # the far strips joined
    assert len({int(v) for v in bridged[:600]}) == 1


def test_oversized_or_broken_boxes_are_rejected():
    pts = np.random.default_rng(0).uniform(-10, 10, (1000, 3))
    huge = np.array([[0, 0, 0, 1e6, 1e6, 2, 0, 1, 2]])
    with pytest.raises(ValueError, match="above 1000 m"):
        TrackFlow(lambda p: huge).predict(pts, pts)
    with pytest.raises(ValueError, match="above 1000 m"):
        Boxes.from_params(huge[:, :7]).point_box_index(pts)
    # A Boxes object from a custom detector gets the same checks as an array.
    for bad, msg in (([[np.nan, 0, 0, 4, 2, 1.5, 0]], "NaN"), ([[0, 0, 0, -4, 2, 1.5, 0]], "non-positive")):
        with pytest.raises(ValueError, match=msg):
            TrackFlow(lambda p, b=bad: Boxes.from_params(b)).predict(pts, pts + [0.1, 0, 0])
    # A 900 m box is allowed and works.
    assert (Boxes.from_params([[0, 0, 0, 900, 900, 50, 0]]).point_box_index(pts) == 0).all()


def test_av2_labels_follow_the_meta_classes():
    from flowkit.eval.metrics import AV2_CATEGORIES, AV2_META_CLASSES
    from flowkit.trackflow.boxes import CYCLIST, LARGE_VEHICLE, UNKNOWN, label_of_class_name

    want = {"CAR": CAR, "OTHER_VEHICLES": LARGE_VEHICLE, "PEDESTRIAN": PEDESTRIAN, "WHEELED_VRU": CYCLIST}
    for name in AV2_CATEGORIES:
        meta = next((m for m, members in AV2_META_CLASSES.items() if name in members), None)
        assert label_of_class_name(name) == want.get(meta, UNKNOWN), name


def test_giou_matrix_matches_a_dense_reference():
    from flowkit.trackflow.tracking import _area, _clip, _hull_area

    rng = np.random.default_rng(3)
    a = Boxes.from_params(np.c_[rng.uniform(-6, 6, (25, 2)), rng.uniform(-0.3, 0.3, 25),
                                rng.uniform(0.5, 5, (25, 3)), rng.uniform(-3, 3, 25)])
    b = a.transformed(yaw_transform(0.05, 0.4, 0.2))
    g = giou_matrix(a, b)
    ca, cb = a.bev_corners(), b.bev_corners()
    for i in range(len(a)):
        for j in range(len(b)):
            if g[i, j] == -1.0:
                continue
            lo = max(a.center[i, 2] - a.size[i, 2] / 2, b.center[j, 2] - b.size[j, 2] / 2)
            hi = min(a.center[i, 2] + a.size[i, 2] / 2, b.center[j, 2] + b.size[j, 2] / 2)
            inter = _area(_clip(ca[i], cb[j])) * max(0.0, hi - lo)
            union = a.volume[i] + b.volume[j] - inter
            zs = [a.center[i, 2] + s * a.size[i, 2] / 2 for s in (-1, 1)] + [b.center[j, 2] + s * b.size[j, 2] / 2 for s in (-1, 1)]
            hull = _hull_area(np.concatenate([ca[i], cb[j]])) * (max(zs) - min(zs))
            assert g[i, j] == pytest.approx(inter / union - (hull - union) / hull, abs=1e-9)
    assert (np.diag(g) > 0).all() and (g < -0.2).any()


def test_quality_benchmark_runs_on_the_val_split(tmp_path, capsys):
    import json

    from scripts import load_script

    bench = load_script("benchmarks/trackflow.py")
    out = tmp_path / "val.json"
    assert bench.main(["quality", "--split", "val", "--sequences", "1", "--frames", "2", "--sim-only",
                       "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert "sim_test" not in doc and "real_pair_a" not in doc
    assert doc["sim_val"]["seeds"] == [1_000_000] and len(doc["sim_val"]["reports"]) == 8
    assert "## sim val split" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        bench.main(["quality", "--out", str(tmp_path)])  # a directory: refused before any work


def test_latency_benchmark_times_pairs_and_a_stream_with_and_without_cluster_members(tmp_path):
    import json

    from scripts import load_script

    bench = load_script("benchmarks/trackflow.py")
    out = tmp_path / "latency.json"
    assert bench.main(["latency", "--runs", "1", "--real", str(tmp_path / "absent.npz"), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [r["detector"] for r in doc["latency"]] == ["geometric"]  # the sim frame only: no real pair here
    rows = doc["stream"]
    assert [(r["detector"], r["cluster_members"]) for r in rows] == [("geometric", True), ("geometric", False)]
    assert all(r["per_frame_ms"] > 0 and r["nearest_neighbour_ms"] > 0 and r["frames"] == 6 for r in rows)


def test_box_refinement_without_vertical_motion_keeps_dz_at_zero():
    from flowkit.runtime.neighbours import PointTree
    from flowkit.trackflow.rigid import refine_motions

    from scenes import ringed_person

    rng = np.random.default_rng(3)
    heights = np.array([0.3, 0.75, 1.2, 1.65])
    src = ringed_person(rng, (5.0, 2.0), heights, per_ring=30, z_noise=0.0)
    dst = ringed_person(rng, (5.12, 2.0), heights - 0.05, per_ring=30, z_noise=0.0)  # rings 5 cm lower on it
    seg = np.zeros(len(src), int)
    start = np.eye(4)[None]
    free, ok = refine_motions(src, seg, PointTree(dst), dst, start, rotate=False)
    flat, ok_flat = refine_motions(src, seg, PointTree(dst), dst, start, rotate=False, vertical=False)
    assert ok[0] and ok_flat[0]
    assert free[0, 2, 3] < -0.03  # a free fit follows the rings down
    assert flat[0, 2, 3] == 0.0 and abs(flat[0, 0, 3] - 0.12) < 0.03


def test_cluster_members_join_the_rest_of_a_box_s_object_but_not_a_long_wall():
    from flowkit.trackflow.pipeline import cloud_clusters, join_clusters

    rng = np.random.default_rng(12)
    car = [8.0, 3.0, 0.8, 4.5, 1.9, 1.6, 0.0]
    pts, ids = scene(rng, [car])
    # A 20 m wall touching a second car's box: one cluster far larger than that box.
    wall = np.column_stack([rng.uniform(-20, 0, 3000), np.full(3000, -6.0), rng.uniform(0.0, 2.5, 3000)])
    xyz = np.concatenate([pts, wall]).astype(np.float64)
    # Boxes shorter than their objects and off their centres, as the learned detector gives them.
    short = Boxes.from_params([[7.0, 3.0, 0.8, 3.2, 1.9, 1.6, 0.0], [-1.0, -6.0, 1.2, 2.0, 1.0, 2.4, 0.0]])
    which = short.point_box_index(xyz, margin=0.2, margin_z=0.1)
    # The car's rows clear of the road (the lowest ones are ground to the ground filter).
    car_rows, wall_rows = np.flatnonzero((ids == 0) & (pts[:, 2] > 0.25)), len(pts) + np.arange(len(wall))
    assert 0.3 < (which[car_rows] == 0).mean() < 0.8  # the short box misses much of the car
    labels = cloud_clusters(xyz)
    joined = join_clusters(labels, xyz, which, short, 0.2)
    assert (joined[car_rows] == 0).all()
    assert (joined[wall_rows] == which[wall_rows]).all()  # the wall is no object of that size
    road = np.flatnonzero(ids == -1)
    assert (joined[road] == which[road]).all()  # the road joins no box
    kept = which >= 0
    np.testing.assert_array_equal(joined[kept], which[kept])  # points in a box stay in it
    # NaN rows are in no cluster; no boxes, or no point in any box, change nothing.
    xyz[:5] = np.nan
    labels = cloud_clusters(xyz)
    assert (labels[:5] == -1).all() and (labels[np.flatnonzero(ids == -1)] == -1).all()
    assert (join_clusters(labels, xyz, np.full(len(xyz), -1), short) == -1).all()
    assert (join_clusters(labels, xyz, which, Boxes.empty()) == which).all()

    # Through TrackFlow: with the short boxes the whole car moves only with cluster membership.
    move = yaw_transform(0.0, 1.0, 0.0)
    pts1, _ = scene(rng, [[9.0, 3.0, 0.8, 4.5, 1.9, 1.6, 0.0]])
    box1 = Boxes.from_params([[8.0, 3.0, 0.8, 3.2, 1.9, 1.6, 0.0]])
    truth = np.zeros((len(pts), 3))
    truth[ids == 0] = rigid_flow(move, pts[ids == 0])
    for on in (False, True):
        tf = TrackFlow(PrecomputedDetector([short[np.array([0])], box1]), cluster_members=on, refine=True)
        err = np.linalg.norm(tf.predict(pts, pts1) - truth, axis=1)[car_rows]
        if on:
            assert np.median(err) < 0.05 and np.percentile(err, 95) < 0.1
        else:
            assert np.percentile(err, 95) > 0.5  # the car's front keeps zero flow
    assert TrackFlow().cluster_members is True
    assert TrackFlow(PrecomputedDetector([short, box1]), refine=True).cluster_members is False


def test_box_refinement_starts_from_the_shift_of_the_box_s_cluster():
    # The box at t+1 sits 1.2 m to the side of the car and is shorter (a partial view), so the box
    # motion is off by more than ICP reaches (and so are "static" and the nearest corner); the mean
    # of the car's cluster moves right.
    rng = np.random.default_rng(13)
    pts, ids = scene(rng, [[8.0, 3.0, 0.8, 4.5, 1.9, 1.6, 0.0]])
    pts1, _ = scene(rng, [[9.4, 3.0, 0.8, 4.5, 1.9, 1.6, 0.0]])
    boxes = [det([8.0, 3.0, 0.8, 4.5, 1.9, 1.6, 0.0]), det([9.4, 4.2, 0.8, 3.5, 1.9, 1.6, 0.0])]
    car = np.flatnonzero((ids == 0) & (pts[:, 2] > 0.25))
    truth = np.array([1.4, 0.0, 0.0])
    errs = {}
    for on in (False, True):
        tf = TrackFlow(PrecomputedDetector(list(boxes)), refine=True, cluster_members=on)
        errs[on] = np.median(np.linalg.norm(tf.predict(pts, pts1)[car] - truth, axis=1))
    assert errs[True] < 0.05 and errs[False] > 0.5, errs
    # The label's speed limit holds for the run from the shift too: a car may not move 1.4 m here.
    tf = TrackFlow(PrecomputedDetector(list(boxes)), refine=True, cluster_members=True, max_speed={CAR: 0.5})
    assert np.abs(tf.predict(pts, pts1)[car]).max() < 1e-6


def test_cluster_members_do_not_depend_on_the_heading_nor_take_a_car_parked_alongside():
    from flowkit.trackflow.pipeline import cloud_clusters, join_clusters

    rng = np.random.default_rng(14)
    # A short box on a car turned by 40 degrees: the cluster's x, y bounds are far wider than the
    # box, its extent along the box's own axes is not.
    yaw = np.radians(40.0)
    c, s_ = np.cos(yaw), np.sin(yaw)
    pts, ids = scene(rng, [[8.0, 3.0, 0.8, 4.5, 1.9, 1.6, yaw]])
    short = Boxes.from_params([[8.0 - 0.65 * c, 3.0 - 0.65 * s_, 0.8, 3.2, 1.9, 1.6, yaw]])
    xyz = pts.astype(np.float64)
    which = short.point_box_index(xyz, margin=0.2, margin_z=0.1)
    car = np.flatnonzero((ids == 0) & (pts[:, 2] > 0.25))
    assert (which[car] == 0).mean() < 0.8
    assert (join_clusters(cloud_clusters(xyz), xyz, which, short, 0.2)[car] == 0).all()

    # A car parked 0.5 m beside a moving one, their points bridged by a few low returns between them.
    moving, parked = [8.0, 3.0, 0.8, 4.5, 1.9, 1.6, 0.0], [8.0, 5.4, 0.8, 4.5, 1.9, 1.6, 0.0]
    pts, ids = scene(rng, [moving, parked])
    bridge = np.column_stack([rng.uniform(6, 10, 200), rng.uniform(3.9, 4.5, 200), rng.uniform(0.3, 0.5, 200)])
    xyz = np.concatenate([pts, bridge]).astype(np.float64)
    labels = cloud_clusters(xyz)
    assert labels[np.flatnonzero(ids == 0)[0]] == labels[np.flatnonzero(ids == 1)[0]]  # one cluster
    box = Boxes.from_params([moving])
    which = box.point_box_index(xyz, margin=0.2, margin_z=0.1)
    joined = join_clusters(labels, xyz, which, box, 0.2)
    assert (joined[np.flatnonzero(ids == 1)] == -1).all()  # twice as wide as the box: no join
