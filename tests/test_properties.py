"""Property-based tests of the public entry points: for any input a caller can hand over, a result
that keeps the contract or a clear error, never a crash and never silently wrong rows.

The invariants each suite checks are listed in its docstring. Example counts are bounded so that
the file runs in about a minute on 2 cores; ``FLOWKIT_FUZZ_EXAMPLES`` raises them for a long run.
"""
from __future__ import annotations

import contextlib
import io
import os
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from flowkit.runtime.geometry import finite_rows, xyz32  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "zeroflow.onnx"
SCALE = int(os.environ.get("FLOWKIT_FUZZ_EXAMPLES", "1"))


def fuzz(n: int):
    return settings(max_examples=n * SCALE, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


# -- strategies ------------------------------------------------------------------------------------

DTYPES = ("float16", "float32", "float64", "int16", "int32", "uint8")
SPECIALS = (np.nan, np.inf, -np.inf, 3.0e38, -3.0e38, 1.0e39, 65504.0, 1.0e6)


@st.composite
def clouds(draw, max_points: int = 400, min_points: int = 0):
    """(N, C) arrays of any accepted dtype, byte order and memory layout, with NaN, inf and huge
    values sprinkled in (values a dtype cannot hold are clipped by its cast, as a caller's would be)."""
    seed = draw(st.integers(0, 2**32 - 1))
    n = draw(st.integers(min_points, max_points))
    cols = draw(st.integers(3, 5))
    dtype = np.dtype(draw(st.sampled_from(DTYPES)))
    layout = draw(st.sampled_from(("C", "F", "strided", "big-endian")))
    special_share = draw(st.sampled_from((0.0, 0.0, 0.01, 0.2)))
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([rng.uniform(-60, 60, n), rng.uniform(-60, 60, n), rng.uniform(-3, 4, n)])
    arr = np.column_stack([xyz, rng.uniform(0, 255, (n, cols - 3))])
    if special_share and n:
        hit = rng.random(arr.shape) < special_share
        arr[hit] = rng.choice(SPECIALS, int(hit.sum()))
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        arr = np.nan_to_num(arr, nan=0.0, posinf=info.max, neginf=info.min).clip(info.min, info.max)
    with np.errstate(over="ignore", invalid="ignore"):
        arr = arr.astype(dtype)
    if layout == "F":
        arr = np.asfortranarray(arr)
    elif layout == "strided":
        wide = np.zeros((n, 2 * cols), dtype)
        wide[:, ::2] = arr
        arr = wide[:, ::2]
    elif layout == "big-endian" and dtype.itemsize > 1:
        arr = arr.astype(dtype.newbyteorder(">"))
    return arr


@st.composite
def rigid(draw, max_translation: float = 50.0):
    yaw = draw(st.floats(-np.pi, np.pi))
    tilt = draw(st.floats(-0.05, 0.05))
    t = draw(st.lists(st.floats(-max_translation, max_translation), min_size=3, max_size=3))
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array(
        [[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def valid_in(pc) -> np.ndarray:
    """The runtime's rule: rows whose x, y, z are finite in float32."""
    return finite_rows(xyz32(np.asarray(pc)))


def same(a, b) -> bool:
    return np.array_equal(a, b, equal_nan=True)


def check_flow_contract(flow, pc, *, may_overflow: bool) -> np.ndarray:
    """(N, 3) float32; invalid rows NaN in all three columns, valid rows finite. Returns valid rows."""
    n = len(pc)
    assert isinstance(flow, np.ndarray) and flow.shape == (n, 3) and flow.dtype == np.float32
    finite_out = finite_rows(flow)
    nan_out = np.isnan(flow).all(axis=1)
    assert (finite_out | nan_out).all(), "a row is partly NaN or holds inf"
    want = valid_in(pc)
    assert not (finite_out & ~want).any(), "an invalid input row got a finite flow"
    if not may_overflow:
        assert same(finite_out, want), "a valid input row got a NaN flow"
    return finite_out


def may_overflow(pc) -> bool:
    """Finite float32 values near its limit can overflow once moved: the contract lets those rows be NaN."""
    xyz = xyz32(np.asarray(pc))
    with np.errstate(invalid="ignore"):
        return bool((np.abs(xyz[finite_rows(xyz)]) > 1e30).any())


# -- the estimator ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def est():
    if not MODEL.exists():
        pytest.skip(f"shipped model not found at {MODEL}")
    import flowkit

    return flowkit.Estimator(MODEL, num_threads=1)


@fuzz(40)
@given(pc_t=clouds(), pc_t1=clouds(min_points=1), ego=st.one_of(st.none(), rigid()))
def test_estimator_keeps_its_contract_for_any_cloud(est, pc_t, pc_t1, ego):
    """Estimator.predict_details, any clouds and ego motion:
    - flow is (N, 3) float32; a row is all NaN exactly when its x, y, z are not finite in float32
      (rows near float32's limit may also be NaN when the ego motion would overflow them);
    - ``valid`` is that mask; flow = ego_flow + object_flow on valid rows;
    - the network only sees valid, in-range, non-ground rows; the others have zero object motion;
    - the inputs are not modified, and a second call gives the same bits."""
    before = (pc_t.copy(), pc_t1.copy())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # clouds outside the grid warn, by design
        d = est.predict_details(pc_t, pc_t1, ego_motion=ego)
        again = est.predict(pc_t, pc_t1, ego_motion=ego)
    valid = check_flow_contract(d.flow, pc_t, may_overflow=ego is not None and may_overflow(pc_t))
    assert same(d.valid, valid)
    assert same(d.flow[valid], d.ego_flow[valid] + d.object_flow[valid])
    assert not (d.predicted & ~(d.valid & d.in_range & ~d.ground)).any()
    assert (d.object_flow[valid & ~d.predicted] == 0).all()
    assert same(again, d.flow)
    assert same(pc_t, before[0]) and same(pc_t1, before[1])


@fuzz(10)
@given(pc_t=clouds(min_points=1))
def test_estimator_refuses_an_empty_next_cloud_by_name(est, pc_t):
    with pytest.raises(ValueError, match="pc_t1 is empty"):
        est.predict(pc_t, np.zeros((0, 3), np.float32))


@fuzz(15)
@given(pcs=st.lists(clouds(min_points=1, max_points=300), min_size=2, max_size=3))
def test_stream_keeps_the_contract(est, pcs):
    """FlowStream.push: None for the first frame, then the previous frame's (N_prev, 3) float32
    flow with NaN rows exactly at its invalid rows; inputs are not modified."""
    stream = est.stream()
    before = [p.copy() for p in pcs]
    outs = [stream.push(p) for p in pcs]
    assert outs[0] is None
    for prev, out in zip(pcs[:-1], outs[1:]):
        check_flow_contract(out, prev, may_overflow=False)
    assert all(same(p, b) for p, b in zip(pcs, before))


# -- TrackFlow -------------------------------------------------------------------------------------

@fuzz(25)
@given(pc_t=clouds(), pc_t1=clouds(), ego=st.one_of(st.none(), rigid()))
def test_trackflow_keeps_the_contract(pc_t, pc_t1, ego):
    """TrackFlow.predict: the Estimator's row contract (NaN rows exactly at invalid rows), inputs
    untouched, the same bits on a second call."""
    pytest.importorskip("filterpy")
    from flowkit.trackflow import TrackFlow

    tf = TrackFlow()
    before = (pc_t.copy(), pc_t1.copy())
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no overflow or invalid cast on the way
        flow = tf.predict(pc_t, pc_t1, ego_motion=ego)
    check_flow_contract(flow, pc_t, may_overflow=ego is not None and may_overflow(pc_t))
    assert same(tf.predict(pc_t, pc_t1, ego_motion=ego), flow)
    assert same(pc_t, before[0]) and same(pc_t1, before[1])


# -- ego motion ------------------------------------------------------------------------------------

def _street(seed: int) -> np.ndarray:
    """Ground, two walls and a few boxes: every direction of motion is observable."""
    rng = np.random.default_rng(seed)
    ground = np.column_stack([rng.uniform(-30, 30, 3000), rng.uniform(-30, 30, 3000), rng.normal(-1.8, 0.01, 3000)])
    walls = [np.column_stack([rng.uniform(-30, 30, 1500), np.full(1500, y), rng.uniform(-1.8, 3, 1500)])
             for y in (-12.0, 14.0)]
    walls.append(np.column_stack([np.full(1000, 22.0), rng.uniform(-12, 14, 1000), rng.uniform(-1.8, 3, 1000)]))
    # Posts: surfaces facing every way, which pin the motion along the walls too.
    posts = []
    for x, y in rng.uniform(-20, 18, (8, 2)):
        a = rng.uniform(0, 2 * np.pi, 300)
        posts.append(np.column_stack([x + 0.3 * np.cos(a), y + 0.3 * np.sin(a), rng.uniform(-1.8, 2, 300)]))
    return np.concatenate([ground, *walls, *posts])


@fuzz(15)
@given(seed=st.integers(0, 1000), yaw=st.floats(-0.15, 0.15), tx=st.floats(-2, 2), ty=st.floats(-1, 1))
def test_egomotion_recovers_small_rigid_motions(seed, yaw, tx, ty):
    """egomotion.estimate on a structured scene moved by a known small motion: a rigid 4x4 within
    5 cm and 0.2 degrees of it, not flagged degenerate."""
    from flowkit.runtime.egomotion import estimate
    from flowkit.runtime.geometry import as_rigid, transform

    pc = _street(seed)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:2, 3] = tx, ty
    est_T, info = estimate(pc, transform(T, pc), return_info=True)
    as_rigid(est_T)
    assert np.abs(est_T[:3, 3] - T[:3, 3]).max() < 0.05
    assert abs(np.degrees(np.arctan2(est_T[1, 0], est_T[0, 0]) - yaw)) < 0.2
    assert not info.degenerate


@fuzz(30)
@given(pc_t=clouds(), pc_t1=clouds())
def test_egomotion_on_any_cloud_is_rigid_or_a_clear_error(pc_t, pc_t1):
    """Any input: a valid rigid transform, or a ValueError naming pc_t / pc_t1 (too few points)."""
    from flowkit.runtime.egomotion import estimate
    from flowkit.runtime.geometry import as_rigid

    try:
        T = estimate(pc_t, pc_t1)
    except ValueError as exc:
        assert "pc_t" in str(exc)
        return
    as_rigid(T)


def test_degenerate_clouds_warn_and_say_so(est):
    """A wall seen twice constrains no motion along it: predict warns and predict_details says so."""
    from flowkit.runtime.egomotion import DegenerateEgoMotionWarning

    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-20, 20, 3000), np.full(3000, 5.0), rng.uniform(0, 3, 3000)])
    with pytest.warns(DegenerateEgoMotionWarning, match="do not constrain"):
        d = est.predict_details(wall, wall + [0.5, 0, 0], ego_motion="estimate")
    assert d.ego_info.degenerate
    with warnings.catch_warnings():
        warnings.simplefilter("error", DegenerateEgoMotionWarning)
        d = est.predict_details(_street(0), _street(0), ego_motion="estimate")
    assert d.ego_info is not None and not d.ego_info.degenerate
    assert est.predict_details(wall, wall).ego_info is None


# -- file readers and writers ----------------------------------------------------------------------

FORMATS = (".npy", ".bin", ".pcd", ".ply", ".xyz", ".txt", ".csv")


@fuzz(40)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 200), cols=st.sampled_from((3, 4)),
       ext=st.sampled_from(FORMATS))
def test_write_then_read_gives_the_same_points(tmp_path_factory, seed, n, cols, ext):
    """write_points then read_points: the same float32 values (KITTI .bin adds a zero intensity)."""
    from flowkit.data.io import read_points, write_points

    rng = np.random.default_rng(seed)
    pts = (rng.normal(0, 30, (n, cols)) * rng.choice([1e-3, 1, 1e3], (n, 1))).astype(np.float32)
    path = tmp_path_factory.mktemp("rt") / f"cloud{ext}"
    write_points(path, pts)
    back = read_points(path)
    want = np.column_stack([pts, np.zeros(n, np.float32)]) if ext == ".bin" and cols == 3 else pts
    if n == 0 and ext in (".xyz", ".txt", ".csv"):
        want = np.zeros((0, 3), np.float32)  # an empty table has no columns: an empty x, y, z cloud
    assert back.dtype == np.float32 and back.shape == want.shape and np.array_equal(back, want)


def _sample_files(directory: Path) -> dict:
    from flowkit.data.io import write_pcd, write_ply, write_points

    rng = np.random.default_rng(0)
    pts = rng.normal(0, 10, (40, 4)).astype(np.float32)
    files = {}
    for name, write in (("bin.pcd", lambda p: write_pcd(p, pts)), ("ascii.pcd", lambda p: write_pcd(p, pts, "ascii")),
                        ("bin.ply", lambda p: write_ply(p, pts)), ("ascii.ply", lambda p: write_ply(p, pts, False)),
                        ("c.npy", lambda p: write_points(p, pts)), ("k.bin", lambda p: write_points(p, pts)),
                        ("t.xyz", lambda p: write_points(p, pts))):
        write(directory / name)
        files[name] = (directory / name).read_bytes()
    files["lzf.pcd"] = _compressed_pcd(pts[:, :3])
    files["zeros.pcd"] = _compressed_pcd(np.zeros((3000, 3), np.float32), dense=True)
    return files


def _lzf_zeros(size: int) -> bytes:
    """LZF of ``size`` zero bytes at LZF's densest: one literal, then 264-byte back references."""
    out, o = bytearray([0, 0]), 1
    while size - o >= 3:
        n = min(264, size - o)
        out += bytes([0xE0, n - 9, 0]) if n >= 9 else bytes([(n - 2) << 5, 0])
        o += n
    for _ in range(size - o):
        out += bytes([0, 0])
    return bytes(out)


def _compressed_pcd(xyz: np.ndarray, dense: bool = False) -> bytes:
    """A binary_compressed PCD (column-major data): LZF of all literal runs, or with ``dense`` a
    cloud of zeros at LZF's densest (about 88 bytes out per byte in)."""
    raw = b"".join(np.ascontiguousarray(xyz[:, j], "<f4").tobytes() for j in range(3))
    if dense:
        raw = bytes(len(raw))
        lzf = _lzf_zeros(len(raw))
    else:
        lzf = b"".join(bytes([len(raw[i:i + 32]) - 1]) + raw[i:i + 32] for i in range(0, len(raw), 32))
    header = (f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {len(xyz)}\nHEIGHT 1\n"
              f"POINTS {len(xyz)}\nDATA binary_compressed\n").encode()
    return header + np.array([len(lzf), len(raw)], "<u4").tobytes() + lzf


HEADER_WORDS = (b"-1", b"-7", b"0", b"4294967295", b"99999999999", b"x", b"", b"nan", b"1e9", b"F", b"list",
                b"vertex", b"float", b"binary_compressed", b"ascii")


@st.composite
def mutated(draw, files):
    name = draw(st.sampled_from(sorted(files)))
    data = bytearray(files[name])
    header_end = max(data.find(b"\nDATA"), data.find(b"end_header"), 16)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(("truncate", "flip", "word", "drop_token", "dup_line")))
        if kind == "truncate":
            del data[draw(st.integers(0, len(data))):]
        elif kind == "flip" and data:
            i = draw(st.integers(0, min(len(data), header_end + 64) - 1))
            data[i] = draw(st.integers(0, 255))
        elif kind == "word":
            # Replace one whitespace-separated header token by an odd one (negative, huge, empty, ...).
            head = bytes(data[:header_end]).split(b" ")
            if len(head) > 1:
                head[draw(st.integers(0, len(head) - 1))] = draw(st.sampled_from(HEADER_WORDS))
                data[:header_end] = b" ".join(head)
        elif kind == "drop_token":
            lines = bytes(data[:header_end]).split(b"\n")
            k = draw(st.integers(0, len(lines) - 1))
            lines[k] = b" ".join(lines[k].split(b" ")[:-1])
            data[:header_end] = b"\n".join(lines)
        else:
            lines = bytes(data[:header_end]).split(b"\n")
            k = draw(st.integers(0, len(lines) - 1))
            lines.insert(k, lines[k])
            data[:header_end] = b"\n".join(lines)
    return name, bytes(data)


_FILES = _sample_files(Path(__import__("tempfile").mkdtemp()))


@fuzz(150)
@given(case=mutated(_FILES))
def test_mutated_files_read_or_fail_naming_the_file(tmp_path_factory, case):
    """read_points on a truncated or mutated file: an (N, 3|4) float32 array, or a ValueError whose
    message names the file; never another exception, and never more memory than twice what the
    densest LZF could expand the file to (88x), plus 1 MB."""
    from flowkit.data.io import read_points

    name, data = case
    path = tmp_path_factory.mktemp("mut") / name
    path.write_bytes(data)
    tracemalloc.start()
    try:
        pts = read_points(path)
    except ValueError as exc:
        assert str(path) in str(exc), exc
        return
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak < 2 * 88 * len(data) + 2**20, f"{peak} bytes allocated reading a {len(data)}-byte file"
    assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] in (3, 4)


def test_the_densest_compressed_pcd_reads():
    from flowkit.data.io import read_points

    path = Path(__import__("tempfile").mkdtemp()) / "zeros.pcd"
    path.write_bytes(_FILES["zeros.pcd"])
    assert len(_FILES["zeros.pcd"]) * 60 < 3000 * 12  # the LZF block itself is near the 88-fold limit
    assert np.array_equal(read_points(path), np.zeros((3000, 3), np.float32))


# -- the command line ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cli_files(tmp_path_factory):
    from flowkit.data.io import write_points

    d = tmp_path_factory.mktemp("cli")
    rng = np.random.default_rng(0)
    write_points(d / "a.npy", rng.uniform(-20, 20, (300, 3)))
    write_points(d / "b.pcd", rng.uniform(-20, 20, (300, 3)))
    (d / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex\nend_header\n")
    (d / "adir").mkdir()
    (d / "adir.npy").mkdir()
    np.save(d / "T.npy", np.eye(4))
    return d


ARGS = ("predict", "eval", "quantize", "pseudolabel", "{d}/a.npy", "{d}/b.pcd", "{d}/bad.ply", "{d}/adir",
        "{d}/adir.npy", "{d}/missing.npy", "{d}/T.npy", "-o", "{d}/out.npy", "{d}/out.txt", "--ego-motion",
        "estimate", "--threads", "0", "-3", "two", "--data", "sim:test:0", "sim:nope", "--model", "--json",
        "--key-t", "pc0", "--no-refine", "--details", "{d}/d.npz", "--out", "--sim-frames", "1")


@fuzz(60)
@given(words=st.lists(st.sampled_from(ARGS), min_size=1, max_size=7))
def test_cli_exits_cleanly_on_any_arguments(cli_files, words):
    """``flowkit ...`` with any mix of commands, options and paths: exit code 0, 1 or 2 and no
    traceback; with exit 2 the error is one line."""
    from flowkit.cli import main

    argv = [w.format(d=cli_files) for w in words]
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's usage errors and --help
            code = exc.code
    text = err.getvalue()
    assert code in (0, 1, 2), (argv, code, text)
    assert "Traceback" not in text + out.getvalue(), (argv, text)
    if code == 2 and "usage:" not in text:
        assert len(text.strip().splitlines()) == 1, (argv, text)


# -- sequence directories --------------------------------------------------------------------------

ODD_VALUES = (None, -1, 0, 1.5, "", "x", [], {}, [1, 2], {"file": 3}, "../../etc/passwd", True, 1e400)


@fuzz(60)
@given(seed=st.integers(0, 2**32 - 1), edits=st.lists(st.tuples(st.integers(0, 30), st.sampled_from(ODD_VALUES)),
                                                      min_size=1, max_size=3))
def test_mutated_manifests_read_or_fail_clearly(tmp_path_factory, seed, edits):
    """read_sequence on a sequence whose manifest.json has odd values anywhere: frames, or a
    ValueError / FileNotFoundError; never a TypeError, KeyError or AttributeError from inside."""
    import json

    from flowkit.data.frame import Frame
    from flowkit.data.io import read_sequence, write_sequence

    rng = np.random.default_rng(seed)
    d = tmp_path_factory.mktemp("seq")
    frames = [Frame(points=rng.normal(0, 5, (20, 3)).astype(np.float32), pose=np.eye(4), timestamp=0.1 * k)
              for k in range(2)]
    write_sequence(d, frames)
    manifest = json.loads((d / "manifest.json").read_text())

    def slots(node, path=()):
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for k, v in items:
            yield (*path, k)
            yield from slots(v, (*path, k))

    for index, value in edits:
        where = list(slots(manifest))
        *parent, key = where[index % len(where)]
        node = manifest
        for p in parent:
            node = node[p]
        node[key] = value
    (d / "manifest.json").write_text(json.dumps(manifest))
    try:
        out = read_sequence(d)
    except (ValueError, FileNotFoundError) as exc:
        assert str(d) in str(exc) or "manifest" in str(exc), exc
        return
    assert all(isinstance(f, Frame) for f in out)
