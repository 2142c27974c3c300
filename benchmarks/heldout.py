"""Score student models on many held-out sim sequences, with bootstrap intervals over sequences.

    python benchmarks/heldout.py --work WORK --models A.onnx [B.onnx ...] [--val 10] [--test 12]
    python benchmarks/heldout.py --work WORK --models A.onnx A.onnx+B.onnx --real-pair PAIR.npz

The distillation's card scores on ``--sim-test`` sequences (3 by default, 27 pairs); with one
or two objects of a class per sequence, that is too few to tell two recipes apart. This
script renders (or reuses, from ``WORK/sequences``) the first ``--val`` sequences of
the sim VAL split and the first ``--test`` of the TEST split, scores every model on
each sequence against the exact flow, and pools the sequences the way the metric
pools pairs. The VAL split is the one to choose a recipe on; the TEST split is
for reporting. The teacher's row uses the test sequences the distillation's
evaluation has labelled (``WORK/eval/<teacher>``; label more with
``--label-teacher``, minutes per sequence), and every ratio to the teacher is
taken over exactly those sequences.

Intervals: a bootstrap over sequences (resampled with replacement, the same draw for
every model), 5th to 95th percentile. "vs first" is each model's pooled score over
the first model's on the same draw: an interval that excludes 1.0 is a difference
the sequences support.

A model written ``A.onnx+B.onnx`` is the ensemble of those students: the mean of
their ``predict`` outputs (a measurement of what averaging would give; each member
runs its own preprocessing, so its latency is the sum of the members'). Students are compared
on what they learned: a plain ``A.onnx`` runs without the rigid refinement
(``Estimator(..., refine=False)``; the static gate stays on). ``A.onnx@refine`` is ``A`` as
``predict`` runs it, with the refinement (:mod:`flowkit.runtime.refine`); ``A.onnx@refine{"max_fit_points": 400}``
overrides fields of :class:`flowkit.RefineConfig` (a JSON object), to compare settings.
``--nsfp-stride K`` compares every model with NSFP on every K-th pair of the test
sequences whose NSFP fits the distillation's evaluation has stored
(``WORK/eval/nsfp``, the pipeline's ``--nsfp-stride``), with an interval over
those sequences; ``--label-nsfp`` fits the missing ones first. Without stored fits the
models are still scored on those pairs (the pairs of a model card's NSFP subset row). ``--real-pair`` also scores every model on a real labelled pair. ``--train N`` scores
the first N TRAIN sequences too, with the pseudo-labels themselves as the teacher row:
a student that matches its labels there but not on TEST generalises, rather than fits,
badly.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from flowkit.eval.metrics import DYNAMIC_META_CLASSES as CLASSES

REFINE = "@refine"


def split_spec(spec: str) -> tuple:
    """``(model files, refine)`` of a model spec: ``A.onnx``, ``A.onnx+B.onnx``, ``A.onnx@refine`` or
    ``A.onnx@refine{JSON}``; ``refine`` is False or a :class:`flowkit.RefineConfig`.

    Raises ValueError on a refine suffix that is not a JSON object of RefineConfig fields."""
    import json

    from flowkit.runtime.refine import RefineConfig

    files, sep, options = spec.partition(REFINE)
    if not sep:
        return files.split("+"), False
    try:
        overrides = json.loads(options) if options else {}
    except json.JSONDecodeError as e:
        raise ValueError(f"{spec!r}: what follows {REFINE} must be a JSON object ({e})") from None
    if not isinstance(overrides, dict):
        raise ValueError(f"{spec!r}: what follows {REFINE} must be a JSON object, got {options!r}")
    try:
        return files.split("+"), RefineConfig(**overrides)
    except TypeError as e:  # an unknown field
        raise ValueError(f"{spec!r}: {e}") from None


def model_files(spec: str) -> list:
    """The ONNX files of a model spec."""
    return split_spec(spec)[0]


def spec_name(spec: str) -> str:
    """The row name of a model spec: file stems, joined by ``+``, then the refine suffix as given."""
    files, sep, options = spec.partition(REFINE)
    return "+".join(Path(p).stem for p in files.split("+")) + sep + options.replace(" ", "")


def load_method(spec: str, threads: int):
    """``predict`` of one ONNX student, or the mean of several given as ``A.onnx+B.onnx``;
    a trailing ``@refine`` runs the member(s) with ``Estimator(..., refine=...)``."""
    from flowkit.eval import methods

    files, refine = split_spec(spec)
    members = [methods.model(p, threads=threads, refine=refine) for p in files]
    if len(members) == 1:
        return members[0]

    def mean_flow(pc_t, pc_t1, *, ego_motion=None):
        return np.mean([m(pc_t, pc_t1, ego_motion=ego_motion) for m in members], axis=0)

    return mean_flow


def per_sequence(method, sequences, name: str, frames_of, stride: int = 1) -> list:
    """One BucketedResult per sequence (in ``sequences`` order), on every ``stride``-th pair."""
    from flowkit.eval.evaluation import evaluate, pairs_from_frames
    from flowkit.train.distill import on_stride

    def pairs(seq):
        return [p for p in pairs_from_frames(frames_of(seq), name=seq) if on_stride(p, stride)]

    return [evaluate(method, pairs(seq), name=name).bucketed for seq in sequences]


def bootstrap(results: dict, draws: int, seed: int = 0) -> dict:
    """``{name: array of pooled scores, one per draw}``, the same sequence draws for every name."""
    from flowkit.eval.metrics import BucketedResult

    n = len(next(iter(results.values())))
    idx = np.random.default_rng(seed).integers(0, n, size=(draws, n))
    return {k: np.array([BucketedResult.pool([r[i] for i in draw]).mean_dynamic_norm_epe for draw in idx])
            for k, r in results.items()}


def _cell(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:.3f}"


def interval(x: np.ndarray) -> str:
    lo, hi = np.nanpercentile(x, [5, 95])
    return f"[{lo:.2f}, {hi:.2f}]"


def stored_teacher(store: Path, teacher: str, names: list, frames_of):
    """The teacher's flows stored under ``store`` for ``names`` as an evaluation method, and the names it covers."""
    from flowkit.train.distill import stored_method
    from flowkit.train.pseudolabel import DONE

    done = [n for n in names if (store / n / DONE).exists()]
    return stored_method(f"{teacher} (teacher)", store, {n: frames_of(n) for n in done})[1], done


def stored_nsfp(store: Path, names: list, frames_of, stride: int):
    """NSFP's stored fits on every ``stride``-th pair as an evaluation method, and the sequences it covers."""
    from flowkit.train.distill import stored_pair_method, strided_pairs
    from flowkit.train.pseudolabel import DONE

    # The pipeline stores one pair per entry; a sequence counts only when all its strided pairs are there.
    per_seq = {n: strided_pairs({n: frames_of(n)}, stride) for n in names}
    done = [n for n, sub in per_seq.items() if all((store / k / DONE).exists() for k in sub)]
    return stored_pair_method("nsfp", store, {k: f for n in done for k, f in per_seq[n].items()}), done


def ratio_table(results: dict, ref_name: str, draws: int) -> None:
    """Each model's pooled score over the reference method's, with a bootstrap interval over sequences."""
    from flowkit.eval.metrics import BucketedResult

    boot = bootstrap(results, draws, seed=1)
    ref = BucketedResult.pool(results[ref_name]).mean_dynamic_norm_epe
    print(f"| model | mean Dyn. Norm. EPE | / {ref_name} | interval |")
    print("| --- | ---: | ---: | ---: |")
    for k, r in results.items():
        if k != ref_name:
            p = BucketedResult.pool(r).mean_dynamic_norm_epe
            print(f"| {k} | {p:.3f} | {p / ref:.2f}x | {interval(boot[k] / boot[ref_name])} |")
    print(f"| {ref_name} | {ref:.3f} | 1.00x | - |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True, type=Path, help="a distillation work directory (--work)")
    ap.add_argument("--models", nargs="+", required=True,
                    help="ONNX students (A.onnx+B.onnx: their ensemble; A.onnx@refine: with rigid refinement, "
                         "A.onnx@refine{JSON}: with these RefineConfig fields); the first is the reference")
    ap.add_argument("--val", type=int, default=10, help="sim VAL sequences (default %(default)s)")
    ap.add_argument("--test", type=int, default=12, help="sim TEST sequences (default %(default)s)")
    ap.add_argument("--train", type=int, default=0,
                    help="also score the first N TRAIN sequences against their labels' quality (a fit check, not a test)")
    ap.add_argument("--teacher", default="eulerflow", choices=("eulerflow", "nsfp", "model"))
    ap.add_argument("--frames", type=int, default=None,
                    help="frames per sim sequence, as the work directory was made with (default: the pipeline's)")
    ap.add_argument("--label-teacher", action="store_true",
                    help="label the test sequences the teacher has not labelled yet (minutes each), with the "
                         "pipeline's default config for that teacher")
    ap.add_argument("--backend", choices=("local", "ray"), default="local",
                    help="--label-teacher's pseudo-labelling backend (ray: one worker per core)")
    ap.add_argument("--nsfp-stride", type=int, default=0,
                    help="also compare with NSFP's stored fits on every K-th test pair (the pipeline's "
                         "--nsfp-stride, 5 by default there; the fits are read as stored, whatever "
                         "NSFP config made them); 0: off")
    ap.add_argument("--label-nsfp", action="store_true",
                    help="fit NSFP on the --nsfp-stride test pairs it has not fitted yet (minutes each), with "
                         "the pipeline's default NSFP config, as the pipeline's evaluation stores them")
    ap.add_argument("--bootstrap", type=int, default=1000, help="bootstrap draws (default %(default)s)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--real-pair", type=Path, default=None, help="also score every model on this real pair (.npz)")
    args = ap.parse_args(argv)
    for flag in ("train", "nsfp_stride"):
        if getattr(args, flag) < 0:
            ap.error(f"--{flag.replace('_', '-')} must be >= 0, got {getattr(args, flag)}")
    for flag in ("val", "test", "bootstrap"):
        if getattr(args, flag) < 1:
            ap.error(f"--{flag} must be >= 1, got {getattr(args, flag)}")
    for m in args.models:
        try:
            split_spec(m)
        except ValueError as e:
            ap.error(str(e))
    missing = [p for m in args.models for p in model_files(m) if not Path(p).is_file()]
    if missing:
        ap.error(f"no such model file(s): {missing}")
    if args.real_pair is not None and not args.real_pair.is_file():
        ap.error(f"no such real pair: {args.real_pair}")
    if args.label_nsfp and not args.nsfp_stride:
        ap.error("--label-nsfp needs --nsfp-stride K (which test pairs to fit)")
    if args.frames is not None and args.frames < 2:
        ap.error(f"--frames must be >= 2, got {args.frames}")

    from flowkit.data.io import read_sequence
    from flowkit.eval.metrics import BucketedResult
    from flowkit.train import data as D

    # The frame count must be the work directory's: another count would render its sequences again.
    frames = D.SIM_FRAMES if args.frames is None else args.frames
    seq_dir = args.work / "sequences"
    counts = {"val": args.val, "test": args.test, "train": args.train}  # train: a fit check, never a test figure
    splits = {split: D.gather_sim(split, n, seq_dir, frames, workers=None) for split, n in counts.items() if n}
    cache = {}

    def frames_of(name):
        if name not in cache:
            cache[name] = read_sequence(next(s[name] for s in splits.values() if name in s))
        return cache[name]

    if args.label_teacher:
        from flowkit.train.distill import TEACHER_CONFIGS, DistillConfig, label

        cfg = DistillConfig(work=args.work, teacher=args.teacher, progress=True, backend=args.backend)
        label(cfg, splits["test"], args.teacher, dict(TEACHER_CONFIGS[args.teacher]), args.work / "eval" / args.teacher)
    if args.label_nsfp:
        from flowkit.train.distill import TEACHER_CONFIGS, DistillConfig, label, strided_pairs

        cfg = DistillConfig(work=args.work, teacher="nsfp", progress=True, backend=args.backend)
        sub = strided_pairs({name: frames_of(name) for name in splits["test"]}, args.nsfp_stride)
        label(cfg, sub, "nsfp", dict(TEACHER_CONFIGS["nsfp"]), args.work / "eval" / "nsfp")

    names = {m: spec_name(m) for m in args.models}
    if len(set(names.values())) < len(names):
        names = {m: m for m in args.models}
    for split, seqs in splits.items():
        results = {names[m]: per_sequence(load_method(m, args.threads), seqs, names[m], frames_of) for m in args.models}
        teacher_seqs = []
        if split != "val":
            # Test: the evaluation's teacher outputs; train: the pseudo-labels the students learnt from.
            store = args.work / ("eval" if split == "test" else "labels") / args.teacher
            method, teacher_seqs = stored_teacher(store, args.teacher, list(seqs), frames_of)
        print(f"\n### sim {split.upper()}: {len(seqs)} sequences ({sum(len(frames_of(s)) - 1 for s in seqs)} pairs), "
              f"exact flow; 90 % intervals from {args.bootstrap} bootstrap draws over sequences\n")
        boot = bootstrap(results, args.bootstrap)
        ref = next(iter(boot.values()))
        print("| model | " + " | ".join(CLASSES) + " | **mean Dyn. Norm. EPE** | interval | vs first | Static EPE (m) |")
        print("| --- |" + " ---: |" * (len(CLASSES) + 4))
        for k, r in results.items():
            p = BucketedResult.pool(r)
            cells = " | ".join(f"{p.per_class[c][1]:.3f}" for c in CLASSES)
            vs = "-" if boot[k] is ref else interval(boot[k] / ref)
            print(f"| {k} | {cells} | **{p.mean_dynamic_norm_epe:.3f}** | {interval(boot[k])} | {vs} | {p.mean_static_epe:.4f} |")
        if teacher_seqs:
            # Every model again on the teacher's sequences only, so the ratios compare like with like.
            keep = [i for i, s in enumerate(seqs) if s in teacher_seqs]
            sub = {k: [r[i] for i in keep] for k, r in results.items()}
            sub[method.__name__] = per_sequence(method, teacher_seqs, method.__name__, frames_of)
            teacher = BucketedResult.pool(sub[method.__name__])
            print(f"\nOn the {len(teacher_seqs)} {split} sequences the teacher has labelled: "
                  f"teacher {teacher.mean_dynamic_norm_epe:.3f} ("
                  + ", ".join(f"{c} {teacher.per_class[c][1]:.3f}" for c in CLASSES) + ")\n")
            ratio_table(sub, method.__name__, args.bootstrap)
        if split == "test" and args.nsfp_stride:
            k = args.nsfp_stride
            nsfp, nsfp_seqs = stored_nsfp(args.work / "eval" / "nsfp", list(seqs), frames_of, k)
            # Without fits the models are still scored on those pairs: a model card's NSFP subset row
            # (the pipeline's --nsfp-stride) is NSFP's score on exactly these pairs, so they compare.
            sub = {m: per_sequence(load_method(spec, args.threads), nsfp_seqs or list(seqs), m, frames_of, k)
                   for spec, m in names.items()}
            if nsfp_seqs:
                sub["nsfp"] = per_sequence(nsfp, nsfp_seqs, "nsfp", frames_of, k)
                p = BucketedResult.pool(sub["nsfp"])
                print(f"\nPairs 0, {k}, {2 * k}, ... of the {len(nsfp_seqs)} test sequences NSFP has fitted "
                      f"({len(nsfp.flows)} pairs): NSFP {p.mean_dynamic_norm_epe:.3f} ("
                      + ", ".join(f"{c} {p.per_class[c][1]:.3f}" for c in CLASSES) + ")\n")
                ratio_table(sub, "nsfp", args.bootstrap)
            else:
                from flowkit.train.distill import strided_pairs

                n_pairs = len(strided_pairs({q: frames_of(q) for q in seqs}, k))
                print(f"\nNo test sequence has NSFP fits on pairs 0, {k}, ... under {args.work / 'eval' / 'nsfp'}; "
                      f"the models on those pairs of all {len(seqs)} test sequences ({n_pairs} pairs), "
                      "to compare with an NSFP score of the same pairs made elsewhere:\n")
                ratio_table(sub, next(iter(sub)), args.bootstrap)
    if args.real_pair is not None:
        from flowkit.eval.evaluation import evaluate, pairs_from_real

        pairs = list(pairs_from_real(args.real_pair))
        print(f"\n### real pair {args.real_pair.name}\n")
        print("| model | " + " | ".join(CLASSES) + " | **mean Dyn. Norm. EPE** |")
        print("| --- |" + " ---: |" * (len(CLASSES) + 1))
        for m in args.models:
            r = evaluate(load_method(m, args.threads), pairs, name=names[m]).bucketed
            print(f"| {names[m]} | " + " | ".join(_cell(r.per_class[c][1]) for c in CLASSES)
                  + f" | **{r.mean_dynamic_norm_epe:.3f}** |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
