import numpy as np
import pytest

from flowkit.runtime.geometry import as_points, as_rigid, invert_rigid, rigid_flow, transform, yaw_transform

pytestmark = pytest.mark.runtime


def test_as_points_accepts_float_kinds_and_extra_columns():
    for dt in (np.float16, np.float32, np.float64):
        a = as_points(np.zeros((5, 4), dtype=dt), "pc")
        assert a.shape == (5, 4)


@pytest.mark.parametrize("bad", [np.zeros((5, 2)), np.zeros(5), np.zeros((2, 5, 3))])
def test_as_points_rejects_shapes_with_name(bad):
    with pytest.raises(ValueError, match=r"pc_t must have shape \(N, 3\).*shape="):
        as_points(bad, "pc_t")


def test_as_points_rejects_non_numeric():
    with pytest.raises(TypeError, match="pc_t1 must hold numbers.*dtype="):
        as_points(np.array([["a", "b", "c"]]), "pc_t1")
    with pytest.raises(TypeError, match="pc_t1"):
        as_points(np.zeros((3, 3), dtype=bool), "pc_t1")


def test_as_rigid_checks():
    T = yaw_transform(0.3, 1, 2, 3)
    assert np.allclose(as_rigid(T), T)
    with pytest.raises(ValueError, match="ego_motion must be a 4x4"):
        as_rigid(np.eye(3))
    bad = T.copy()
    bad[:3, :3] *= 2
    with pytest.raises(ValueError, match="not orthonormal"):
        as_rigid(bad)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="det"):
        as_rigid(mirror)
    nan = T.copy()
    nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        as_rigid(nan)


def test_transform_and_inverse_roundtrip():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(100, 3))
    T = yaw_transform(1.1, 3, -2, 0.5)
    q = transform(T, p)
    assert np.allclose(transform(invert_rigid(T), q), p)
    assert np.allclose(rigid_flow(T, p), q - p)


def test_transform_of_integer_points_is_not_truncated():
    T = yaw_transform(0.3, 0.25, -0.5, 0.1)
    p = np.array([[10, 0, 0], [0, 7, 1]], np.int32)
    want = transform(T, p.astype(np.float64))
    assert transform(T, p).dtype == np.float64 and np.allclose(transform(T, p), want)
    assert np.allclose(rigid_flow(T, p), want - p)


def test_rigid_flow_is_float64_exact_and_keeps_float32():
    T = yaw_transform(0.05, 1.2, -0.4, 0.02)
    p = np.random.default_rng(1).uniform(-40, 40, (500, 3)) + [1e5, 0, 0]
    exact = p @ T[:3, :3].T + T[:3, 3] - p
    assert np.abs(rigid_flow(T, p) - exact).max() < 1e-8
    f32 = rigid_flow(T, p.astype(np.float32))
    assert f32.dtype == np.float32
    p32 = p.astype(np.float32).astype(np.float64)
    assert np.abs(f32 - (p32 @ T[:3, :3].T + T[:3, 3] - p32)).max() < 1e-3  # float32 rounding of ~5 km only


def test_as_rigid_tolerance_rejects_small_scales_and_keeps_float32_poses():
    S = np.eye(4)
    S[:3, :3] *= 1.0002
    with pytest.raises(ValueError, match="not orthonormal"):
        as_rigid(S)
    T32 = yaw_transform(0.7, 100.0, -50.0, 1.0).astype(np.float32)
    assert np.allclose(as_rigid(T32), T32)


def test_finite_rows_and_xyz32_overflow():
    from flowkit.runtime.geometry import finite_rows, xyz32

    a = np.zeros((4, 4))
    a[1, 0], a[2, 2], a[3, 3] = np.nan, 1e39, np.inf  # column 3 (intensity) is not looked at
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        x = xyz32(a)
    assert finite_rows(x).tolist() == [True, False, False, True]


def test_rigid_flow_of_invalid_rows_is_non_finite_without_warnings():
    import warnings

    T = yaw_transform(3.1, 1.0, 2.0, 0.5)
    xyz = np.array([[1.0, 2.0, 3.0], [np.nan, 0, 0], [np.inf, 0, 0], [0, -np.inf, 1], [1e39, 0, 0],
                    [1.7e308, 1.7e308, 1.7e308]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f64 = rigid_flow(T, xyz)
        f32 = rigid_flow(T, xyz, dtype=np.float32)
    assert np.allclose(f64[0], transform(T, xyz[:1])[0] - xyz[0])
    assert not np.isfinite(f64[1:4]).all(axis=1).any() and not np.isfinite(f64[5]).all()
    assert not np.isfinite(f32[1:]).all(axis=1).any()  # 1e39 * (R - I) is beyond float32 too


def test_finite64_keeps_the_finite_rows_as_float64():
    from flowkit.runtime.geometry import finite64

    xyz = np.array([[1, 2, 3], [np.nan, 0, 0], [0, np.inf, 0], [4, 5, 6]], np.float32)
    out = finite64(xyz)
    assert out.dtype == np.float64 and np.array_equal(out, [[1, 2, 3], [4, 5, 6]])
    assert np.array_equal(finite64(xyz[[0, 3]]), out) and finite64(np.zeros((0, 3))).shape == (0, 3)
