"""benchmarks/heldout.py: the held-out scoring script runs end to end and its ratios mean what they say."""
from __future__ import annotations

import re

import pytest

from random_models import cpu_model
from scripts import load_script


def _heldout():
    return load_script("benchmarks/heldout.py")


def test_heldout_scores_models_and_ensembles_on_val_and_test(tmp_path, capsys):
    model = str(cpu_model())
    # A model averaged with itself is the model: its "vs first" interval must be exactly 1.
    rc = _heldout().main(["--work", str(tmp_path), "--models", model, f"{model}+{model}",
                          "--val", "1", "--test", "1", "--frames", "3", "--bootstrap", "20", "--threads", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "### sim VAL: 1 sequences (2 pairs)" in out and "### sim TEST: 1 sequences (2 pairs)" in out
    rows = [line for line in out.splitlines() if line.startswith("| cpu+cpu |")]
    assert len(rows) == 2  # one per split
    for row in rows:
        assert "[1.00, 1.00]" in row
    # Both splits score the same models: the first model's rows hold a finite mean.
    means = re.findall(r"^\| cpu \|.*\*\*([0-9.]+)\*\*", out, flags=re.M)
    assert len(means) == 2 and all(float(m) >= 0 for m in means)
    # The sequences were rendered into the work directory and are reused by the next call.
    assert sorted(p.name for p in (tmp_path / "sequences").iterdir()) == ["sim-test-2000000", "sim-val-1000000"]


def test_heldout_rejects_bad_arguments(tmp_path):
    heldout = _heldout()
    with pytest.raises(SystemExit):
        heldout.main(["--work", str(tmp_path), "--models", str(tmp_path / "missing.onnx")])
    with pytest.raises(SystemExit):
        heldout.main(["--work", str(tmp_path), "--models", str(cpu_model()), "--val", "0"])
