"""Input validation and rigid transforms.

Every public entry point validates user arrays here, so error messages are the
same everywhere and name the argument, its shape and its dtype.
"""
from __future__ import annotations

import numpy as np

_ACCEPTED_KINDS = "fiu"  # float, signed int, unsigned int


def describe(a) -> str:
    """Short 'shape=(..), dtype=..' text for error messages."""
    arr = np.asarray(a) if not isinstance(a, np.ndarray) else a
    return f"shape={tuple(arr.shape)}, dtype={arr.dtype}"


def as_points(x, name: str = "points", *, min_cols: int = 3) -> np.ndarray:
    """Validate an (N, >=3) numeric array-like and return it as an ndarray.

    The array is returned without copying when it already is an ndarray.
    Non-finite values are allowed here; callers decide what to do with them
    (see :func:`finite_rows`).
    """
    try:
        arr = np.asarray(x)
    except Exception as exc:  # ragged lists and similar
        raise TypeError(f"{name} must be an array-like of numbers, got {type(x).__name__}: {exc}") from None
    if arr.dtype.kind not in _ACCEPTED_KINDS:
        raise TypeError(
            f"{name} must hold numbers (float16/32/64 or integers), got {describe(arr)}"
        )
    if arr.ndim != 2 or arr.shape[1] < min_cols:
        raise ValueError(f"{name} must have shape (N, {min_cols}) or (N, >{min_cols}), got {describe(arr)}")
    return arr


def xyz32(points: np.ndarray) -> np.ndarray:
    """First three columns as a C-contiguous float32 (N, 3) array.

    Finite float64 values beyond float32's range (|v| > 3.4e38) become inf, so
    those rows count as non-finite (NaN rows in the flow); the cast does that
    silently because it is documented behaviour, not an accident.
    """
    with np.errstate(over="ignore"):
        return np.ascontiguousarray(points[:, :3], dtype=np.float32)


def finite_rows(xyz: np.ndarray) -> np.ndarray:
    """Boolean mask of rows whose x, y and z are all finite."""
    # Per column and &: ~10x faster than isfinite(xyz).all(axis=1), whose axis reduction is slow for 3 columns.
    return np.isfinite(xyz[:, 0]) & np.isfinite(xyz[:, 1]) & np.isfinite(xyz[:, 2])


def row_norm(v: np.ndarray) -> np.ndarray:
    """Euclidean length of each row of ``v`` (N, 3), in ``v``'s float dtype.

    The same values as ``np.linalg.norm(v, axis=1)`` (which sums each row's squares in
    order, as here), per column instead of by a slow reduction over 3-element rows.
    """
    out = v[:, 0] * v[:, 0]
    out += v[:, 1] * v[:, 1]
    out += v[:, 2] * v[:, 2]
    return np.sqrt(out, out=out)


def finite64(xyz) -> np.ndarray:
    """The rows of ``xyz`` whose x, y and z are finite, as float64 (filtered before the copy)."""
    xyz = np.asarray(xyz)
    ok = finite_rows(xyz)
    return np.asarray(xyz if ok.all() else xyz[ok], dtype=np.float64)


def as_rigid(T, name: str = "ego_motion", *, tol: float = 1e-4) -> np.ndarray:
    """Validate a 4x4 rigid transform and return it as float64.

    The rotation block must be orthonormal with determinant +1 within ``tol``
    and the last row must be 0 0 0 1. Poses stored in float32 are off by ~1e-7,
    far inside 1e-4; a 0.02% scale (2 cm at 100 m) is already rejected.
    """
    try:
        arr = np.asarray(T)
    except Exception:
        raise TypeError(f"{name} must be a 4x4 array, got {type(T).__name__}") from None
    if arr.dtype.kind not in _ACCEPTED_KINDS:
        raise TypeError(f"{name} must be a numeric 4x4 array, got {describe(arr)}")
    if arr.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 rigid transform, got {describe(arr)}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    if np.abs(arr).max() > np.finfo(np.float32).max:
        # Flows are float32: such a transform would turn every row into inf.
        raise ValueError(f"{name} has entries beyond float32's range (largest |value| {np.abs(arr).max():.3g})")
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {arr[3].tolist()}")
    R = arr[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or abs(np.linalg.det(R) - 1.0) > tol:
        raise ValueError(f"{name} rotation block is not orthonormal with det +1 (not a rigid transform)")
    return arr


def _work_dtype(xyz: np.ndarray):
    """float32 stays float32; integer (and float16) points are computed in float64, not truncated."""
    return xyz.dtype if xyz.dtype in (np.float32, np.float64) else np.dtype(np.float64)


def transform(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points; float32 in gives float32, integers give float64."""
    xyz = np.asarray(xyz)
    dt = _work_dtype(xyz)
    x = xyz.astype(dt, copy=False)
    R, t = T[:3, :3].astype(dt), T[:3, 3].astype(dt)
    # Three broadcast multiply-adds per column instead of an (N, 3) @ (3, 3)
    # matmul: BLAS threads cost several times more than the arithmetic here.
    out = np.empty((len(x), 3), dtype=dt)
    for i in range(3):
        out[:, i] = x[:, 0] * R[i, 0] + x[:, 1] * R[i, 1] + x[:, 2] * R[i, 2] + t[i]
    return out


def rigid_flow(T: np.ndarray, xyz: np.ndarray, dtype=None) -> np.ndarray:
    """Flow that a rigid motion T gives each point: ``T p - p``.

    Computed as ``(R - I) p + t`` in float64, whatever the input dtype: the
    subtraction ``T p - p`` in float32 cancels ~1 mm per km of distance from
    the origin. Returned as ``dtype``; by default float32 for float32 input,
    float64 otherwise.
    """
    xyz = np.asarray(xyz)
    T = np.asarray(T, np.float64)
    M = T[:3, :3] - np.eye(3)
    # Column by column: an (N, 3) @ (3, 3) matmul goes through BLAS and took ~6x longer on a
    # real sweep (and spins BLAS threads), while three scaled column sums are plain vector ops.
    cols = [xyz[:, j].astype(np.float64) for j in range(3)]
    flow = np.empty((len(xyz), 3), np.float64)
    # A NaN/inf coordinate gives a non-finite flow row (inf * 0 is NaN), as it
    # should: callers mark those rows invalid, so numpy's warning is noise here.
    with np.errstate(invalid="ignore", over="ignore"):
        for j in range(3):
            f = flow[:, j]
            np.multiply(cols[0], M[j, 0], out=f)
            f += cols[1] * M[j, 1]
            f += cols[2] * M[j, 2]
            f += T[j, 3]
    if dtype is None:
        dtype = np.float32 if xyz.dtype == np.float32 else np.float64
    with np.errstate(over="ignore"):  # beyond float32's range -> inf, like xyz32
        return flow.astype(dtype, copy=False)


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform without a general matrix inverse."""
    out = np.eye(4, dtype=np.float64)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def yaw_transform(yaw: float, tx: float = 0.0, ty: float = 0.0, tz: float = 0.0) -> np.ndarray:
    """4x4 transform rotating by ``yaw`` about z, then translating."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [tx, ty, tz]
    return T
