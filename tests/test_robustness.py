"""One test per class of failure that fuzzing found: malformed headers, overflow, metadata that
disagrees with its graph, the NaN-row contract of TrackFlow, CLI errors, degenerate ego motion,
missing optional dependencies, untrusted pickles, and time-based training checkpoints."""
from __future__ import annotations

import json
import struct
import subprocess
import sys
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest

from flowkit.data.io import read_points

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "zeroflow.onnx"

PLY_XYZ = "property float x\nproperty float y\nproperty float z\n"
PCD_XYZ = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"


@pytest.mark.parametrize("name, data, words", [
    ("a.ply", f"ply\nformat ascii 1.0\nelement vertex\n{PLY_XYZ}end_header\n1 2 3\n", "needs a name and a count"),
    ("b.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float\nend_header\n1\n", "needs a type and a name"),
    ("c.ply", f"ply\nformat ascii 1.0\nelement vertex -1\n{PLY_XYZ}end_header\n1 2 3\n", "must not be negative"),
    ("d.ply", f"ply\nformat ascii 1.0\nelement vertex two\n{PLY_XYZ}end_header\n1 2 3\n", "whole number"),
    ("e.ply", f"ply\nformat\nelement vertex 1\n{PLY_XYZ}end_header\n1 2 3\n", "names no format"),
    ("f.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar x\nend_header\n1\n", "list property"),
    ("a.pcd", f"{PCD_XYZ}WIDTH 1\nHEIGHT 1\nPOINTS -1\nDATA ascii\n1 2 3\n", "must not be negative"),
    ("b.pcd", f"{PCD_XYZ}WIDTH -1\nHEIGHT 1\nDATA ascii\n1 2 3\n", "must not be negative"),
    ("c.pcd", f"{PCD_XYZ}WIDTH 1\nHEIGHT 1\nPOINTS\nDATA ascii\n1 2 3\n", "whole number"),
    ("d.pcd", "VERSION 0.7\nFIELDS x y z\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "no SIZE"),
    ("e.pcd", "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nDATA ascii\n1 2 3\n", "neither POINTS"),
])
def test_malformed_headers_are_errors_naming_the_file(tmp_path, name, data, words):
    path = tmp_path / name
    path.write_text(data)
    with pytest.raises(ValueError, match=words) as info:
        read_points(path)
    assert str(path) in str(info.value)


def test_a_compressed_pcd_claiming_gigabytes_is_refused_before_allocating(tmp_path):
    n = 357913941  # x, y, z float32: 4 GB uncompressed
    header = f"{PCD_XYZ}WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary_compressed\n".encode()
    path = tmp_path / "big.pcd"
    path.write_bytes(header + struct.pack("<II", 10, n * 12 % 2**32) + bytes(10))
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=str(path)):
            read_points(path)
        assert tracemalloc.get_traced_memory()[1] < 2**20
    finally:
        tracemalloc.stop()
    # The sizes agree with the header, but 10 bytes of LZF cannot expand to 4 GB.
    path.write_bytes(header.replace(str(n).encode(), b"89478485") + struct.pack("<II", 10, 89478485 * 12) + bytes(10))
    with pytest.raises(ValueError, match="cannot hold"):
        read_points(path)


def test_a_directory_is_not_a_file(tmp_path):
    (tmp_path / "x.npy").mkdir()
    with pytest.raises(IsADirectoryError, match="is a directory"):
        read_points(tmp_path / "x.npy")


# -- overflow --------------------------------------------------------------------------------------

def _scene(seed=0, n=3000):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-30, 30, n), rng.uniform(-30, 30, n), rng.uniform(-1.5, 2, n)]).astype(np.float32)


@pytest.fixture(scope="module")
def est():
    if not MODEL.exists():
        pytest.skip(f"shipped model not found at {MODEL}")
    import flowkit

    return flowkit.Estimator(MODEL, num_threads=1)


HALF_TURN = np.diag([-1.0, -1.0, 1.0, 1.0])


def test_a_row_that_overflows_float32_when_moved_is_a_nan_row(est):
    pc = _scene()
    pc[5] = [3e38, 1, 1]  # finite, but turned half round its flow is -6e38
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = est.predict_details(pc, _scene(1), ego_motion=HALF_TURN)
    assert np.isnan(d.flow[5]).all() and not d.valid[5]
    others = np.delete(d.flow, 5, axis=0)
    assert np.isfinite(others).all() and d.valid.sum() == len(pc) - 1


def test_trackflow_gives_nan_rows_beyond_float32(tmp_path):
    pytest.importorskip("filterpy")
    from flowkit.trackflow import TrackFlow

    pc = _scene().astype(np.float64)
    pc[7] = [1e39, 0, 0]  # finite in float64, not in float32
    pc[8] = [3e38, 1, 1]  # finite in float32, overflows when turned half round
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        flow = TrackFlow().predict(pc, _scene(1), ego_motion=HALF_TURN)
    assert np.isnan(flow[[7, 8]]).all()
    assert np.isfinite(np.delete(flow, [7, 8], axis=0)).all()


def test_an_ego_motion_beyond_float32_is_refused_by_name(est):
    T = np.eye(4)
    T[0, 3] = 1e39
    with pytest.raises(ValueError, match="ego_motion has entries beyond float32"):
        est.predict(_scene(), _scene(1), ego_motion=T)


# -- metadata and graph ----------------------------------------------------------------------------

def test_metadata_grid_that_the_graph_was_not_built_for_fails_at_load(tmp_path):
    onnx = pytest.importorskip("onnx")
    import flowkit

    model = onnx.load(str(MODEL))
    for prop in model.metadata_props:
        if prop.key == "flowkit":
            meta = json.loads(prop.value)
            meta["grid"]["x_range"] = [-60.0, 60.0]
            prop.value = json.dumps(meta)
    bad = tmp_path / "bad.onnx"
    onnx.save(model, str(bad))
    with pytest.raises(ValueError, match="graph and metadata disagree") as info:
        flowkit.Estimator(bad)
    assert str(bad) in str(info.value) and "300x256-pillar grid" in str(info.value)


# -- the command line ------------------------------------------------------------------------------

def _cli(*argv, cwd):
    return subprocess.run([sys.executable, "-m", "flowkit.cli", *argv], cwd=cwd, capture_output=True, text=True)


def test_cli_output_naming_a_directory_is_one_line_and_exit_2(tmp_path):
    np.save(tmp_path / "a.npy", _scene())
    np.save(tmp_path / "b.npy", _scene(1))
    (tmp_path / "out.npy").mkdir()
    r = _cli("predict", "a.npy", "b.npy", "-o", "out.npy", "--model", str(MODEL), cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == ["flowkit predict: error: --output out.npy: is a directory; "
                                             "give a file name (in it, or elsewhere)"]
    r = _cli("predict", "out.npy", "b.npy", "-o", "flow.npy", "--model", str(MODEL), cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.strip() == "flowkit predict: error: out.npy is a directory, not a file"


# -- missing optional dependencies -----------------------------------------------------------------

@pytest.mark.parametrize("module, blocked, extra", [
    ("flowkit.trackflow", "filterpy", "flowkit[trackflow]"),
    ("flowkit.trackflow", "scipy", "flowkit[trackflow]"),
    ("flowkit.train.teachers", "torch", "flowkit[train]"),
])
def test_a_missing_extra_is_named(module, blocked, extra):
    code = (f"import sys; sys.modules[{blocked!r}] = None\n"
            f"try:\n    import {module}\nexcept ImportError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert extra in out and blocked in out


# -- untrusted files -------------------------------------------------------------------------------

class _Payload:
    """Unpickling this creates a file: proof that the loader ran code from the checkpoint."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_crafted_checkpoint_is_refused_without_running_it(tmp_path):
    torch = pytest.importorskip("torch")
    from flowkit.train.train_loop import load_checkpoint

    marker = tmp_path / "ran"
    path = tmp_path / "evil.pt"
    torch.save({"key": "x", "model": _Payload(marker)}, path)
    with pytest.raises(ValueError, match="refused, nothing in it was run") as info:
        load_checkpoint(path)
    assert str(path) in str(info.value) and not marker.exists()
    torch.save({"key": "x", "model": {"w": torch.zeros(2)}, "rng": np.random.default_rng(0).bit_generator.state}, path)
    assert load_checkpoint(path)["rng"]["bit_generator"] == "PCG64"  # plain data and tensors load


def test_the_evaluation_cache_is_json(tmp_path):
    pytest.importorskip("torch")
    from flowkit.eval.baselines import zero_flow
    from flowkit.eval.evaluation import evaluate, pairs_from_frames
    from flowkit.sim import make_sequence
    from flowkit.train.distill import DistillConfig
    from flowkit.train.distill import cached_report as _cached_report

    frames = make_sequence(3, frames=2)
    cfg = DistillConfig(work=tmp_path)
    calls = []

    def compute():
        calls.append(1)
        return evaluate(zero_flow, pairs_from_frames(frames), name="zero flow")

    first = _cached_report(cfg, "t", "k1", compute)
    path = tmp_path / "eval" / "reports" / "t.json"
    stored = json.loads(path.read_text())
    assert stored["key"] == "k1" and stored["report"]["method"] == "zero flow"
    again = _cached_report(cfg, "t", "k1", compute)
    assert len(calls) == 1 and again.to_json() == first.to_json()
    _cached_report(cfg, "t", "k2", compute)  # another key: recomputed
    assert len(calls) == 2


# -- training checkpoints --------------------------------------------------------------------------

def test_checkpoints_are_also_time_based(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    from dataclasses import replace

    from flowkit.runtime.preprocess import Grid
    from flowkit.sim import make_sequence
    from flowkit.train import data as D
    from flowkit.train import train_loop as L
    from flowkit.train.student import FastFlow3DConfig

    student = FastFlow3DConfig(name="t", grid=Grid(x_range=(-12.8, 12.8), y_range=(-12.8, 12.8), pillar_size=(0.8, 0.8)),
                               pillar_channels=4, encoder_channels=(4, 4, 4), encoder_blocks=(1, 1, 1), head_hidden=4)
    frames = make_sequence(3, frames=3)
    labels = [{"flow": f.flow, "valid": np.ones(len(f.flow), bool)} for f in frames[:-1]]
    samples = D.samples_from_frames(frames, labels, student.grid, "s")
    saved = []
    real_save = L._save
    monkeypatch.setattr(L, "_save", lambda path, state: (saved.append(state["state"]["step"]), real_save(path, state)))
    cfg = L.TrainConfig(steps=4, batch_size=1, warmup=1, checkpoint_every=1000, num_threads=1)
    L.train(samples, [], student, replace(cfg, checkpoint_seconds=0.0), tmp_path / "a.pt", progress=False)
    assert saved == [4]  # steps only: the last step
    saved.clear()
    L.train(samples, [], student, replace(cfg, checkpoint_seconds=1e-9), tmp_path / "b.pt", progress=False)
    assert saved == [1, 2, 3, 4]  # every step once the interval has passed
    assert L.config_hash(student, cfg, "") == L.config_hash(student, replace(cfg, checkpoint_seconds=5.0), "")


@pytest.mark.parametrize("with_c_library", [True, False])
def test_compressed_pcd_reads_with_and_without_the_lzf_library(tmp_path, monkeypatch, with_c_library):
    """The C decoder (python-neo-lzf) and the pure-Python one give the same points and the same errors."""
    import sys

    if with_c_library:
        pytest.importorskip("lzf")
    else:
        monkeypatch.setitem(sys.modules, "lzf", None)
    pts = np.random.default_rng(0).normal(0, 10, (300, 3)).astype(np.float32)
    raw = b"".join(np.ascontiguousarray(pts[:, j], "<f4").tobytes() for j in range(3))
    block = b"".join(bytes([len(raw[i:i + 32]) - 1]) + raw[i:i + 32] for i in range(0, len(raw), 32))
    header = f"{PCD_XYZ}WIDTH 300\nHEIGHT 1\nPOINTS 300\nDATA binary_compressed\n".encode()
    path = tmp_path / "c.pcd"
    path.write_bytes(header + struct.pack("<II", len(block), len(raw)) + block)
    assert np.array_equal(read_points(path), pts)
    bad = bytearray(block)
    bad[0] = 0xE0  # a back reference before any output
    path.write_bytes(header + struct.pack("<II", len(bad), len(raw)) + bytes(bad))
    with pytest.raises(ValueError, match="corrupt LZF"):
        read_points(path)
