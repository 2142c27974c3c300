"""Point-cloud readers and writers, and the on-disk sequence format.

``read_points(path)`` picks the reader by extension: .npy, .npz, KITTI .bin,
.pcd (ascii, binary, binary_compressed), .ply (ascii, binary little/big
endian), Argoverse 2 lidar .feather (needs pyarrow), .txt/.xyz/.csv (one point
per line). It returns an (N, 3) or (N, 4) float32 array: x, y, z and, when the
file has it, intensity.

``write_points(path, points)`` writes the same formats (except .feather and
.npz). Sequences (see docs/data_format.md) are one .npz per frame plus
``manifest.json``; every file is written to a temporary name first and then
renamed, so an interrupted write never leaves a half file under the real name.
"""
from __future__ import annotations

import json
import struct
import warnings
from pathlib import Path

import numpy as np

from flowkit.data.frame import INTENSITY_NAMES, LABEL_FIELDS, Frame
from flowkit.fileutil import atomic_write_fileobj
from flowkit.runtime.geometry import as_points

FORMAT_NAME = "flowkit-sequence"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"


# ---------------------------------------------------------------------------------------------
# helpers

def _load_npz(path: Path) -> dict:
    """All arrays of an .npz file (no pickles); a ValueError naming the file if it is unreadable."""
    try:
        with np.load(path, allow_pickle=False) as d:
            return {k: d[k] for k in d.files}
    except Exception as exc:
        raise ValueError(f"{path}: not a readable .npz file ({exc})") from None


def _count(path, what: str, text) -> int:
    """A non-negative whole number from a file header, or a ValueError naming the file and the entry."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {what} must be a whole number, got {text!r}") from None
    if value < 0:
        raise ValueError(f"{path}: {what} must not be negative, got {value}")
    return value


def _existing(path) -> Path:
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a directory, not a file")
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    return path




def _columns(path, names, columns) -> np.ndarray:
    """Stack x, y, z (+ intensity when present) from named columns into float32."""
    lower = [n.lower() for n in names]
    for axis in "xyz":
        if axis not in lower:
            raise ValueError(f"{path}: no '{axis}' field (fields: {list(names)})")
    order = [lower.index(a) for a in "xyz"]
    for cand in INTENSITY_NAMES:
        if cand in lower:
            order.append(lower.index(cand))
            break
    return np.column_stack([np.asarray(columns[i], dtype=np.float32) for i in order])


# ---------------------------------------------------------------------------------------------
# read_points

def read_points(path, key: str | None = None) -> np.ndarray:
    """Read a point cloud file into an (N, 3) or (N, 4) float32 array (x, y, z[, intensity]).

    ``key`` selects the array inside an .npz (default: "points", then "pc0",
    then the only array). Missing files raise FileNotFoundError; malformed
    ones raise ValueError naming the file and the problem.
    """
    path = _existing(path)
    ext = path.suffix.lower()
    readers = {".npy": _read_npy, ".npz": lambda p: _read_npz(p, key), ".bin": _read_kitti_bin,
               ".pcd": _read_pcd, ".ply": _read_ply, ".feather": _read_feather,
               ".txt": _read_text, ".xyz": _read_text, ".csv": _read_text}
    if ext not in readers:
        raise ValueError(f"{path}: unsupported extension {ext!r}; supported: {sorted(readers)}")
    try:
        pts = readers[ext](path)
    except (ImportError, OSError):
        raise
    except ValueError as exc:
        if str(path) in str(exc):
            raise
        raise ValueError(f"{path}: {exc}") from None
    except Exception as exc:  # a malformed file found a gap in the checks: still name the file, never crash
        raise ValueError(f"{path}: malformed {ext} file ({type(exc).__name__}: {exc})") from None
    return _check_points(path, pts)


def _check_points(path, pts) -> np.ndarray:
    try:
        pts = as_points(pts, f"points in {path}")
    except TypeError as exc:
        raise ValueError(str(exc)) from None
    return np.ascontiguousarray(pts[:, :4] if pts.shape[1] > 4 else pts, dtype=np.float32)


def _read_npy(path):
    try:
        return np.load(path, allow_pickle=False)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable .npy file ({exc})") from None


def _read_npz(path, key):
    try:
        with np.load(path, allow_pickle=False) as d:
            names = d.files
            if key is None:
                key = next((k for k in ("points", "pc0") if k in names), names[0] if len(names) == 1 else None)
                if key is None:
                    raise ValueError(f"{path}: several arrays {names}; pass key=")
            if key not in names:
                raise ValueError(f"{path}: no array {key!r} (arrays: {names})")
            return d[key]
    except ValueError:
        raise
    except Exception as exc:
        raise ValueError(f"{path}: not a readable .npz file ({exc})") from None


def _read_kitti_bin(path):
    raw = path.read_bytes()
    if len(raw) % 16:
        raise ValueError(f"{path}: KITTI .bin size {len(raw)} bytes is not a multiple of 16 (float32 x, y, z, intensity)")
    return np.frombuffer(raw, dtype="<f4").reshape(-1, 4)


def _read_text(path):
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # numpy's "input contained no data"
            arr = np.loadtxt(path, delimiter="," if path.suffix.lower() == ".csv" else None, ndmin=2, comments="#")
    except Exception as exc:
        raise ValueError(f"{path}: not a table of numbers ({exc})") from None
    # A file with no rows is an empty cloud, as an empty .npy is.
    return arr if arr.size else np.zeros((0, 3), np.float32)


def _read_feather(path):
    try:
        import pyarrow.feather as feather
    except ImportError:
        raise ImportError("reading .feather needs pyarrow: pip install 'flowkit[io]'") from None
    try:
        table = feather.read_table(path)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable Arrow/feather file ({exc})") from None
    names = table.column_names
    return _columns(path, names, [table.column(n).to_numpy() for n in names])


# --- PCD -------------------------------------------------------------------------------------

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _read_pcd(path):
    raw = path.read_bytes()
    header, offset = {}, 0
    while True:
        end = raw.find(b"\n", offset)
        if end < 0:
            raise ValueError(f"{path}: PCD header has no DATA line")
        line = raw[offset:end].decode("ascii", "replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        name, _, value = line.partition(" ")
        header[name.upper()] = value.split()
        if name.upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if not header.get(key):
            raise ValueError(f"{path}: PCD header has no {key} line (or it is empty)")
    fields, types = header["FIELDS"], header["TYPE"]
    sizes = [_count(path, "PCD SIZE", s) for s in header["SIZE"]]
    counts = [_count(path, "PCD COUNT", c) for c in header.get("COUNT") or ["1"] * len(fields)]
    if "POINTS" in header:
        n = _count(path, "PCD POINTS", (header["POINTS"] or [""])[0])
    elif header.get("WIDTH") and header.get("HEIGHT"):
        n = _count(path, "PCD WIDTH", header["WIDTH"][0]) * _count(path, "PCD HEIGHT", header["HEIGHT"][0])
    else:
        raise ValueError(f"{path}: PCD header has neither POINTS nor WIDTH and HEIGHT")
    data = header["DATA"][0].lower()
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise ValueError(f"{path}: PCD FIELDS/SIZE/TYPE/COUNT lengths differ")
    try:
        dtypes = [_PCD_TYPES[(t.upper(), s)] for t, s in zip(types, sizes)]
    except KeyError:
        raise ValueError(f"{path}: unsupported PCD TYPE/SIZE {list(zip(types, sizes))}") from None
    # One column per scalar; multi-count fields (e.g. FPFH histograms) get suffixed names.
    names, cols_dtype = [], []
    for f, dt, c in zip(fields, dtypes, counts):
        for j in range(c):
            names.append(f if c == 1 else f"{f}_{j}")
            cols_dtype.append(dt)
    body = raw[offset:]
    if data == "ascii":
        try:
            text = body.decode("ascii").split()
            values = np.array(text, dtype=np.float64)
        except (UnicodeDecodeError, ValueError) as exc:
            raise ValueError(f"{path}: bad PCD ascii data ({exc})") from None
        if values.size != n * len(names):
            raise ValueError(f"{path}: PCD ascii data has {values.size} values, header says {n} points x {len(names)} fields")
        table = values.reshape(n, len(names))
        cols = [table[:, i] for i in range(len(names))]
    elif data == "binary":
        rec = np.dtype([(f"c{i}", "<" + dt) for i, dt in enumerate(cols_dtype)])
        if len(body) < n * rec.itemsize:
            raise ValueError(f"{path}: PCD binary data is {len(body)} bytes, header needs {n * rec.itemsize} (truncated?)")
        arr = np.frombuffer(body, dtype=rec, count=n)
        cols = [arr[f"c{i}"] for i in range(len(names))]
    elif data == "binary_compressed":
        if len(body) < 8:
            raise ValueError(f"{path}: PCD binary_compressed data is truncated")
        csize, usize = struct.unpack("<II", body[:8])
        if len(body) < 8 + csize:
            raise ValueError(f"{path}: PCD compressed block is {len(body) - 8} bytes, header says {csize}")
        # Check the claimed sizes before allocating: a short file must not make us reserve gigabytes.
        need = n * sum(np.dtype(dt).itemsize for dt in cols_dtype)
        if usize != need:
            raise ValueError(f"{path}: PCD uncompressed size {usize} does not match {n} points of the declared fields "
                             f"({need} bytes)")
        if usize > _LZF_MAX_RATIO * csize:
            raise ValueError(f"{path}: PCD compressed block of {csize} bytes cannot hold {usize} bytes of LZF data")
        flat = _lzf(body[8:8 + csize], usize, path)
        # Compressed PCD stores the data column by column (structure of arrays).
        cols, pos = [], 0
        for dt in cols_dtype:
            d = np.dtype("<" + dt)
            cols.append(np.frombuffer(flat, dtype=d, count=n, offset=pos))
            pos += n * d.itemsize
    else:
        raise ValueError(f"{path}: unsupported PCD DATA {data!r} (ascii, binary, binary_compressed)")
    return _columns(path, names, cols)


# LZF's densest code: a 3-byte back reference repeats up to 264 bytes (a 2-byte one at most 8), so a
# block expands at most 88-fold.
_LZF_MAX_RATIO = 88


def _lzf(src: bytes, size: int, path):
    """LZF-decompress a PCD block with the liblzf C library (python-neo-lzf, ``flowkit[io]``) when it is
    installed, the pure-Python decoder below otherwise (benchmarks/io_libraries.py compares them)."""
    try:
        import lzf
    except ImportError:
        return _lzf_decompress(src, size, path)
    try:
        out = lzf.decompress(src, size)
    except ValueError:
        out = None
    if out is None or len(out) != size:
        raise ValueError(f"{path}: corrupt LZF data in PCD binary_compressed block (not {size} bytes)")
    return out


def _lzf_decompress(src: bytes, size: int, path) -> bytearray:
    """LZF (liblzf) decompression, as used by PCD binary_compressed."""
    out = bytearray(size)
    i = o = 0
    n = len(src)
    try:
        while i < n:
            ctrl = src[i]
            i += 1
            if ctrl < 32:  # literal run of ctrl + 1 bytes
                length = ctrl + 1
                if i + length > n or o + length > size:
                    raise IndexError
                out[o:o + length] = src[i:i + length]
                i += length
                o += length
            else:  # back reference
                length = ctrl >> 5
                if length == 7:
                    length += src[i]
                    i += 1
                ref = o - ((ctrl & 0x1F) << 8) - src[i] - 1
                i += 1
                length += 2
                if ref < 0 or o + length > size:
                    raise IndexError
                for _ in range(length):  # may overlap, so byte by byte
                    out[o] = out[ref]
                    o += 1
                    ref += 1
    except IndexError:
        raise ValueError(f"{path}: corrupt LZF data in PCD binary_compressed block") from None
    if o != size:
        raise ValueError(f"{path}: LZF block decompressed to {o} bytes, header says {size}")
    return out  # np.frombuffer reads the bytearray without a copy


def write_pcd(path, points, data: str = "binary") -> None:
    """Write x y z [intensity] as PCD v0.7 (``data`` = "ascii" or "binary")."""
    pts = np.asarray(as_points(points, "points"), dtype=np.float32)[:, :4]
    fields = "x y z" + (" intensity" if pts.shape[1] == 4 else "")
    k = pts.shape[1]
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {' '.join(['4'] * k)}\n"
              f"TYPE {' '.join(['F'] * k)}\nCOUNT {' '.join(['1'] * k)}\nWIDTH {len(pts)}\nHEIGHT 1\n"
              f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA {data}\n")
    if data == "ascii":
        body = "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in pts).encode()
    elif data == "binary":
        body = pts.astype("<f4").tobytes()
    else:
        raise ValueError(f"data must be 'ascii' or 'binary', got {data!r}")
    atomic_write_fileobj(Path(path), lambda fh: fh.write(header.encode() + body))


# --- PLY -------------------------------------------------------------------------------------

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(path):
    raw = path.read_bytes()
    if not raw.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic)")
    end = raw.find(b"end_header")
    if end < 0:
        raise ValueError(f"{path}: PLY header has no end_header")
    body_start = raw.find(b"\n", end) + 1
    fmt, elements = None, []
    for line in raw[:end].decode("ascii", "replace").splitlines()[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            if len(parts) < 2:
                raise ValueError(f"{path}: PLY format line names no format: {line!r}")
            fmt = parts[1]
        elif parts[0] == "element":
            if len(parts) != 3:
                raise ValueError(f"{path}: PLY element line needs a name and a count: {line!r}")
            elements.append((parts[1], _count(path, f"PLY element {parts[1]!r} count", parts[2]), []))
        elif parts[0] == "property":
            if not elements:
                raise ValueError(f"{path}: PLY property before any element")
            if len(parts) >= 2 and parts[1] == "list":
                if len(parts) != 5:
                    raise ValueError(f"{path}: PLY list property needs two types and a name: {line!r}")
                elements[-1][2].append((parts[-1], None))
            else:
                if len(parts) != 3:
                    raise ValueError(f"{path}: PLY property line needs a type and a name: {line!r}")
                if parts[1] not in _PLY_TYPES:
                    raise ValueError(f"{path}: unknown PLY property type {parts[1]!r}")
                elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"{path}: unsupported PLY format {fmt!r}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise ValueError(f"{path}: PLY has no vertex element")
    vi = names.index("vertex")
    for name, _, props in elements[:vi + 1]:
        if any(dt is None for _, dt in props):
            raise ValueError(f"{path}: PLY element {name!r} with list properties before/in the vertices is not supported")
    nverts, props = elements[vi][1], elements[vi][2]
    if len({n for n, _ in props}) != len(props):
        raise ValueError(f"{path}: PLY vertex element names a property twice: {[n for n, _ in props]}")
    if fmt == "ascii":
        lines = raw[body_start:].decode("ascii", "replace").splitlines()
        skip = sum(e[1] for e in elements[:vi])
        rows = lines[skip:skip + nverts]
        if len(rows) < nverts:
            raise ValueError(f"{path}: PLY has {len(rows)} vertex lines, header says {nverts}")
        try:
            table = np.array([r.split()[:len(props)] for r in rows], dtype=np.float64).reshape(nverts, len(props))
        except ValueError as exc:
            raise ValueError(f"{path}: bad PLY ascii vertex data ({exc})") from None
        cols = [table[:, i] for i in range(len(props))]
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        offset = body_start
        for _, count, eprops in elements[:vi]:
            offset += count * np.dtype([(n, order + d) for n, d in eprops]).itemsize
        rec = np.dtype([(n, order + d) for n, d in props])
        if len(raw) - offset < nverts * rec.itemsize:
            raise ValueError(f"{path}: PLY vertex data is truncated ({len(raw) - offset} bytes, need {nverts * rec.itemsize})")
        arr = np.frombuffer(raw, dtype=rec, count=nverts, offset=offset)
        cols = [arr[n] for n, _ in props]
    return _columns(path, [n for n, _ in props], cols)


def write_ply(path, points, binary: bool = True) -> None:
    """Write x y z [intensity] as a PLY vertex list (binary little endian or ascii)."""
    pts = np.asarray(as_points(points, "points"), dtype=np.float32)[:, :4]
    props = "".join(f"property float {n}\n" for n in ("x", "y", "z", "intensity")[:pts.shape[1]])
    fmt = "binary_little_endian" if binary else "ascii"
    header = f"ply\nformat {fmt} 1.0\ncomment flowkit\nelement vertex {len(pts)}\n{props}end_header\n".encode()
    if binary:
        body = pts.astype("<f4").tobytes()
    else:
        body = "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in pts).encode()
    atomic_write_fileobj(Path(path), lambda fh: fh.write(header + body))


def write_kitti_bin(path, points) -> None:
    """Write float32 x y z intensity records (intensity 0 when absent)."""
    pts = np.asarray(as_points(points, "points"), dtype=np.float32)
    if pts.shape[1] == 3:
        pts = np.column_stack([pts, np.zeros(len(pts), np.float32)])
    atomic_write_fileobj(Path(path), lambda fh: fh.write(pts[:, :4].astype("<f4").tobytes()))


def write_points(path, points) -> None:
    """Write a cloud in the format its extension names (.npy, .bin, .pcd, .ply, .xyz/.txt/.csv), atomically.

    The inverse of :func:`read_points` for x, y, z [, intensity] clouds.
    """
    path = Path(path)
    pts = np.asarray(as_points(points, "points"), dtype=np.float32)
    ext = path.suffix.lower()
    if ext == ".npy":
        atomic_write_fileobj(path, lambda fh: np.save(fh, pts))
    elif ext == ".bin":
        write_kitti_bin(path, pts)
    elif ext == ".pcd":
        write_pcd(path, pts)
    elif ext == ".ply":
        write_ply(path, pts)
    elif ext in (".xyz", ".txt", ".csv"):
        sep = "," if ext == ".csv" else " "
        text = "".join(sep.join(repr(float(v)) for v in row) + "\n" for row in pts[:, :4])
        atomic_write_fileobj(path, lambda fh: fh.write(text.encode()))
    else:
        raise ValueError(f"{path}: cannot write extension {ext!r}; use .npy, .bin, .pcd, .ply, .xyz, .txt or .csv")


def read_bag(path, topic: str | None = None):
    """``(timestamp_s, points)`` for every ``sensor_msgs/PointCloud2`` message of a ROS1 ``.bag`` or a
    ROS2 bag (``.db3``, ``.mcap`` or its folder), without ROS; see :mod:`flowkit.data.bag` (``flowkit[ros]``)."""
    from flowkit.data.bag import read_bag as read

    return read(path, topic)


# ---------------------------------------------------------------------------------------------
# real fixture pairs

def load_real_pair(path) -> dict:
    """Load a shared real pair (.npz with pc0, pc1 and optional labels) as a dict of arrays.

    ``category_names`` becomes a tuple of str; shapes of per-point labels are
    checked against their cloud.
    """
    path = _existing(path)
    out = _load_npz(path)
    for key in ("pc0", "pc1"):
        if key not in out:
            raise ValueError(f"{path}: missing array {key!r} (arrays: {sorted(out)})")
        out[key] = _check_points(path, out[key])
    per_point = {"flow": "pc0", "flow_valid": "pc0", "classes": "pc0", "is_ground0": "pc0",
                 "classes1": "pc1", "is_ground1": "pc1"}
    for key, cloud in per_point.items():
        if key in out and len(out[key]) != len(out[cloud]):
            raise ValueError(f"{path}: {key} has {len(out[key])} rows but {cloud} has {len(out[cloud])}")
    if "category_names" in out:
        out["category_names"] = tuple(str(c) for c in out["category_names"])
    out["labelled"] = "flow" in out
    return out


# ---------------------------------------------------------------------------------------------
# sequences

def _frame_arrays(frame: Frame) -> dict:
    arrays = {"points": frame.points, "pose": frame.pose, "timestamp": np.float64(frame.timestamp)}
    arrays.update(frame.label_dict())
    if frame.class_names:
        arrays["class_names"] = np.array(frame.class_names, dtype=str)
    return arrays


def write_sequence(directory, frames, compress: bool = False, name: str | None = None, meta: dict | None = None) -> Path:
    """Write frames as ``frame_000000.npz``... plus ``manifest.json`` (written last).

    Existing files of the same names are replaced; a reader never sees a
    half-written file because each file is renamed into place, and the
    manifest comes last, so a directory with a manifest is complete.
    ``meta`` (JSON-serializable) is stored in the manifest as is, e.g. the
    generator and its options. Returns the directory.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    frames = list(frames)
    if not frames:
        raise ValueError("frames is empty; a sequence needs at least one frame")
    entries = []
    saver = np.savez_compressed if compress else np.savez
    for k, frame in enumerate(frames):
        if not isinstance(frame, Frame):
            raise TypeError(f"frames[{k}] must be a flowkit.data.frame.Frame, got {type(frame).__name__}")
        fname = f"frame_{k:06d}.npz"
        atomic_write_fileobj(directory / fname, lambda fh, f=frame: saver(fh, **_frame_arrays(f)))
        entries.append({"file": fname, "timestamp": frame.timestamp, "points": int(len(frame.points))})
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "name": name or directory.name,
                "frames": entries, "labelled": all(f.labelled for f in frames),
                "class_names": list(frames[0].class_names), "point_columns": int(frames[0].points.shape[1])}
    if meta is not None:
        manifest["meta"] = meta
    text = json.dumps(manifest, indent=1).encode()
    atomic_write_fileobj(directory / MANIFEST, lambda fh: fh.write(text))
    return directory


def read_manifest(directory) -> dict:
    path = _existing(Path(directory) / MANIFEST)
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise ValueError(f"{path}: not a {FORMAT_NAME} manifest (format={manifest.get('format') if isinstance(manifest, dict) else None!r})")
    version = manifest.get("version", 0)
    if not isinstance(version, int) or isinstance(version, bool):
        raise ValueError(f"{path}: format version must be a whole number, got {version!r}")
    if version > FORMAT_VERSION:
        raise ValueError(f"{path}: format version {version} is newer than this reader ({FORMAT_VERSION})")
    if not isinstance(manifest.get("frames"), list) or not manifest["frames"]:
        raise ValueError(f"{path}: manifest lists no frames")
    for k, entry in enumerate(manifest["frames"]):
        name = entry.get("file") if isinstance(entry, dict) else None
        # A path relative to the directory and inside it: a manifest must not point a reader elsewhere on disk.
        parts = Path(name).parts if isinstance(name, str) and name else ()
        if not parts or Path(name).is_absolute() or ".." in parts:
            raise ValueError(f"{path}: frames[{k}] needs a 'file' relative to the directory and inside it, got {entry!r}")
    names = manifest.get("class_names", [])
    if not isinstance(names, list) or not all(isinstance(c, str) for c in names):
        raise ValueError(f"{path}: class_names must be a list of strings, got {names!r}")
    return manifest


def read_frame(path, class_names=()) -> Frame:
    """Read one frame .npz of the sequence format."""
    path = _existing(path)
    arrays = _load_npz(path)
    for key in ("points", "pose"):
        if key not in arrays:
            raise ValueError(f"{path}: missing required array {key!r} (arrays: {sorted(arrays)})")
    names = tuple(str(c) for c in arrays.pop("class_names", class_names))
    kwargs = {k: arrays[k] for k in LABEL_FIELDS if k in arrays}
    try:
        return Frame(points=arrays["points"], pose=arrays["pose"], timestamp=float(arrays.get("timestamp", 0.0)),
                     class_names=names, **kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def read_sequence(directory) -> list[Frame]:
    """Read a sequence directory written by :func:`write_sequence` (or converted by a user)."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    names = tuple(manifest.get("class_names", ()))
    frames = []
    for entry in manifest["frames"]:
        frames.append(read_frame(directory / entry["file"], names))
    return frames
