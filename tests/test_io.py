"""Point-cloud readers/writers and the sequence format: round trips and malformed files."""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from flowkit.data import io
from flowkit.data.frame import Frame
from flowkit.sim import make_sequence


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 20, (500, 4)).astype(np.float32)
    pts[:, 3] = rng.uniform(0, 255, 500)
    return pts


@pytest.fixture(scope="module")
def sequence():
    return make_sequence(4, frames=2, sensor="vlp16")


@pytest.mark.parametrize("writer,ext", [
    (io.write_kitti_bin, "bin"),
    (lambda p, x: io.write_pcd(p, x, data="binary"), "pcd"),
    (lambda p, x: io.write_pcd(p, x, data="ascii"), "pcd"),
    (lambda p, x: io.write_ply(p, x, binary=True), "ply"),
    (lambda p, x: io.write_ply(p, x, binary=False), "ply"),
    (np.save, "npy"),
    (lambda p, x: np.savez(p, points=x, other=np.zeros(3)), "npz"),
])
def test_round_trip_is_exact(tmp_path, cloud, writer, ext):
    path = tmp_path / f"cloud.{ext}"
    writer(path, cloud)
    back = io.read_points(path)
    assert back.dtype == np.float32 and np.array_equal(back, cloud)


@pytest.mark.parametrize("ext", ["npy", "bin", "pcd", "ply", "xyz", "txt", "csv"])
def test_write_points_dispatches_by_extension(tmp_path, cloud, ext):
    io.write_points(tmp_path / f"c.{ext}", cloud)
    assert np.array_equal(io.read_points(tmp_path / f"c.{ext}"), cloud)


def test_write_points_rejects_unknown_extensions_and_bad_arrays(tmp_path, cloud):
    with pytest.raises(ValueError, match="cannot write extension '.las'"):
        io.write_points(tmp_path / "c.las", cloud)
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        io.write_points(tmp_path / "c.npy", cloud[:, :2])
    assert not list(tmp_path.iterdir())


def test_xyz_only_clouds_keep_three_columns(tmp_path, cloud):
    for ext, writer in (("pcd", io.write_pcd), ("ply", io.write_ply)):
        writer(tmp_path / f"a.{ext}", cloud[:, :3])
        assert io.read_points(tmp_path / f"a.{ext}").shape == (500, 3)
    io.write_kitti_bin(tmp_path / "a.bin", cloud[:, :3])  # KITTI always has 4 columns
    assert np.array_equal(io.read_points(tmp_path / "a.bin")[:, 3], np.zeros(500, np.float32))


def test_npz_key_selection(tmp_path, cloud):
    np.savez(tmp_path / "pair.npz", pc0=cloud, pc1=cloud[:10])
    assert io.read_points(tmp_path / "pair.npz").shape == (500, 4)
    assert io.read_points(tmp_path / "pair.npz", key="pc1").shape == (10, 4)
    with pytest.raises(ValueError, match="no array 'pc9'"):
        io.read_points(tmp_path / "pair.npz", key="pc9")
    np.savez(tmp_path / "two.npz", a=cloud, b=cloud)
    with pytest.raises(ValueError, match="pass key="):
        io.read_points(tmp_path / "two.npz")


def test_pcd_with_extra_fields_and_integer_types(tmp_path):
    # A PCL-style file: rgb packed as float, a 3-count normal field, uint16 intensity.
    n = 4
    header = ("VERSION 0.7\nFIELDS x y z rgb normal intensity\nSIZE 4 4 4 4 4 2\nTYPE F F F F F U\n"
              f"COUNT 1 1 1 1 3 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    rec = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4"), ("n", "<f4", 3), ("i", "<u2")])
    arr = np.zeros(n, rec)
    arr["x"], arr["y"], arr["z"], arr["i"] = [1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12], [100, 200, 300, 400]
    (tmp_path / "c.pcd").write_bytes(header.encode() + arr.tobytes())
    pts = io.read_points(tmp_path / "c.pcd")
    assert np.array_equal(pts, np.array([[1, 5, 9, 100], [2, 6, 10, 200], [3, 7, 11, 300], [4, 8, 12, 400]], np.float32))


def _lzf_literals(data: bytes) -> bytes:
    """Valid LZF made of literal runs only (32 bytes max each)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def test_pcd_binary_compressed(tmp_path, cloud):
    pts = cloud[:50]
    soa = b"".join(np.ascontiguousarray(pts[:, j]).astype("<f4").tobytes() for j in range(4))
    comp = _lzf_literals(soa)
    header = ("VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
              "WIDTH 50\nHEIGHT 1\nPOINTS 50\nDATA binary_compressed\n")
    (tmp_path / "z.pcd").write_bytes(header.encode() + struct.pack("<II", len(comp), len(soa)) + comp)
    assert np.array_equal(io.read_points(tmp_path / "z.pcd"), pts)


def test_lzf_back_references():
    # "abcabcabcabc": literal "abc", then a back reference of length 9 at distance 3 (overlapping copy).
    src = bytes([2]) + b"abc" + bytes([(7 << 5) | 0, 0, 2])  # len field 7 -> 7 + next byte (0) + 2 = 9
    assert io._lzf_decompress(src, 12, "t") == b"abcabcabcabc"
    with pytest.raises(ValueError, match="corrupt LZF"):
        io._lzf_decompress(bytes([(1 << 5) | 0, 50]), 10, "t")  # reference before the start


def test_ply_big_endian_and_faces_after_vertices(tmp_path):
    verts = np.array([(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)], dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4")])
    header = (b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
              b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n")
    (tmp_path / "m.ply").write_bytes(header + verts.tobytes() + bytes([3]) + np.array([0, 1, 0], ">i4").tobytes())
    assert np.array_equal(io.read_points(tmp_path / "m.ply"), [[1, 2, 3], [4, 5, 6]])


def test_text_clouds(tmp_path):
    (tmp_path / "a.xyz").write_text("# x y z\n1 2 3\n4 5 6\n")
    (tmp_path / "a.csv").write_text("1,2,3,9\n4,5,6,9\n")
    assert io.read_points(tmp_path / "a.xyz").shape == (2, 3)
    assert io.read_points(tmp_path / "a.csv").shape == (2, 4)


def test_av2_feather(tmp_path, cloud):
    pa = pytest.importorskip("pyarrow")
    feather = pytest.importorskip("pyarrow.feather")
    n = len(cloud)
    table = pa.table({"x": cloud[:, 0], "y": cloud[:, 1], "z": cloud[:, 2],
                      "intensity": cloud[:, 3].astype(np.uint8), "laser_number": np.zeros(n, np.uint8),
                      "offset_ns": np.zeros(n, np.uint32)})
    feather.write_feather(table, tmp_path / "315967376859506000.feather")
    back = io.read_points(tmp_path / "315967376859506000.feather")
    assert back.shape == (n, 4) and np.array_equal(back[:, :3], cloud[:, :3])
    assert np.array_equal(back[:, 3], cloud[:, 3].astype(np.uint8).astype(np.float32))
    feather.write_feather(pa.table({"x": cloud[:, 0], "y": cloud[:, 1]}), tmp_path / "bad.feather")
    with pytest.raises(ValueError, match="bad.feather.*no 'z' field"):
        io.read_points(tmp_path / "bad.feather")


@pytest.mark.parametrize("name,content,message", [
    ("short.bin", b"\x00" * 20, "not a multiple of 16"),
    ("trunc.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 10\nHEIGHT 1\nPOINTS 10\nDATA binary\n" + b"\x00" * 12, "truncated"),
    ("nodata.pcd", b"VERSION 0.7\nFIELDS x y z\n", "no DATA line"),
    ("noz.pcd", b"FIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2\n", "no 'z' field"),
    ("count.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3\n", "header says 2 points"),
    ("type.pcd", b"FIELDS x y z\nSIZE 3 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n", "unsupported PCD TYPE"),
    ("magic.ply", b"hello", "not a PLY file"),
    ("novert.ply", b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no vertex element"),
    ("trunc.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\nend_header\n" + b"\x00" * 8, "truncated"),
    ("junk.npy", b"not numpy", "not a readable .npy"),
    ("cloud.las", b"LASF", "unsupported extension"),
])
def test_malformed_files_raise_value_error_naming_the_file(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ValueError, match=message) as info:
        io.read_points(path)
    assert name in str(info.value)


def test_wrong_shape_arrays_are_rejected(tmp_path):
    np.save(tmp_path / "flat.npy", np.zeros((10, 2), np.float32))
    with pytest.raises(ValueError, match=r"flat.npy.*\(N, 3\)"):
        io.read_points(tmp_path / "flat.npy")
    np.save(tmp_path / "text.npy", np.array([["a", "b", "c"]]))
    with pytest.raises(ValueError, match="text.npy.*numbers"):
        io.read_points(tmp_path / "text.npy")


def test_missing_files(tmp_path):
    for fn in (io.read_points, io.load_real_pair, io.read_sequence):
        with pytest.raises(FileNotFoundError):
            fn(tmp_path / "nothing.npz")


def test_sequence_round_trip(tmp_path, sequence):
    io.write_sequence(tmp_path / "seq", sequence, meta={"generator": "flowkit.sim", "seed": 4})
    manifest = json.loads((tmp_path / "seq" / "manifest.json").read_text())
    assert manifest["format"] == "flowkit-sequence" and len(manifest["frames"]) == 2 and manifest["labelled"]
    assert manifest["meta"] == {"generator": "flowkit.sim", "seed": 4}
    assert not any(p.name.startswith(".") for p in (tmp_path / "seq").iterdir())  # no temporary files left
    back = io.read_sequence(tmp_path / "seq")
    for a, b in zip(sequence, back):
        assert a.class_names == b.class_names and a.timestamp == b.timestamp
        for name in ("points", "pose", "classes", "instance", "boxes", "is_ground", "flow", "flow_compensated"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and np.array_equal(x, y), name


def test_unlabelled_sequence_round_trip(tmp_path, cloud):
    frames = [Frame(points=cloud, pose=np.eye(4), timestamp=0.1 * k) for k in range(3)]
    io.write_sequence(tmp_path / "log", frames, compress=True)
    back = io.read_sequence(tmp_path / "log")
    assert [f.timestamp for f in back] == [0.0, 0.1, 0.2]
    assert all(f.flow is None and f.classes is None and not f.labelled for f in back)
    assert np.array_equal(back[2].points, cloud)


def test_malformed_sequences(tmp_path, cloud):
    d = tmp_path / "s"
    io.write_sequence(d, [Frame(points=cloud, pose=np.eye(4))])
    np.savez(d / "frame_000000.npz", points=cloud)  # no pose
    with pytest.raises(ValueError, match="frame_000000.npz.*'pose'"):
        io.read_sequence(d)
    np.savez(d / "frame_000000.npz", points=cloud, pose=np.eye(4), flow=np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match="frame_000000.npz.*flow must have shape"):
        io.read_sequence(d)
    np.savez(d / "frame_000000.npz", points=cloud, pose=np.ones((4, 4)))
    with pytest.raises(ValueError, match="frame_000000.npz.*pose"):
        io.read_sequence(d)
    (d / "frame_000000.npz").unlink()
    with pytest.raises(FileNotFoundError, match="frame_000000.npz"):
        io.read_sequence(d)
    (d / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="manifest.json.*JSON"):
        io.read_sequence(d)
    (d / "manifest.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="not a flowkit-sequence manifest"):
        io.read_sequence(d)
    with pytest.raises(ValueError, match="empty"):
        io.write_sequence(tmp_path / "e", [])


def test_load_real_pairs(real_pair_a):
    from tests.conftest import REAL_DIR
    a = io.load_real_pair(REAL_DIR / "av2_pair_a.npz")
    assert a["labelled"] and a["pc0"].shape == real_pair_a["pc0"].shape and a["pc0"].dtype == np.float32
    assert a["category_names"][18] == "REGULAR_VEHICLE" and a["flow"].shape == a["pc0"].shape
    b = io.load_real_pair(REAL_DIR / "av2_pair_b_unlabeled.npz")
    assert not b["labelled"] and b["pc0"].shape[1] == 4


def test_load_real_pair_checks_label_shapes(tmp_path, cloud):
    np.savez(tmp_path / "p.npz", pc0=cloud, pc1=cloud, flow=np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match="flow has 3 rows but pc0 has 500"):
        io.load_real_pair(tmp_path / "p.npz")
    np.savez(tmp_path / "q.npz", pc0=cloud)
    with pytest.raises(ValueError, match="missing array 'pc1'"):
        io.load_real_pair(tmp_path / "q.npz")


def test_the_library_comparison_runs_and_every_reader_reads_the_valid_files(capsys):
    pytest.importorskip("plyfile")
    pytest.importorskip("pypcd4")
    from scripts import load_script

    assert load_script("benchmarks/io_libraries.py").main(["--points", "2000", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| ") and "---" not in line]
    valid = [r for r in rows if r.split(" | ")[0].lstrip("| ").startswith(("flowkit_", "plyfile_", "pypcd4_", "pcl_"))
             and " ms " not in r]
    assert len(valid) == 9 and all("WRONG" not in r and "error" not in r for r in valid), valid
    bad = [r for r in rows if r.startswith(("| ply_", "| pcd_"))]
    assert len(bad) == 8 and all(r.split(" | ")[1] == "error" for r in bad), bad  # flowkit: a ValueError each
