"""Ego-motion ICP: accuracy against known poses, real pairs, diagnostics, bad input."""
from __future__ import annotations

import numpy as np
import pytest
from raycast_scene import Box, World, ego_pose, scan, scan_pair

from flowkit.runtime.egomotion import estimate
from flowkit.runtime.geometry import invert_rigid, transform, yaw_transform

pytestmark = pytest.mark.runtime


def _errors(T, truth):
    """Translation error (cm) and rotation error (deg) of T against the truth."""
    D = invert_rigid(truth) @ T
    angle = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return 100 * np.linalg.norm(D[:3, 3]), angle


@pytest.mark.parametrize("seed, speed, yaw_rate", [(0, 10.0, 0.2), (1, 25.0, 0.8), (2, 0.0, 0.0)])
def test_raycast_pairs(seed, speed, yaw_rate):
    # Moving car, bus and walkers in the scene; the ego drives 0 to 2.5 m per frame.
    s0, s1, truth = scan_pair(seed, speed=speed, yaw_rate=yaw_rate)
    T, info = estimate(s0["points"], s1["points"], return_info=True)
    t_err, r_err = _errors(T, truth)
    assert t_err <= 5.0 and r_err <= 0.3, (t_err, r_err)
    assert not info.degenerate and info.inlier_fraction > 0.8


def test_sim_sequence_poses():
    sim = pytest.importorskip("flowkit.sim")
    frames = sim.make_sequence(30, frames=3)
    for f0, f1 in zip(frames[:-1], frames[1:]):
        truth = f0.ego_motion_to(f1)  # inv(pose_t1) @ pose_t
        t_err, r_err = _errors(estimate(f0.points, f1.points), truth)
        assert t_err <= 5.0 and r_err <= 0.3, (t_err, r_err)


def test_init_extends_the_capture_range():
    # 8 m in one frame is beyond what the identity start recovers (about 4.5 m
    # here); a rough constant-velocity guess brings it back into range.
    s0, s1, truth = scan_pair(3, speed=80.0, yaw_rate=0.1)
    guess = yaw_transform(0.0, -7.5, 0.0)  # the ego moves +x, so the world moves -x
    t_err, r_err = _errors(estimate(s0["points"], s1["points"], init=guess), truth)
    assert t_err <= 5.0 and r_err <= 0.3, (t_err, r_err)


def test_corridor_is_flagged_degenerate():
    # Two endless parallel walls: motion along them is unobservable.
    world = World(boxes=[Box((0.0, 6.0), (400.0, 0.5, 5.0)), Box((0.0, -6.0), (400.0, 0.5, 5.0))])
    a = scan(world, ego_pose(0.0, 0.0, 0.0, world), seed=1)
    b = scan(world, ego_pose(1.0, 0.0, 0.0, world), seed=2)
    _, info = estimate(a["points"], b["points"], return_info=True)
    assert info.degenerate
    # An empty flat field: nothing but road.
    field = World(boxes=[])
    a = scan(field, ego_pose(0.0, 0.0, 0.0, field), seed=1)
    b = scan(field, ego_pose(1.0, 0.0, 0.0, field), seed=2)
    _, info = estimate(a["points"], b["points"], return_info=True)
    assert info.degenerate


def test_real_pair_a_is_already_compensated(real_pair_a):
    # Both clouds of pair a are in one frame: the right answer is the identity.
    # The ground was removed, so height, roll and pitch rest on few horizontal
    # surfaces: over 10 subsampling seeds the error is 2.0-8.2 cm (median 4.3),
    # 0.04-0.15 deg, mostly vertical (horizontal at most 2.1 cm).
    for seed in (0, 1):
        T = estimate(real_pair_a["pc0"], real_pair_a["pc1"], seed=seed)
        t_err, r_err = _errors(T, np.eye(4))
        assert t_err <= 8.0 and r_err <= 0.2, (seed, t_err, r_err)
        assert abs(T[0, 3]) <= 0.03 and abs(T[1, 3]) <= 0.03  # the horizontal part is tight


def test_real_pair_b_known_offset(real_pair_b):
    # No poses for pair b, so move pc1 by a known transform K: the estimate
    # must move by exactly K as well.
    pc0, pc1 = real_pair_b["pc0"], real_pair_b["pc1"]
    base = estimate(pc0, pc1)
    assert np.linalg.norm(base[:3, 3]) < 3.0  # at most 30 m/s at 10 Hz
    K = yaw_transform(0.05, 1.5, -0.4, 0.05)
    moved = pc1.copy()
    moved[:, :3] = transform(K, pc1[:, :3].astype(np.float64))
    t_err, r_err = _errors(estimate(pc0, moved), K @ base)
    assert t_err <= 3.0 and r_err <= 0.1, (t_err, r_err)


def test_nan_rows_are_ignored_and_inputs_validated():
    s0, s1, truth = scan_pair(5)
    a = s0["points"].astype(np.float64)
    a[::97] = np.nan
    t_err, _ = _errors(estimate(a, s1["points"]), truth)
    assert t_err <= 5.0
    # Extra columns (intensity) are ignored.
    four = np.c_[s0["points"], np.ones(len(s0["points"]), np.float32)]
    assert np.allclose(estimate(four, s1["points"]), estimate(s0["points"], s1["points"]))

    with pytest.raises(ValueError, match="pc_t1"):
        estimate(s0["points"], np.zeros((10, 2)))
    with pytest.raises(TypeError, match="pc_t"):
        estimate(np.array([["a", "b", "c"]]), s1["points"])
    with pytest.raises(ValueError, match="at least 20"):
        estimate(s0["points"][:5], s1["points"])
    with pytest.raises(ValueError, match="init"):
        estimate(s0["points"], s1["points"], init=np.ones((4, 4)))
    with pytest.raises(ValueError, match="init"):
        estimate(s0["points"], s1["points"], init=np.eye(3))


def test_map_coordinates_and_init_round_trip():
    # The same pair given in map coordinates (far from the origin) must give
    # the same motion expressed in those coordinates: T_map = S T S^-1.
    s0, s1, truth = scan_pair(6)
    offset = np.array([4.0e5, 5.0e6, 30.0])
    S = np.eye(4)
    S[:3, 3] = offset
    T_map = estimate(s0["points"].astype(np.float64) + offset, s1["points"].astype(np.float64) + offset)
    t_err, r_err = _errors(invert_rigid(S) @ T_map @ S, truth)
    assert t_err <= 5.0 and r_err <= 0.3, (t_err, r_err)
    # Starting at the answer stays at the answer.
    t_err, r_err = _errors(estimate(s0["points"], s1["points"], init=truth), truth)
    assert t_err <= 5.0 and r_err <= 0.3, (t_err, r_err)


def _with_row(points, row):
    return np.vstack([np.asarray(points, np.float64)[:, :3], [row]])


@pytest.mark.parametrize("row", [[1e10, 0.0, 0.0], [float(np.finfo("f4").max), 0.0, 0.0], [0.0, -3e8, 5e9]])
def test_one_far_finite_row_does_not_move_the_estimate(row):
    # One far but finite point used to drag the (mean) centring point and the
    # voxel grid with it: >100 m of error from a single row.
    s0, s1, truth = scan_pair(5)
    want = estimate(s0["points"], s1["points"])
    for a, b in ((_with_row(s0["points"], row), s1["points"]), (s0["points"], _with_row(s1["points"], row))):
        T = estimate(a, b)
        assert np.abs(T - want).max() <= 0.01
        t_err, r_err = _errors(T, truth)
        assert t_err <= 5.0 and r_err <= 0.3, (row, t_err, r_err)


def test_rows_beyond_float32_range_are_ignored_like_nan_rows():
    # float64 rows the runtime's float32 copy turns into inf are invalid rows
    # there; here they crashed the normal estimation with an IndexError.
    s0, s1, _ = scan_pair(5)
    want = estimate(s0["points"], s1["points"])
    for row in ([1e300, 0.0, 0.0], [0.0, 0.0, -1e39], [np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0]):
        got = estimate(_with_row(s0["points"], row), _with_row(s1["points"], row))
        assert np.abs(got - want).max() <= 1e-9, row


def test_real_pair_with_a_far_outlier_recovers_a_known_motion(real_pair_a):
    p0 = real_pair_a["pc0"][::4, :3].astype(np.float64)
    K = yaw_transform(0.02, 0.8, 0.1, 0.0)
    p1 = transform(K, p0)
    for bad in ([1e10, 0.0, 0.0], [float(np.finfo("f4").max), 0.0, 0.0]):
        t_err, r_err = _errors(estimate(_with_row(p0, bad), p1), K)
        assert t_err <= 3.0 and r_err <= 0.05, (bad, t_err, r_err)


def test_max_range_is_validated_and_applies_around_the_median():
    s0, s1, truth = scan_pair(5)
    for bad in (0, -5.0, np.nan, np.inf, "1000", True, None):
        with pytest.raises(ValueError, match="max_range"):
            estimate(s0["points"], s1["points"], max_range=bad)
    # Nothing but the points within 1 cm of the median: too few to work with, a clear error.
    with pytest.raises(ValueError, match="at least 20 valid points.*max_range"):
        estimate(s0["points"], s1["points"], max_range=0.01)
    # In map coordinates the box follows the cloud (its median), not the origin.
    offset = np.array([4.0e5, 5.0e6, 30.0])
    S = np.eye(4)
    S[:3, 3] = offset
    T_map = estimate(s0["points"].astype(np.float64) + offset, s1["points"].astype(np.float64) + offset,
                     max_range=200.0)
    t_err, r_err = _errors(invert_rigid(S) @ T_map @ S, truth)
    assert t_err <= 5.0 and r_err <= 0.3, (t_err, r_err)


def test_the_library_comparison_runs_with_every_method(capsys):
    pytest.importorskip("kiss_icp")
    pytest.importorskip("small_gicp")
    from scripts import load_script

    assert load_script("benchmarks/egomotion_libraries.py").main(["--sequences", "1", "--frames", "2"]) == 0
    out = capsys.readouterr().out
    for row in ("| flowkit.runtime.egomotion | ", "| small_gicp | ", "| kiss-icp | "):
        assert row in out
    flowkit_row = next(line for line in out.splitlines() if line.startswith("| flowkit.runtime.egomotion"))
    assert float(flowkit_row.split(" | ")[1].split(" / ")[0]) < 0.1  # metres, on a sim pair
