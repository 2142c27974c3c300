"""benchmarks/heldout.py: the held-out scoring script runs end to end and its ratios mean what they say."""
from __future__ import annotations

import re

import numpy as np
import pytest
from random_models import cpu_model

from scripts import load_script


def _heldout():
    return load_script("benchmarks/heldout.py")


def test_heldout_scores_models_and_ensembles_on_val_and_test(tmp_path, capsys):
    model = str(cpu_model())
    # A model averaged with itself is the model: its "vs first" interval must be exactly 1.
    rc = _heldout().main(["--work", str(tmp_path), "--models", model, f"{model}+{model}", f"{model}@refine",
                          "--val", "1", "--test", "1", "--frames", "3", "--bootstrap", "20", "--threads", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "### sim VAL: 1 sequences (2 pairs)" in out and "### sim TEST: 1 sequences (2 pairs)" in out
    rows = [line for line in out.splitlines() if line.startswith("| cpu+cpu |")]
    assert len(rows) == 2  # one per split
    for row in rows:
        assert "[1.00, 1.00]" in row
    assert len([line for line in out.splitlines() if line.startswith("| cpu@refine |")]) == 2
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
    with pytest.raises(SystemExit):
        heldout.main(["--work", str(tmp_path), "--models", str(tmp_path / "missing.onnx") + "@refine"])
    for options in ('{"max_fit_pts": 400}', '{"max_fit_points": 0}', '[400]', '{max_fit_points: 400}'):
        with pytest.raises(SystemExit):  # unknown field, bad value, not an object, not JSON
            heldout.main(["--work", str(tmp_path), "--models", str(cpu_model()) + "@refine" + options])
    with pytest.raises(SystemExit):  # which pairs to fit is --nsfp-stride's
        heldout.main(["--work", str(tmp_path), "--models", str(cpu_model()), "--label-nsfp"])
    assert heldout.model_files("a.onnx+b.onnx@refine") == ["a.onnx", "b.onnx"]


def test_heldout_compares_with_stored_nsfp_fits(tmp_path, capsys):
    import json

    from flowkit.data.io import read_sequence
    from flowkit.eval.evaluation import evaluate, pairs_from_frames
    from flowkit.train.pseudolabel import DONE, write_label

    heldout = _heldout()
    model = str(cpu_model())
    args = ["--work", str(tmp_path), "--models", model, "--val", "1", "--test", "1", "--frames", "4",
            "--bootstrap", "20", "--threads", "1", "--nsfp-stride", "2"]
    assert heldout.main(args) == 0
    no_fits = capsys.readouterr().out
    assert "No test sequence has NSFP fits" in no_fits
    # The models are scored on those pairs all the same (pairs 0 and 2 of the sequence's 3).
    assert "of all 1 test sequences (2 pairs)" in no_fits
    # Store all-zero "NSFP" fits on pairs 0 and 2 of the 3, one entry per pair as the pipeline's
    # evaluation stores them; the NSFP row must be what all-zero flow scores on exactly those pairs.
    seq = "sim-test-2000000"
    pairs = [p for p in pairs_from_frames(read_sequence(tmp_path / "sequences" / seq), name=seq)
             if int(p.name.rsplit("/", 1)[1]) in (0, 2)]
    for pair in pairs:
        entry = tmp_path / "eval" / "nsfp" / f"{seq}-{int(pair.name.rsplit('/', 1)[1]):06d}"
        entry.mkdir(parents=True)
        n = len(pair.pc_t)
        write_label(entry, 0, {"flow": np.zeros((n, 3), np.float32), "valid": np.ones(n, bool),
                               "ground": np.zeros(n, bool)}, "k", "{}")
        (entry / DONE).write_text(json.dumps({"key": "k", "frames": 1}))

    def zeros(pc_t, pc_t1, *, ego_motion=None):
        return np.zeros((len(pc_t), 3), np.float32)

    expected = evaluate(zeros, pairs, name="zeros").bucketed.mean_dynamic_norm_epe
    assert heldout.main(args) == 0
    out = capsys.readouterr().out
    assert f"Pairs 0, 2, 4, ... of the 1 test sequences NSFP has fitted (2 pairs): NSFP {expected:.3f}" in out
    ratio_row = out[out.index("/ nsfp |"):].splitlines()[2]
    import flowkit

    # A plain model spec is the student without the refinement.
    mine = evaluate(flowkit.Estimator(model, num_threads=1, refine=False).predict, pairs,
                    name="cpu").bucketed.mean_dynamic_norm_epe
    assert ratio_row.startswith(f"| cpu | {mine:.3f} | {mine / expected:.2f}x |")
    assert f"| nsfp | {expected:.3f} | 1.00x | - |" in out
    assert f"| cpu | {mine:.3f} | 1.00x | - |" in no_fits[no_fits.index("No test sequence has NSFP fits"):]


def test_heldout_refine_options_reach_the_estimator(monkeypatch):
    heldout = _heldout()
    files, refine = heldout.split_spec('a.onnx+b.onnx@refine{"max_fit_points": 400, "start_scales": [1, 2]}')
    assert files == ["a.onnx", "b.onnx"]
    assert refine.max_fit_points == 400 and refine.start_scales == (1.0, 2.0) and refine.trim == 0.8
    assert heldout.split_spec("a.onnx@refine")[1].max_fit_points == 200
    assert heldout.split_spec("a.onnx")[1] is False
    assert heldout.spec_name('dir/a.onnx@refine{"max_fit_points": 400}') == 'a@refine{"max_fit_points":400}'
    from flowkit.eval import methods

    seen = []
    monkeypatch.setattr(methods, "model", lambda path, **kw: seen.append(kw["refine"]))
    heldout.load_method('m.onnx@refine{"iterations": 3}', threads=1)
    assert seen[0].iterations == 3

