"""Shared numpy preprocessing: range crop, voxelization, features, batching."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from flowkit.runtime import preprocess as pp
from flowkit.runtime.geometry import transform, yaw_transform

pytestmark = pytest.mark.runtime

GRID = pp.Grid(pillar_size=(3.2, 3.2))


def _cloud(n=4000, seed=0, spread=60.0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-spread, spread, (n, 3)).astype(np.float32)
    xyz[:, 2] = rng.uniform(-4, 4, n)
    return xyz


def test_grid_shape_and_validation():
    g = pp.Grid()
    assert (g.nx, g.ny, g.num_cells) == (512, 512, 512 * 512)
    assert pp.Grid.from_dict(g.to_dict()) == g
    with pytest.raises(ValueError, match="whole number"):
        pp.Grid(pillar_size=(0.3, 0.3))
    with pytest.raises(ValueError, match="max > min"):
        pp.Grid(x_range=(1.0, -1.0))


def test_in_range_edges_and_nan():
    g = pp.Grid()
    xyz = np.array([[-51.2, 0, 0], [51.2, 0, 0], [0, 51.1999, 2.999], [0, 0, 3.0], [np.nan, 0, 0], [0, 0, np.inf]],
                   np.float32)
    assert pp.in_range(xyz, g).tolist() == [True, False, True, False, False, False]


def test_voxelize_features_and_indices():
    xyz = _cloud()
    keep = np.random.default_rng(1).random(len(xyz)) > 0.2
    v = pp.voxelize(xyz, GRID, keep)
    expected_rows = np.flatnonzero(pp.in_range(xyz, GRID) & keep)
    assert np.array_equal(np.sort(v.point_index), expected_rows)
    assert v.features.dtype == np.float32 and v.features.shape == (len(expected_rows), 9)
    assert np.array_equal(v.features[:, :3], xyz[v.point_index])
    # CSR: offsets cover all rows, pillars unique and ascending, point_pillars consistent.
    assert v.pillar_offsets[0] == 0 and v.pillar_offsets[-1] == v.num_points
    assert np.all(np.diff(v.pillar_offsets) > 0)
    assert np.all(np.diff(v.pillar_cells) > 0)
    assert np.array_equal(v.point_pillars, np.repeat(np.arange(v.num_pillars), np.diff(v.pillar_offsets)))
    # Every point lies in the cell of its pillar; mean features average to 0; centre offsets within half a pillar.
    pts = v.features[:, :3]
    ix = np.floor((pts[:, 0] - GRID.x_range[0]) / GRID.pillar_size[0]).astype(int)
    iy = np.floor((pts[:, 1] - GRID.y_range[0]) / GRID.pillar_size[1]).astype(int)
    assert np.array_equal(iy * GRID.nx + ix, v.pillar_cells[v.point_pillars])
    sums = np.add.reduceat(v.features[:, 3:6].astype(np.float64), v.pillar_offsets[:-1], axis=0)
    assert np.abs(sums).max() < 1e-3
    assert np.abs(v.features[:, 6:8]).max() <= GRID.pillar_size[0] / 2 + 1e-4
    assert np.allclose(v.features[:, 8], pts[:, 2] - 0.0)


def test_voxelize_empty_and_all_out_of_range():
    for xyz in (np.zeros((0, 3), np.float32), np.full((5, 3), 500.0, np.float32)):
        v = pp.voxelize(xyz, GRID)
        assert v.num_points == 0 and v.num_pillars == 0
        assert v.pillar_offsets.tolist() == [0]


def test_compensate_matches_geometry_transform():
    xyz = _cloud(100)
    T = yaw_transform(0.3, 1.0, -2.0, 0.1)
    assert np.allclose(pp.compensate(xyz, T), transform(T, xyz.astype(np.float64)), atol=1e-4)


def test_prepare_pair_removes_ground_and_times_stages():
    rng = np.random.default_rng(2)
    ground = np.c_[rng.uniform(-40, 40, (3000, 2)), rng.normal(-1.8, 0.02, 3000)].astype(np.float32)
    box = np.c_[rng.uniform(5, 9, (500, 2)), rng.uniform(-1.0, 0.5, 500)].astype(np.float32)
    xyz = np.concatenate([ground, box])
    timings = {}
    pair = pp.prepare_pair(xyz, xyz, GRID, remove_ground=True, timings=timings)
    assert set(timings) == {"compensate", "ground", "voxelize"}
    assert pair.ground_t[:3000].mean() > 0.95 and not pair.ground_t[3000:].any()
    assert not np.isin(pair.t.point_index, np.flatnonzero(pair.ground_t)).any()
    no_ground = pp.prepare_pair(xyz, xyz, GRID, remove_ground=False)
    assert no_ground.t.num_points == len(xyz) and not no_ground.ground_t.any()


def test_collate_shifts_indices():
    pairs = [pp.prepare_pair(_cloud(seed=s), _cloud(seed=s + 10), GRID, remove_ground=False) for s in range(3)]
    batch = pp.collate(pairs)
    assert set(batch) == set(pp.INPUT_NAMES)
    assert len(batch["points_t"]) == sum(p.t.num_points for p in pairs)
    assert batch["pillar_offsets_t"][-1] == len(batch["points_t"])
    assert len(batch["pillar_offsets_t1"]) == sum(p.t1.num_pillars for p in pairs) + 1
    # Pair b's cells live in [b * num_cells, (b + 1) * num_cells).
    second = batch["pillar_cells_t"][pairs[0].t.num_pillars:pairs[0].t.num_pillars + pairs[1].t.num_pillars]
    assert second.min() >= GRID.num_cells and second.max() < 2 * GRID.num_cells
    assert batch["point_pillars_t"].max() == len(batch["pillar_cells_t"]) - 1
    with pytest.raises(ValueError):
        pp.collate([])


def test_extra_columns_are_ignored():
    xyz = _cloud(500)
    with_intensity = np.c_[xyz, np.arange(len(xyz), dtype=np.float32)]
    a = pp.prepare_pair(xyz, xyz, GRID, remove_ground=False).arrays()
    b = pp.prepare_pair(with_intensity, with_intensity.astype(np.float64), GRID, remove_ground=False).arrays()
    assert all(np.array_equal(a[k], b[k]) for k in pp.INPUT_NAMES)


def test_ground_is_found_inside_the_grid_footprint_only():
    """Ground removal runs on the grid's x, y footprint (z kept): same mask there, False outside."""
    from flowkit.runtime.ground import ground_mask

    rng = np.random.default_rng(3)
    ground = np.c_[rng.uniform(-80, 80, (6000, 2)), rng.normal(-1.8, 0.02, 6000)].astype(np.float32)
    box = np.c_[rng.uniform(5, 9, (500, 2)), rng.uniform(-1.0, 0.5, 500)].astype(np.float32)
    xyz = np.concatenate([ground, box, [[np.nan, 0, 0]]]).astype(np.float32)
    pair = pp.prepare_pair(xyz, xyz, GRID, remove_ground=True)
    inside = (np.abs(xyz[:, 0]) < 51.2) & (np.abs(xyz[:, 1]) < 51.2)
    assert np.array_equal(pair.ground_t[inside], ground_mask(xyz[inside]))
    assert not pair.ground_t[~inside].any() and np.array_equal(pair.ground_t, pair.ground_t1)


def test_compensate_is_float64_exact():
    T = yaw_transform(0.05, 1.2, -0.4, 0.02)
    xyz = (_cloud(200) + np.float32(1e4)).astype(np.float32)
    comp = pp.compensate(xyz, T)
    assert comp.dtype == np.float32
    want = transform(T, xyz.astype(np.float64))
    # One float32 rounding of the result (~0.5 mm at 10 km), not the ~1 mm+ of a float32 product.
    assert np.abs(comp - want).max() <= np.spacing(np.float32(1.1e4))


INVALID_ROWS = ([np.nan, 0.0, 0.0], [np.inf, 0.0, 0.0], [0.0, -np.inf, 1.0], [1e39, 0.0, 0.0], [1e300, 0.0, 0.0])


def test_compensate_invalid_rows_give_non_finite_rows_without_warnings():
    T = yaw_transform(0.3, 1.0, -2.0, 0.1)
    xyz = np.vstack([_cloud(50).astype(np.float64), INVALID_ROWS])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        comp, ego = pp._compensate(xyz, T)
    bad = slice(50, None)
    assert not np.isfinite(comp[bad]).all(axis=1).any()
    assert np.array_equal(comp[:50], pp.compensate(xyz[:50], T))
    assert np.isfinite(ego[:50]).all()


def test_predict_with_ego_motion_and_invalid_rows_raises_no_numpy_warning():
    """NaN/inf rows and finite float64 rows beyond float32's range: NaN rows out, silently (docs/runtime.md)."""
    import flowkit

    model = Path(__file__).resolve().parents[1] / "models" / "zeroflow.onnx"
    if not model.exists():
        pytest.skip(f"shipped model not found at {model}")
    est = flowkit.Estimator(model, num_threads=1)
    pc_t = _cloud(3000, spread=40.0).astype(np.float64)
    pc_t[:, 2] = np.random.default_rng(4).uniform(-1.5, 2.0, len(pc_t))
    pc_t1 = pc_t + 0.05
    T = yaw_transform(0.02, 0.8, 0.1)
    clean = est.predict_details(pc_t, pc_t1, ego_motion=T)
    for row in INVALID_ROWS:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            det = est.predict_details(np.vstack([pc_t, [row]]), pc_t1, ego_motion=T)
            flow = est.predict(np.vstack([pc_t, [row]]), np.vstack([pc_t1, [row]]), ego_motion=T)
        for f in (det.flow, det.ego_flow, det.object_flow):
            assert np.isnan(f[-1]).all(), row
        assert np.isnan(flow[-1]).all() and not det.valid[-1]
        # The other rows are what the cloud without the invalid row gives.
        assert np.array_equal(det.flow[:-1], clean.flow) and np.array_equal(flow[:-1], clean.flow), row


@pytest.mark.parametrize("num_cells", [1000, 1 << 16, 262144, 5_000_000])
def test_cell_order_is_a_stable_sort(num_cells):
    from flowkit.runtime.preprocess import _cell_order

    rng = np.random.default_rng(num_cells)
    cells = rng.integers(0, num_cells, 20000).astype(np.int32)
    cells[:50] = cells[0]  # one crowded pillar: its rows must stay in input order
    assert np.array_equal(_cell_order(cells, num_cells), np.argsort(cells, kind="stable"))


def test_parallel_prepare_pair_gives_the_same_inputs():
    # The two clouds voxelized on two threads must give exactly the serial arrays.
    rng = np.random.default_rng(5)
    ground = np.c_[rng.uniform(-40, 40, (3000, 2)), rng.normal(-1.8, 0.02, 3000)].astype(np.float32)
    xyz_t = np.concatenate([ground, _cloud(3000, seed=6)])
    xyz_t1 = np.concatenate([ground[::-1], _cloud(2500, seed=7)])
    T = yaw_transform(0.05, 1.0, 0.2, 0.0)
    serial = pp.prepare_pair(xyz_t, xyz_t1, GRID, ego_motion=T, remove_ground=True)
    parallel = pp.prepare_pair(xyz_t, xyz_t1, GRID, ego_motion=T, remove_ground=True, parallel=True)
    for name, want in serial.arrays().items():
        assert np.array_equal(parallel.arrays()[name], want), name
    for field in ("ground_t", "ground_t1", "in_range_t", "xyz_t", "ego_flow_t"):
        assert np.array_equal(getattr(parallel, field), getattr(serial, field)), field
    assert np.array_equal(parallel.t.point_index, serial.t.point_index)
