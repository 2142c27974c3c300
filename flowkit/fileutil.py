"""Atomic file writes: a reader sees the old file or the complete new one, never a partial one.

The data goes to a temporary file in the target's directory (same filesystem,
so ``os.replace`` is an atomic rename), which is then renamed over the target.
``tempfile.mkstemp`` creates files with mode 0600; the file is chmod-ed to
``0o666 & ~umask`` before the rename so the result has the permissions a plain
``open(path, "w")`` would give.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _umask() -> int:
    # os.umask can only be read by setting it; set it back at once.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path, data) -> Path:
    """Write ``path`` atomically; returns it as a Path.

    ``data``: bytes / bytearray / memoryview written as they are, or a callable
    ``data(tmp_path)`` that writes the temporary file itself (for writers that
    want a path, such as ``onnx.save``). The temporary name is
    ``.<name>.<random><suffix>.tmp``: it ends in ``.tmp`` (ignored by git), so a
    writer that appends its own suffix to a path (``np.save``) must be given an
    open file instead. The temporary file is removed when writing fails.
    Parent directories are created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f"{path.suffix}.tmp", dir=path.parent)
    try:
        if callable(data):
            os.close(fd)
            fd = None
            data(tmp)
        elif isinstance(data, (bytes, bytearray, memoryview)):
            with os.fdopen(fd, "wb") as f:
                fd = None
                f.write(data)
        else:
            raise TypeError(f"data must be bytes or a callable writer, got {type(data).__name__}")
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        if fd is not None:
            os.close(fd)
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def atomic_write_fileobj(path, write) -> Path:
    """:func:`atomic_write` for writers that take an open binary file: ``write(fileobj)``.

    The data is flushed and fsync-ed before the rename, so a crash right after
    the call still leaves the complete file on disk.
    """
    def to_file(tmp):
        with open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())

    return atomic_write(path, to_file)


def check_output_path(option: str, value: str | None, *, directory: bool) -> None:
    """Fail before any work when an output path cannot be written as asked (``option`` names it in the error)."""
    if value is None:
        return
    path = Path(value)
    if directory:
        if path.exists() and not path.is_dir():
            raise ValueError(f"{option} {value}: exists and is not a directory")
        return
    if path.is_dir():
        raise ValueError(f"{option} {value}: is a directory; give a file name (in it, or elsewhere)")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{option} {value}: {parent} is not a directory")
