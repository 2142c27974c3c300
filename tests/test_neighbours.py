"""The runtime's nearest-neighbour queries and the bit-for-bit shortcuts of the hot paths."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from flowkit.runtime.geometry import row_norm
from flowkit.runtime.neighbours import PointTree

pytestmark = pytest.mark.runtime


def test_point_tree_gives_scipys_distances_and_misses():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 10, (3000, 3))
    x = rng.uniform(-2, 12, (4000, 3))
    d, j = PointTree(pts).query(x, 0.4)
    d_ref, j_ref = cKDTree(pts).query(x, distance_upper_bound=0.4)
    assert j.dtype == np.int64
    assert np.array_equal(d, d_ref)
    assert np.array_equal(j, j_ref)  # no ties in random float64 clouds
    miss = ~np.isfinite(d)
    assert miss.any() and (~miss).any()
    assert np.all(j[miss] == 3000)


def test_point_tree_keeps_float64_points_and_accepts_float32_queries():
    pts = np.array([[0, 0, 0], [1, 0, 0]], np.float32)
    tree = PointTree(pts)
    assert tree.points.dtype == np.float64 and tree.n == 2
    d, j = tree.query(np.array([[0.9, 0, 0]], np.float32), 1.0)
    assert j.tolist() == [1] and d[0] == pytest.approx(0.1, abs=1e-6)


def test_point_tree_empty_tree_and_empty_query():
    d, j = PointTree(np.zeros((0, 3))).query(np.ones((4, 3)), 1.0)
    assert np.all(np.isinf(d)) and np.all(j == 0)
    d, j = PointTree(np.ones((5, 3))).query(np.zeros((0, 3)), 1.0)
    assert d.shape == (0,) and j.shape == (0,)


def test_point_tree_refuses_a_wrong_shape():
    with pytest.raises(ValueError, match=r"\(M, 3\).*\(4, 2\)"):
        PointTree(np.zeros((4, 2)))


def test_row_norm_equals_numpy_bit_for_bit():
    rng = np.random.default_rng(1)
    for dtype in (np.float32, np.float64):
        v = (rng.normal(size=(5000, 3)) * rng.choice([1e-3, 1.0, 50.0], (5000, 1))).astype(dtype)
        v[7] = [np.nan, 0, 0]
        v[8] = [np.inf, 1, 0]
        out = row_norm(v)
        assert out.dtype == dtype
        assert np.array_equal(out, np.linalg.norm(v, axis=1), equal_nan=True)
