"""Ground removal: accuracy on ray-cast scenes with exact labels, and the real pairs."""
from __future__ import annotations

import numpy as np
import pytest
from raycast_scene import World, ego_pose, scan, street_world

from flowkit.runtime.ground import GroundConfig, ground_mask

pytestmark = pytest.mark.runtime


def _scores(mask, truth):
    tp = (mask & truth).sum()
    return tp / max(mask.sum(), 1), tp / max(truth.sum(), 1), mask[~truth].mean()


@pytest.fixture(scope="module")
def street_scans():
    out = []
    for seed in (0, 1):
        world = street_world(seed)
        out.append(scan(world, ego_pose(seed * 3.0, 0.5, 0.1 * seed, world), seed=seed))
    return out


def test_raw_sweep_precision_recall(street_scans):
    for s in street_scans:
        precision, recall, false_ground = _scores(ground_mask(s["points"]), s["is_ground"])
        assert precision >= 0.97, precision
        assert recall >= 0.97, recall
        assert false_ground <= 0.03, false_ground  # object points called ground


def test_ground_removed_cloud_is_left_alone(street_scans):
    # Published scene-flow clouds often come with the ground already removed;
    # then the lowest points are object bottoms and must not be called ground.
    for s in street_scans:
        objects = s["points"][~s["is_ground"]]
        assert ground_mask(objects).mean() <= 0.01


def test_slope_and_sensor_frame():
    world = street_world(3)
    world.slope = (0.08, -0.05)  # 8 % grade plus cross-fall
    s = scan(world, ego_pose(0.0, 0.0, 0.0, world), seed=3)
    m = ground_mask(s["points"])
    precision, recall, _ = _scores(m, s["is_ground"])
    assert precision >= 0.95 and recall >= 0.93, (precision, recall)
    # The filter makes no assumption about where z = 0 is (sensor frame vs ego frame).
    lowered = s["points"] - np.float32([0.0, 0.0, 1.8])
    assert (ground_mask(lowered) == m).mean() >= 0.999


def test_flat_plate_above_ground_is_not_ground():
    # A roof-like plate 2.6 m up is flat but far above the surrounding road.
    world = World(slope=(0.0, 0.0), wave=0.0, boxes=street_world(0).boxes)
    s = scan(world, ego_pose(-20.0, 0.0, 0.0, world), seed=5)
    roof = s["box"] == 3
    assert roof.sum() > 20
    assert ground_mask(s["points"])[roof].mean() <= 0.05


def test_real_pair_a_is_already_ground_free(real_pair_a):
    pc, classes = real_pair_a["pc0"], real_pair_a["classes"]
    m = ground_mask(pc)
    assert m.mean() <= 0.03, m.mean()
    assert m[classes >= 0].mean() <= 0.06, m[classes >= 0].mean()
    moving = np.linalg.norm(real_pair_a["flow"], axis=1) > 0.05
    assert m[moving].mean() <= 0.06, m[moving].mean()


def test_real_pair_b(real_pair_b):
    # Pair b, too, carries no road surface (inspected in BEV and side views).
    assert ground_mask(real_pair_b["pc0"]).mean() <= 0.03


def test_bad_rows_and_inputs():
    assert ground_mask(np.zeros((0, 3))).shape == (0,)
    one = ground_mask(np.zeros((1, 3), np.float32))
    assert one.shape == (1,) and one.dtype == bool
    assert not ground_mask(np.full((5, 3), np.nan)).any()

    world = street_world(0)
    s = scan(world, ego_pose(0.0, 0.0, 0.0, world), seed=0)
    pts = s["points"].astype(np.float64)
    ref = ground_mask(pts)
    bad = pts.copy()
    bad[::50, 2] = np.nan
    bad[1::50, 0] = np.inf
    bad[2::50, :2] = 1e9  # far outside the raster bound: never ground, no huge raster
    m = ground_mask(bad)
    broken = np.zeros(len(pts), bool)
    broken[::50] = broken[1::50] = broken[2::50] = True
    assert not m[broken].any()
    assert (m[~broken] == ref[~broken]).mean() >= 0.995
    # Extra columns (intensity) are ignored; float16 input works.
    four = np.c_[pts, np.ones(len(pts))]
    assert (ground_mask(four) == ref).all()
    assert (ground_mask(pts.astype(np.float16)) == ref).mean() >= 0.98


def test_config_is_used():
    world = street_world(0)
    s = scan(world, ego_pose(0.0, 0.0, 0.0, world), seed=0)
    loose = ground_mask(s["points"], GroundConfig(max_height=1.0))
    strict = ground_mask(s["points"])
    assert loose.sum() > strict.sum()


# Measured on seeds 20-25 (not used for tuning): vlp16 P 0.955-0.98, R 0.97-0.99,
# objects called ground 0.6-7.2 % (the lower-body ring of a car near the
# sensor or far away, where 16 beams leave it the only ring); vlp32 P 0.98-0.99,
# R 0.95-0.99, objects 0.4-1.1 %. With the true ground removed first, up to
# 2.3 % (vlp16) and 0.0 % (vlp32) of the remaining points are flagged.
@pytest.mark.parametrize("sensor, min_precision, min_recall, max_objects, max_left",
                         [("vlp16", 0.94, 0.93, 0.09, 0.035), ("vlp32", 0.97, 0.93, 0.02, 0.01)])
def test_sim_world(sensor, min_precision, min_recall, max_objects, max_left):
    sim = pytest.importorskip("flowkit.sim")
    for seed in (20, 21):
        f = sim.make_sequence(seed, frames=1, sensor=sensor)[0]
        g = f.is_ground
        m = ground_mask(f.xyz)
        precision, recall, _ = _scores(m, g)
        objects = (f.classes >= 0) & ~g
        assert precision >= min_precision, precision
        assert recall >= min_recall, recall
        assert m[objects].mean() <= max_objects, m[objects].mean()
        assert ground_mask(f.xyz[~g]).mean() <= max_left


def test_runtime_path_needs_numpy_only():
    # ground_mask runs inside every predict; it must not pull in scipy (or torch).
    import subprocess
    import sys

    code = ("import sys, numpy as np; from flowkit.runtime.ground import ground_mask; import flowkit.runtime.egomotion; "
            "ground_mask(np.random.default_rng(0).normal(size=(1000, 3))); "
            "bad = [m for m in ('scipy', 'torch') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_scaled_config_for_a_tabletop_depth_camera():
    sim = pytest.importorskip("flowkit.sim")
    f = sim.make_sequence(10, frames=1, sensor="depth_camera", scene="tabletop")[0]
    g = f.is_ground  # the table top
    assert not ground_mask(f.xyz).any()  # street-sized cells see one flat patch: too small to trust
    m = ground_mask(f.xyz, GroundConfig().scaled(0.1))
    precision, recall, false_ground = _scores(m, g)
    assert precision >= 0.97 and recall >= 0.95 and false_ground <= 0.01, (precision, recall, false_ground)
    with pytest.raises(ValueError, match="factor"):
        GroundConfig().scaled(0)


def test_oversized_raster_is_refused():
    pts = np.array([[-250.0, -250.0, 0.0], [250.0, 250.0, 0.0]] * 10)
    with pytest.raises(ValueError, match="raster"):
        ground_mask(pts, GroundConfig(cell=0.05))
    assert not ground_mask(pts).any()  # the default cells are fine


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match=r"xyz.*shape=\(4, 2\)"):
        ground_mask(np.zeros((4, 2)))
    with pytest.raises(TypeError, match="xyz"):
        ground_mask(np.array([["a", "b", "c"]]))
    assert ground_mask([[0.0, 0.0, 0.0]]).shape == (1,)  # lists are fine


def _multipath_arc(points, rng, centre=(3.0, -7.0), below=1.3, n=9):
    """A short arc of returns ``below`` metres under the road, as a beam reflected off a car or a
    window puts there."""
    a = np.arctan2(centre[1], centre[0]) + np.linspace(0.0, 0.04, n)
    r = np.hypot(*centre)
    near = np.linalg.norm(points[:, :2] - np.asarray(centre), axis=1) < 3.0
    z = np.median(points[near, 2]) - below
    arc = np.column_stack([r * np.cos(a), r * np.sin(a), z + rng.normal(0, 0.005, n)])
    return np.vstack([points[:, :3], arc.astype(points.dtype)])


def test_multipath_below_the_road_does_not_reject_the_road_around_it(street_scans):
    s = street_scans[0]
    pts = _multipath_arc(s["points"], np.random.default_rng(0))
    truth = np.r_[s["is_ground"], np.zeros(len(pts) - len(s["points"]), bool)]
    around = np.linalg.norm(pts[:, :2] - [3.0, -7.0], axis=1) < 10.0
    road = around & truth
    assert road.sum() > 500
    assert ground_mask(pts)[road].mean() >= 0.95
    # Without the pit filter the one arc is the "lowest surface seen" for a block of road.
    assert ground_mask(pts, GroundConfig(pit_depth=0.0))[road].mean() < 0.9


def test_real_clips_road_is_found():
    # Label-free (flowkit.eval.real_checks.ground_check): frame 0 of KITTI raw 0002 has a multipath
    # arc under the road that made the filter drop a 10 m block of it.
    from flowkit.data.locations import real_clips_dir
    from flowkit.eval.real_checks import ground_check

    path = real_clips_dir() / "kitti_raw_0002_3frames.npz"
    if not path.exists():
        pytest.skip(f"real clip not found at {path}")
    with np.load(path) as d:
        p = d["points_0"]
    r = ground_check(ground_mask, p)
    assert r["road"] > 20_000
    assert r["road_recall"] >= 0.97, r
    assert r["vertical_flagged"] <= 0.05, r
    assert ground_check(lambda x: ground_mask(x, GroundConfig(pit_depth=0.0)), p)["road_recall"] < 0.9


def test_fill_pits_matches_a_nanmedian_reference():
    from flowkit.runtime.ground import _fill_pits

    rng = np.random.default_rng(3)
    low = rng.normal(0, 0.2, (60, 70))
    low[rng.random(low.shape) < 0.4] = np.inf  # unseen cells
    pits = rng.random(low.shape) < 0.05
    low[pits] -= rng.uniform(0.3, 2.0, pits.sum())
    out = _fill_pits(low, 0.5)
    ref = low.copy()
    pad = np.pad(low, 1, constant_values=np.inf)
    for r, c in zip(*np.nonzero(np.isfinite(low))):
        nb = np.delete(pad[r:r + 3, c:c + 3].reshape(-1), 4)
        seen = nb[np.isfinite(nb)]
        if len(seen) >= 3:
            med = np.median(seen)
            if low[r, c] < med - 0.5:
                ref[r, c] = med
    assert (out != low).sum() > 10  # pits were raised
    assert np.array_equal(out, ref)
