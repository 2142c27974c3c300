"""Pseudo-label store (hash, atomic files, skip, resume, mismatch) and the Ray / in-process fan-out."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("tqdm")

from test_teachers import ConstantTeacher, ego_frames  # noqa: E402

from flowkit.runtime.ground import GroundConfig  # noqa: E402
from flowkit.train import pseudolabel as pl  # noqa: E402


class CountingTeacher(ConstantTeacher):
    """A pair teacher that counts its fits and can be told to die after some of them."""

    def __init__(self, motion=(0.2, 0.0, 0.0), die_after=None):
        super().__init__(motion)
        self.calls, self.die_after = 0, die_after

    def fit(self, pc_t, pc_t1):
        if self.die_after is not None and self.calls >= self.die_after:
            raise KeyboardInterrupt("killed")
        self.calls += 1
        return super().fit(pc_t, pc_t1)


def test_store_writes_reads_and_skips(tmp_path):
    frames, _ = ego_frames(4)
    teacher = CountingTeacher()
    assert pl.label_sequence("s", frames, teacher, tmp_path) == "labelled"
    assert teacher.calls == 3
    files = sorted(p.name for p in (tmp_path / "s").iterdir())
    assert files == ["000000.npz", "000001.npz", "000002.npz", "_done.json"]  # no temporaries left
    labels = pl.read_labels(tmp_path / "s")
    assert len(labels) == 3 and labels[0]["flow"].shape == frames[0].points.shape
    assert labels[0]["valid"].all()
    with np.load(tmp_path / "s" / "000001.npz") as d:
        key = str(d["key"])
        assert json.loads(str(d["teacher"]))["teacher"] == "nsfp"
    assert key == pl.label_key(teacher, frames, GroundConfig())
    # A re-run does no work.
    assert pl.label_sequence("s", frames, teacher, tmp_path) == "skipped"
    assert teacher.calls == 3


def test_key_changes_with_config_and_input():
    frames, _ = ego_frames(3)
    k = pl.label_key(ConstantTeacher([0.2, 0, 0]), frames, GroundConfig())
    assert k != pl.label_key(ConstantTeacher([0.3, 0, 0]), frames, GroundConfig())
    assert k != pl.label_key(ConstantTeacher([0.2, 0, 0]), frames, GroundConfig(max_height=0.4))
    frames[2].points[0, 0] += 1e-3
    assert k != pl.label_key(ConstantTeacher([0.2, 0, 0]), frames, GroundConfig())
    # Thread count and progress display do not change what is computed.
    from flowkit.train.teachers import NSFP

    assert pl.label_key(NSFP(num_threads=1), frames, GroundConfig()) == \
        pl.label_key(NSFP(num_threads=2, progress=True), frames, GroundConfig())


def test_labels_with_the_runtime_steps_go_through_the_store(tmp_path):
    from flowkit.train.teachers import NSFP

    frames, _ = ego_frames(3)
    small = dict(width=16, depth=2, max_iters=3, sample=256, num_threads=1)
    plain, stepped = NSFP(**small), NSFP(**small, steps=True)
    assert pl.label_key(plain, frames, GroundConfig()) != pl.label_key(stepped, frames, GroundConfig())
    assert pl.label_sequence("s", frames, stepped, tmp_path) == "labelled"
    assert pl.label_sequence("s", frames, NSFP(**stepped.config_dict()), tmp_path) == "skipped"
    with np.load(tmp_path / "s" / "000000.npz") as d:
        assert json.loads(str(d["teacher"]))["steps"] is True
    with pytest.raises(pl.LabelMismatchError):
        pl.label_sequence("s", frames, plain, tmp_path)


def test_other_config_is_never_reused_silently(tmp_path):
    frames, _ = ego_frames(3)
    pl.label_sequence("s", frames, CountingTeacher((0.2, 0, 0)), tmp_path)
    before = pl.read_labels(tmp_path / "s")
    other = CountingTeacher((0.5, 0, 0))
    with pytest.raises(pl.LabelMismatchError, match="another teacher config"):
        pl.label_sequence("s", frames, other, tmp_path)
    assert other.calls == 0
    assert pl.label_sequence("s", frames, other, tmp_path, overwrite=True) == "labelled"
    labels = pl.read_labels(tmp_path / "s", key=pl.label_key(other, frames, GroundConfig()))
    with pytest.raises(pl.LabelMismatchError):
        pl.read_labels(tmp_path / "s", key="0" * 64)
    # The overwrite stored the new teacher's flow, not the earlier labels.
    from flowkit.train.teachers import label_frames

    expected = label_frames(frames, ConstantTeacher((0.5, 0, 0)))
    for old, new, want in zip(before, labels, expected):
        ok = new["valid"]
        assert ok.any()
        np.testing.assert_allclose(new["flow"][ok], want["flow"][ok], atol=1e-5)
        assert np.abs(new["flow"][ok] - old["flow"][ok]).max() > 0.2


def test_killed_run_resumes(tmp_path):
    frames, _ = ego_frames(5)
    with pytest.raises(KeyboardInterrupt):
        pl.label_sequence("s", frames, CountingTeacher(die_after=2), tmp_path)
    names = sorted(p.name for p in (tmp_path / "s").iterdir())
    assert names == ["000000.npz", "000001.npz"]  # finished pairs only, no marker, no temporaries
    again = CountingTeacher()
    assert pl.label_sequence("s", frames, again, tmp_path) == "resumed"
    assert again.calls == 2  # pairs 2 and 3 only
    reference = tmp_path / "ref"
    pl.label_sequence("s", frames, CountingTeacher(), reference)
    for a, b in zip(pl.read_labels(tmp_path / "s"), pl.read_labels(reference / "s")):
        assert np.array_equal(a["flow"], b["flow"], equal_nan=True)


def test_bad_arguments(tmp_path):
    frames, _ = ego_frames(2)
    with pytest.raises(ValueError, match="teacher must be one of"):
        pl.pseudolabel({"a": frames}, teacher="nope", out_dir=tmp_path, backend="local")
    with pytest.raises(ValueError, match="backend"):
        pl.pseudolabel({"a": frames}, teacher="nsfp", out_dir=tmp_path, backend="spark")
    with pytest.raises(ValueError, match="unique"):
        pl.pseudolabel(["x/a", "y/a"], out_dir=tmp_path, backend="local")
    with pytest.raises(ValueError, match="at least two frames"):
        pl.label_sequence("a", frames[:1], CountingTeacher(), tmp_path)


def test_ray_and_local_give_identical_labels(tmp_path):
    ray = pytest.importorskip("ray")
    seqs = {"a": ego_frames(3, seed=1)[0], "b": ego_frames(3, seed=2)[0]}
    cfg = dict(width=16, depth=2, max_epochs=3, sample=128)
    local = pl.pseudolabel(seqs, teacher="eulerflow", teacher_config=cfg, out_dir=tmp_path / "local",
                           backend="local", progress=False)
    assert local == {"a": "labelled", "b": "labelled"}
    assert not ray.is_initialized()
    remote = pl.pseudolabel(seqs, teacher="eulerflow", teacher_config=cfg, out_dir=tmp_path / "ray",
                            backend="ray", num_cpus=2, progress=False)
    assert remote == {"a": "labelled", "b": "labelled"}
    assert not ray.is_initialized()  # the runtime it started is shut down
    for name in seqs:
        for x, y in zip(pl.read_labels(tmp_path / "local" / name), pl.read_labels(tmp_path / "ray" / name)):
            assert np.array_equal(x["flow"], y["flow"], equal_nan=True)
            assert np.array_equal(x["valid"], y["valid"])
    # The Ray output directory is a finished store: the in-process path skips it.
    again = pl.pseudolabel(seqs, teacher="eulerflow", teacher_config=cfg, out_dir=tmp_path / "ray",
                           backend="local", progress=False)
    assert again == {"a": "skipped", "b": "skipped"}


def test_cli_labels_a_sequence_directory(tmp_path, capsys):
    from flowkit.cli import main
    from flowkit.data.frame import Frame
    from flowkit.data.io import write_sequence

    frames, _ = ego_frames(3)
    write_sequence(tmp_path / "data" / "seq_a", [Frame(points=f.points, pose=f.pose, timestamp=0.1 * i)
                                                 for i, f in enumerate(frames)])
    args = ["pseudolabel", str(tmp_path / "data"), "--out", str(tmp_path / "out"), "--teacher", "nsfp",
            "--backend", "local", "--quiet", "--config", '{"width": 16, "depth": 2, "max_iters": 3, "sample": 64}']
    assert main(args) == 0
    assert "1 labelled" in capsys.readouterr().out
    labels = pl.read_labels(tmp_path / "out" / "seq_a")
    assert len(labels) == 2 and labels[0]["flow"].shape == (len(frames[0].points), 3)
    assert main(args) == 0 and "1 skipped" in capsys.readouterr().out
    bad = args[:-1] + ['{"widht": 16}']
    assert main(bad) == 2 and "widht" in capsys.readouterr().err
    # Values that would make the fit meaningless stop the run before any label is stored.
    for config, field in (('{"max_iters": -1}', "max_iters"), ('{"width": "x"}', "width")):
        out = tmp_path / f"bad-{field}"
        assert main(args[:3] + [str(out)] + args[4:-1] + [config]) == 2
        assert field in capsys.readouterr().err
        assert not (out / "seq_a" / "_done.json").exists()
    assert main(["pseudolabel", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
