"""flowkit.fileutil.atomic_write: content, permissions, no leftovers on failure."""
from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from flowkit.fileutil import atomic_write

pytestmark = pytest.mark.runtime


def _umask():
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_bytes_and_callable_writers(tmp_path):
    target = tmp_path / "sub" / "a.bin"
    assert atomic_write(target, b"hello") == target
    assert target.read_bytes() == b"hello"
    atomic_write(target, b"again")  # replaces
    assert target.read_bytes() == b"again"
    arr = np.arange(6.0).reshape(2, 3)
    def save(tmp):
        with open(tmp, "wb") as f:  # np.save on a path would append ".npy" to the temporary name
            np.save(f, arr)

    atomic_write(tmp_path / "x.npy", save)
    assert np.array_equal(np.load(tmp_path / "x.npy"), arr)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub", "x.npy"]


def test_permissions_follow_the_umask_not_mkstemp(tmp_path):
    old = os.umask(0o027)
    try:
        atomic_write(tmp_path / "a.bin", b"x")
        assert stat.S_IMODE(os.stat(tmp_path / "a.bin").st_mode) == 0o640
    finally:
        os.umask(old)
    atomic_write(tmp_path / "b.bin", b"x")
    assert stat.S_IMODE(os.stat(tmp_path / "b.bin").st_mode) == 0o666 & ~_umask()


def test_failed_writer_leaves_old_file_and_no_tmp(tmp_path):
    target = tmp_path / "a.bin"
    target.write_bytes(b"old")

    def boom(tmp):
        with open(tmp, "wb") as f:
            f.write(b"partial")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, boom)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]
    with pytest.raises(TypeError, match="bytes or a callable"):
        atomic_write(target, "text")
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_atomic_write_fileobj_writes_through_a_file_object(tmp_path):
    import numpy as np

    from flowkit.fileutil import atomic_write_fileobj

    target = tmp_path / "a.npy"
    atomic_write_fileobj(target, lambda fh: np.save(fh, np.arange(3)))
    assert np.array_equal(np.load(target), np.arange(3))
    assert [p.name for p in tmp_path.iterdir()] == ["a.npy"]  # no temporary left behind
