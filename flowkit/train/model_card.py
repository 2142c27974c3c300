"""Model card (Markdown + JSON) for a distilled student, written next to its ONNX file.

Every number in the card comes from the run's summary and evaluation
reports; nothing is typed in by hand.
"""
from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path

from flowkit.eval.evaluation import comparison_table
from flowkit.fileutil import atomic_write


def _write(path: Path, text: str) -> None:
    atomic_write(path, text.encode())  # readable like a plain open() file: a model card is meant to be read


# An absolute path: "/" at the start of a word (not inside "m/s", "1/2", "../x" or a URL), then
# at least one path component.
_ABSOLUTE_PATH = re.compile(r"(?<![\w.~/:\\-])/(?:[\w.@+=-]+/)*[\w.@+=-]+/?")


def no_machine_paths(text: str) -> str:
    """``text`` with every absolute path replaced by its last component (``/mnt/logs/a.onnx`` ->
    ``a.onnx``).

    The pipeline's summary already names the work directory ``WORK`` and gives paths inside the
    checkout relative to it; a path outside both (``--data /mnt/logs``, a teacher model under
    ``/tmp``) would otherwise reach the card with this machine's folders in it.
    """
    return _ABSOLUTE_PATH.sub(lambda m: m.group(0).rstrip("/").rsplit("/", 1)[-1], text)


def _f(x, digits=3) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _find(reports, prefix):
    return next((r for r in reports if r.method.startswith(prefix)), None)


def _ratios(reports, student_prefix) -> dict:
    s = _find(reports, student_prefix)
    if s is None:
        return {}
    base = s.bucketed.mean_dynamic_norm_epe
    out = {}
    for r in reports:
        if r is not s and r.bucketed.mean_dynamic_norm_epe and math.isfinite(r.bucketed.mean_dynamic_norm_epe):
            out[r.method] = base / r.bucketed.mean_dynamic_norm_epe
    return out


def _teacher_words(teacher: dict) -> str:
    if teacher["name"] != "model":
        return teacher["name"]
    return f"`{Path(teacher['config']['path']).name}` (a flowkit model as teacher: self-training)"


def _student_words(summary: dict) -> str:
    name = summary["student"]["config"]
    ens = summary.get("ensemble")
    return f"`{name}` config" if not ens else f"the mean of {ens['members']} `{name}` students (see Ensemble)"


def write_card(cfg, summary: dict, results: dict) -> tuple[Path, Path]:
    out = Path(cfg.out)
    md_path, json_path = out.with_suffix(".md"), out.with_suffix(".json")
    student_prefix = f"{cfg.run_name} (ONNX student)"
    sha = hashlib.sha256(out.read_bytes()).hexdigest()
    size_mb = out.stat().st_size / 1e6
    d, tr, lat = summary["data"], summary["training"], summary["latency"]
    sim, real = results.get("sim_test", []), results.get("real", [])
    sub = results.get("sim_test_subset", [])

    card = {
        "model": out.name, "sha256": sha, "size_mb": round(size_mb, 3),
        "summary": summary,
        "sim_test": {"reports": [r.to_json() for r in sim], "student_over_other_mean_dynamic_norm_epe": _ratios(sim, student_prefix)},
        "sim_test_nsfp_subset": {"nsfp_stride": cfg.nsfp_stride, "reports": [r.to_json() for r in sub],
                                 "student_over_other_mean_dynamic_norm_epe": _ratios(sub, student_prefix)},
        "real_pair": {"reports": [r.to_json() for r in real], "student_over_other_mean_dynamic_norm_epe": _ratios(real, student_prefix)},
        "real_checks": results.get("real_checks", {}),
    }
    _write(json_path, json.dumps(card, indent=1, default=lambda x: x.item() if hasattr(x, "item") else str(x)) + "\n")

    try:
        shown = out.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        shown = f"models/{out.name}" if out.parent.name == "models" else out.name  # no machine folders in the card
    teacher = _teacher_words(summary["teacher"])
    L = [f"# {out.name}: FastFlow3D student distilled from {teacher} pseudo-labels", ""]
    L += [f"- File: `{out.name}`, {size_mb:.2f} MB, sha256 `{sha[:16]}...`; self-describing flowkit ONNX "
          f"(`flowkit.Estimator('{shown}')`).",
          f"- Student: {_student_words(summary)}, {summary['student']['parameters']:,} parameters, "
          f"{summary['student']['macs_per_pair_on_val_pair'] / 1e9:.2f} GMAC per pair (measured on a validation pair).",
          "- Input: two clouds in one frame, or raw frames plus `ego_motion`; the runtime removes ground "
          "(`flowkit.runtime.ground.ground_mask`) and crops to the grid, as in training.",
          f"- Labels: none. Trained only on {teacher} pseudo-labels (ZeroFlow recipe).", ""]
    L += ["## Data", "",
          f"- Source: {d['source']}; {len(d['train_sequences'])} train sequences "
          f"({d['train_pairs']} pairs, mean {d['train_points_per_pair_mean']:.0f} non-ground points per cloud), "
          f"{d['frames_per_sequence'] or 'user'} frames each; train fraction {d['train_fraction']}.",
          f"- Validation: {len(d['val_sequences'])} sequences ({d['val_pairs']} pairs), scored against "
          f"{d['validation_target']}; logged only, the shipped weights are the last step's (their moving average with `--ema`).",
          f"- Test: {len(d['test_sequences'])} sim TEST-split sequences (disjoint seeds, never trained on) and the "
          f"real Argoverse 2 pair `{Path(cfg.real_pair).name if cfg.real_pair else '-'}`.", ""]
    L += ["## Teacher and student configs", "",
          f"- Teacher `{summary['teacher']['name']}`: `{json.dumps(summary['teacher']['config'])}`",
          f"- Training: `{json.dumps(tr['config'])}`",
          f"- {tr['steps']} steps x {tr['batch_size']} pairs = {tr['epochs']:.1f} epochs in {tr['train_seconds'] / 60:.1f} min; "
          f"training loss (speed-weighted EPE, m) {tr['loss_first']:.4f} at the start -> {tr['loss_last']:.4f} at the end.", ""]
    curve = summary.get("validation_curve")
    if curve:
        cols = [("train loss", "train_loss"), ("val EPE (m)", "epe"), ("val dynamic EPE (m)", "dynamic_epe")]
        if "raw_epe" in curve[0]:
            # A moving average of the weights was validated (and exported); the raw weights' figures sit beside it.
            L += ["The model is the moving average of the weights; the raw columns validate the last step's weights.", ""]
            cols += [("raw val EPE (m)", "raw_epe"), ("raw val dynamic EPE (m)", "raw_dynamic_epe")]
        L += ["| step | " + " | ".join(c for c, _ in cols) + " |", "| ---: " * (len(cols) + 1) + "|"]
        L += [f"| {v['step']} | " + " | ".join(_f(v[k], 4) for _, k in cols) + " |" for v in curve]
        L.append("")
    init = summary.get("init")
    if init:
        # A fine-tuned student: the data and steps above are only its last stage.
        L += ["## Starting weights", "",
              f"The student started from the weights of `{init['checkpoint']}` (sha256 `{init['sha256']}...`, "
              f"{init['steps']} steps, {init['weights']} weights), not from random ones; the Training figures "
              f"above count this run's steps only. Training config of those weights: "
              f"`{json.dumps(init['train_config'])}`. Invocations that trained them (time | command):", "",
              "```\n" + ("\n".join(init["invocations"]) or "(not recorded)") + "\n```", ""]
    ens = summary.get("ensemble")
    if ens:
        L += ["## Ensemble", "",
              f"The graph outputs the mean flow of {ens['members']} students of the `{summary['student']['config']}` "
              "config, run on the same voxelized input. The Data, Training and validation entries above "
              "describe this run's own student; the others come from these finished checkpoints:", ""]
        for o in ens["others"]:
            L += [f"- `{o['checkpoint']}` (sha256 `{o['sha256']}...`): {o['steps']} steps, {o['weights']} weights, "
                  f"training config `{json.dumps(o['train_config'])}`. Invocations that trained it (time | command):",
                  "", "```\n" + ("\n".join(o["invocations"]) or "(not recorded)") + "\n```", ""]
    if sim:
        L += [f"## Sim test ({sim[0].pairs} pairs; lower is better)", "", comparison_table(sim), "",
              "Teacher rows on sim data replay outputs computed earlier through the pseudo-label store, so "
              "their ms/pair is a lookup, not the teacher's cost (minutes per sequence or pair on 2 cores).", ""]
        rat = card["sim_test"]["student_over_other_mean_dynamic_norm_epe"]
        if rat:
            L += ["Student mean Dynamic Normalized EPE divided by each other method's: "
                  + ", ".join(f"{k} {v:.2f}x" for k, v in rat.items()), ""]
        s = _find(sim, student_prefix)
        if s is not None:
            L += ["Student per class (sim test):", "", s.bucketed.to_markdown(), ""]
    if sub:
        L += [f"## Sim test, NSFP subset (every {cfg.nsfp_stride}th pair of each test sequence: {sub[0].pairs} pairs)", "",
              "NSFP fits each pair from scratch, which costs minutes per pair on a shared 2-core CPU, so it "
              "runs on this subset; every method is scored again on exactly these pairs.", "",
              comparison_table(sub), ""]
        rat = card["sim_test_nsfp_subset"]["student_over_other_mean_dynamic_norm_epe"]
        if rat:
            L += ["Student / other on this subset: " + ", ".join(f"{k} {v:.2f}x" for k, v in rat.items()), ""]
    if real:
        L += ["## Real Argoverse 2 pair", "", comparison_table(real), ""]
        s = _find(real, student_prefix)
        if s is not None:
            L += ["Student per class (real pair):", "", s.bucketed.to_markdown(), ""]
    checks = results.get("real_checks")
    if checks:
        from flowkit.eval.real_checks import markdown

        L += ["## Real lidar, label-free", "",
              "The student as `predict` runs it, without the refinement, and the network alone, on the real raw "
              "pairs present (AV2 pair b and frames 0-1 of each real clip; `flowkit.eval.real_checks`; truly moving: "
              "a few percent) and, with `remove_ground=False`, the labelled pair:", "", markdown(checks), ""]
    L += ["## Latency", "",
          f"`Estimator.predict` on {lat['data']} ({lat['points']} points), {lat['threads']} threads, median of "
          f"{lat['runs']} runs: **{lat['median_ms']:.0f} ms** (nearest-neighbour baseline in the same run: "
          f"{lat['nearest_neighbour_median_ms']:.0f} ms, ratio {lat['ratio_vs_nearest_neighbour']:.2f}). "
          f"Per stage (ms): " + ", ".join(f"{k} {v:.0f}" for k, v in lat["median_ms_per_stage"].items())
          + f". Machine: {lat['machine']}.", ""]
    if summary.get("export_check"):
        e = summary["export_check"]
        L += [f"Export check: torch vs onnxruntime max abs diff {e['max_abs_diff_m']:.2e} m on {e['data']} "
              f"({e['num_points']} points).", ""]
    st = summary["stage_seconds"]
    L += ["## How it was made", "", f"```\n{summary['command']}\n```", ""]
    if len(summary.get("invocations", [])) > 1:
        L += ["Invocations that trained this checkpoint (time | command):", "",
              "```\n" + "\n".join(summary["invocations"]) + "\n```", ""]
    L += [
          "Wall time of this invocation per stage (s): " + ", ".join(f"{k} {v:.0f}" for k, v in st.items())
          + ". Stages resume: pseudo-labels, samples and checkpoints made by earlier runs with the same "
            "config are reused, so these times cover only the work left when this invocation started.", ""]
    L += ["## Limitations", "",
          "- Trained on synthetic lidar only (flowkit.sim, a VLP-32-like sensor on procedural streets); real "
          "streets, sensors and clutter differ, see the sim-to-real gap in the tables above.",
          "- Its quality is bounded by the teacher's pseudo-labels and by the small amount of training data a "
          "2-core CPU can label; ZeroFlow students need far more data to match or beat their teacher.",
          "- Ground and out-of-range points get ego-only flow by construction (the runtime's contract).",
          "- The metrics count only points within 35 m; the 0.4 m pillars of the cpu config blur small objects.",
          "- The teachers' default budgets (EulerFlow epochs, NSFP iterations) were chosen from measurements on "
          "sim test seed 2000000 and on the real pair a (docs/teachers.md), so the TEACHER rows on those data are "
          "not clean held-out numbers. The student was never trained or selected on test data.",
          ""]
    _write(md_path, no_machine_paths("\n".join(L)))
    return md_path, json_path
