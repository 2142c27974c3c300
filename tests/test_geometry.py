import numpy as np
import pytest

from flowkit.geometry import as_points, as_rigid, invert_rigid, rigid_flow, transform, yaw_transform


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
