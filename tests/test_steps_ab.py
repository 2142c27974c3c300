"""benchmarks/steps_ab.py: a revision's steps load beside the working tree's, and the same code gives the same flow."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from scripts import load_script

ROOT = Path(__file__).resolve().parents[1]


def _git(*args):
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=False)


@pytest.fixture()
def in_a_checkout(monkeypatch):
    if shutil.which("git") is None or _git("rev-parse", "HEAD").returncode != 0:
        pytest.skip("not a git checkout")
    monkeypatch.chdir(ROOT)


def test_head_against_the_working_tree_prints_every_pair(in_a_checkout, capsys, monkeypatch):
    pytest.importorskip("scipy")
    bench = load_script("benchmarks/steps_ab.py")
    monkeypatch.setattr(bench, "real_pairs", list)  # sim pairs only: quick, and the same everywhere
    assert bench.main(["HEAD", "--repeats", "1", "--sim", "1"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| sim")]
    assert len(rows) == 3
    same = _git("diff", "--quiet", "HEAD", "--", *(f"flowkit/runtime/{m}.py" for m in ("refine", "gate", "steps")))
    if same.returncode == 0:  # the working tree's steps are HEAD's: not one row may differ
        assert all(line.rstrip(" |").endswith("| 0") for line in rows), rows


def test_an_unknown_revision_is_an_error(in_a_checkout):
    bench = load_script("benchmarks/steps_ab.py")
    with pytest.raises(subprocess.CalledProcessError):
        bench.load_revision("no-such-revision-xyz")
