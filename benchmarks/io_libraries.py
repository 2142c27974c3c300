"""flowkit.data.io's PCD and PLY readers against plyfile and pypcd4: correctness on odd and malformed
files, and read speed, in one run.

    python benchmarks/io_libraries.py [--points 100000] [--repeats 7]

Correctness: every reader gets the same files, valid ones written by flowkit, plyfile and pypcd4
(binary, ascii, binary_compressed, big-endian, extra fields, padding, a face list after the
vertices) and malformed ones (counts missing or negative, a property without a name, a header
claiming more points than the file holds, truncated data). Each outcome is one of:
- "ok": the right x, y, z;
- "WRONG": values that differ;
- "error": a ValueError (the contract flowkit keeps, its message naming the file);
- "error (T)": another exception type, caught here;
- "-": the library does not read that format.

Speed: the median of ``--repeats`` reads of a ``--points`` cloud, with the ratio to flowkit's time
measured in the same run.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

XYZ = "property float x\nproperty float y\nproperty float z\n"
PCD = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"


def valid_files(d: Path, pts: np.ndarray) -> dict:
    """name -> path of files whose x, y, z are ``pts``."""
    import plyfile
    from pypcd4 import Encoding, PointCloud

    from flowkit.data.io import write_pcd, write_ply

    out = {}
    write_ply(d / "flowkit_bin.ply", pts)
    write_ply(d / "flowkit_ascii.ply", pts, binary=False)
    write_pcd(d / "flowkit_bin.pcd", pts)
    write_pcd(d / "flowkit_ascii.pcd", pts, data="ascii")
    out.update({p: d / p for p in ("flowkit_bin.ply", "flowkit_ascii.ply", "flowkit_bin.pcd", "flowkit_ascii.pcd")})
    vert = np.zeros(len(pts), [("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("intensity", ">u2"), ("ring", "u1")])
    vert["x"], vert["y"], vert["z"] = pts.T
    faces = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    plyfile.PlyData([plyfile.PlyElement.describe(vert, "vertex"), plyfile.PlyElement.describe(faces, "face")],
                    byte_order=">").write(d / "plyfile_bigendian_faces.ply")
    out["plyfile_bigendian_faces.ply"] = d / "plyfile_bigendian_faces.ply"
    for enc in (Encoding.BINARY, Encoding.BINARY_COMPRESSED, Encoding.ASCII):
        name = f"pypcd4_{enc.value}.pcd"
        PointCloud.from_xyzi_points(np.column_stack([pts, np.arange(len(pts)) % 255])).save(d / name, encoding=enc)
        out[name] = d / name
    # Padding fields ("_") between x, y, z, as PCL writes for aligned point types.
    rec = np.zeros(len(pts), [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "<f4")])
    rec["x"], rec["y"], rec["z"] = pts.T
    hdr = (f"VERSION 0.7\nFIELDS x y z _\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {len(pts)}\nHEIGHT 1\n"
           f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA binary\n")
    (d / "pcl_padding.pcd").write_bytes(hdr.encode() + rec.tobytes())
    out["pcl_padding.pcd"] = d / "pcl_padding.pcd"
    return out


def malformed_files(d: Path) -> dict:
    cases = {
        "ply_count_missing.ply": f"ply\nformat ascii 1.0\nelement vertex\n{XYZ}end_header\n1 2 3\n",
        "ply_property_no_name.ply": "ply\nformat ascii 1.0\nelement vertex 1\nproperty float\nend_header\n1\n",
        "ply_negative_count.ply": f"ply\nformat ascii 1.0\nelement vertex -1\n{XYZ}end_header\n1 2 3\n",
        "ply_claims_more.ply": f"ply\nformat binary_little_endian 1.0\nelement vertex 1000\n{XYZ}end_header\n" + "x" * 24,
        "pcd_negative_points.pcd": f"{PCD}WIDTH -1\nHEIGHT 1\nPOINTS -1\nDATA ascii\n1 2 3\n",
        "pcd_points_missing.pcd": f"{PCD}WIDTH 1\nHEIGHT 1\nPOINTS\nDATA ascii\n1 2 3\n",
        "pcd_claims_more.pcd": f"{PCD}WIDTH 1000\nHEIGHT 1\nPOINTS 1000\nDATA binary\n" + "x" * 24,
        "pcd_compressed_claims_4gb.pcd": f"{PCD}WIDTH 357913941\nHEIGHT 1\nPOINTS 357913941\nDATA binary_compressed\n",
    }
    out = {}
    for name, text in cases.items():
        data = text.encode()
        if name == "pcd_compressed_claims_4gb.pcd":
            data += np.array([10, 357913941 * 12 % 2**32], "<u4").tobytes() + bytes(10)
        (d / name).write_bytes(data)
        out[name] = d / name
    return out


def readers() -> dict:
    import plyfile
    from pypcd4 import PointCloud

    from flowkit.data.io import read_points

    def ply(path):
        v = plyfile.PlyData.read(str(path))["vertex"]
        return np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float32)

    def pcd(path):
        return PointCloud.from_path(path).numpy(("x", "y", "z")).astype(np.float32)

    return {"flowkit.data.io": (lambda p: read_points(p)[:, :3], (".ply", ".pcd")),
            "plyfile": (ply, (".ply",)), "pypcd4": (pcd, (".pcd",))}


def outcome(fn, path, want) -> str:
    try:
        got = fn(path)
    except ValueError:
        return "error"
    except MemoryError:
        return "error (MemoryError)"
    except Exception as exc:  # the point of the table: which exception types escape
        return f"error ({type(exc).__name__})"
    if want is None:
        return f"read {len(got)} points"
    return "ok" if got.shape == want.shape and np.array_equal(got, want) else "WRONG"


def main(argv=None) -> int:
    from flowkit.bench import cpu_description, time_calls

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    small = rng.normal(0, 20, (500, 3)).astype(np.float32)
    d = Path(tempfile.mkdtemp())
    R = readers()
    print(f"CPU: {cpu_description()}\n\n### Correctness\n")
    print("| file | " + " | ".join(R) + " |\n| --- |" + " --- |" * len(R))
    for name, path in {**valid_files(d, small), **malformed_files(d)}.items():
        want = small if name in valid_files(d, small) else None
        cells = [outcome(fn, path, want) if path.suffix in exts else "-" for fn, exts in R.values()]
        print(f"| {name} | " + " | ".join(cells) + " |")

    big = rng.normal(0, 20, (args.points, 3)).astype(np.float32)
    files = valid_files(d, big)
    print(f"\n### Read time, {args.points} points, median of {args.repeats} (ratio to flowkit.data.io in this run)\n")
    print("| file | " + " | ".join(R) + " |\n| --- |" + " ---: |" * len(R))
    for name in ("flowkit_bin.ply", "plyfile_bigendian_faces.ply", "flowkit_bin.pcd", "pypcd4_binary_compressed.pcd",
                 "pcl_padding.pcd", "flowkit_ascii.pcd"):
        path, times = files[name], {}
        for reader, (fn, exts) in R.items():
            if path.suffix not in exts:
                continue
            # The warm-up read fills the page cache.
            times[reader] = time_calls(lambda: fn(path), repeats=args.repeats, warmup=1)[0].median_ms / 1e3
        base = times["flowkit.data.io"]
        cells = [f"{1e3 * times[r]:.1f} ms ({times[r] / base:.2f}x)" if r in times else "-" for r in R]
        print(f"| {name} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
