"""Teacher speed and quality: NSFP and EulerFlow against the nearest-neighbour baseline.

Measures, on held-out synthetic test sequences (``flowkit.sim`` test split)
and on the real Argoverse 2 pair:

- ``quality``: mean Dynamic Normalized EPE and per-class tables for
  EulerFlow, NSFP, nearest neighbour and zero flow on the same frames.
- ``real``: NSFP on the real pair a (already ground-removed and compensated).
- (in ``quality``) EulerFlow quality and time vs sequence length (5, 10, 20 frames).
- (in ``quality``) EulerFlow quality and time vs its epoch budget, scored during the fit.
- (in ``quality``) drift of Euler-integrated point tracks on movers over 10+ frames.
- ``profile``: where the time of one fit goes (cProfile, grouped).
- ``clips`` (not in the default run): NSFP (or ``--clips-teacher eulerflow``) on every real raw pair and on pair a, through
  ``flowkit.eval.real_checks``: phantom motion, Chamfer after warping, pair a's score and vehicle speeds.

Usage: ``python benchmarks/teachers.py [profile real quality] [--threads 2] [--json OUT]
[--nsfp-config paper|JSON]``; ``--nsfp-config`` sets NSFP fields over the CPU default (``paper``:
the published dense-cloud settings, ``flowkit.train.teachers.nsfp.PAPER_DENSE``).
Times are wall-clock on whatever else the machine is running; each table
also shows a baseline timed in the same run.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import time
from pathlib import Path

import numpy as np

from flowkit.data.frame import ego_motion
from flowkit.data.locations import labelled_pair
from flowkit.eval.baselines import nearest_neighbor_flow, zero_flow
from flowkit.eval.metrics import BucketedEPE
from flowkit.runtime.geometry import transform
from flowkit.sim import CLASS_NAMES, make_sequence, split_seeds

REAL = labelled_pair()
META_ORDER = ("CAR", "OTHER_VEHICLES", "PEDESTRIAN", "WHEELED_VRU")


def compensated(frame_t, frame_t1, flow):
    """Object motion in frame t's axes from an AV2-convention flow (``Frame.flow_compensated``'s convention)."""
    T = ego_motion(frame_t, frame_t1)
    p = frame_t.xyz.astype(np.float64)
    return ((flow - (transform(T, p) - p)) @ T[:3, :3]).astype(np.float32)


def evaluate(frames, flows, metric=None):
    """Add frames[t] with AV2-convention ``flows[t]`` to a BucketedEPE (non-ground points, gt labels)."""
    metric = metric or BucketedEPE(CLASS_NAMES)
    for t, flow in enumerate(flows):
        f0, f1 = frames[t], frames[t + 1]
        pts = transform(ego_motion(f0, f1), f0.xyz.astype(np.float64))
        mask = ~f0.is_ground & np.isfinite(flow).all(axis=1)
        metric.update(pts, f0.flow_compensated, compensated(f0, f1, np.nan_to_num(flow)), f0.classes, mask=mask)
    return metric


def baseline_flows(frames, method):
    return [method(frames[t].xyz, frames[t + 1].xyz, ego_motion=ego_motion(frames[t], frames[t + 1]))
            for t in range(len(frames) - 1)]


def teacher_flows(frames, teacher):
    from flowkit.train.teachers import label_frames

    t0 = time.perf_counter()
    labels = label_frames(frames, teacher)
    return [lab["flow"] for lab in labels], time.perf_counter() - t0


def row(name, metric, seconds=None):
    r = metric.result()
    per = {k: r.per_class.get(k, {}) for k in META_ORDER}
    return {"method": name, "mean_dynamic_norm_epe": r.mean_dynamic_norm_epe, "seconds": seconds,
            "per_class": per, "markdown": r.to_markdown()}


def print_rows(title, rows):
    print(f"\n## {title}\n")
    print("| method | mean Dynamic Norm. EPE | seconds |")
    print("| --- | --- | --- |")
    for r in rows:
        s = "" if r["seconds"] is None else f"{r['seconds']:.1f}"
        print(f"| {r['method']} | {r['mean_dynamic_norm_epe']:.4f} | {s} |")
    for r in rows:
        print(f"\n### {r['method']}\n\n{r['markdown']}")
    sys.stdout.flush()


# ----------------------------------------------------------------------------- sections
QUICK_EF = dict(width=32, depth=3, max_epochs=3, sample=256)
QUICK_NSFP = dict(width=32, depth=3, max_iters=5, sample=256)


def ef_config(args, **over):
    return {"num_threads": args.threads, **(QUICK_EF if args.quick else {}), **over}


def nsfp_config(args, **over):
    return {"num_threads": args.threads, **(QUICK_NSFP if args.quick else {}), **args.nsfp_config, **over}


def nsfp_overrides(text: str) -> dict:
    """``--nsfp-config``: ``paper`` (the published dense-cloud settings) or a JSON object."""
    from flowkit.train.teachers.nsfp import PAPER_DENSE

    return dict(PAPER_DENSE) if text == "paper" else json.loads(text)


def quality_and_length(args, out):
    """One 20-frame test sequence: all methods on the same pairs; EulerFlow on 5/10/20-frame prefixes."""
    from flowkit.train.teachers import NSFP, EulerFlow

    seed = split_seeds("test", 1)[0]
    frames = make_sequence(seed, frames=args.frames)
    pairs = list(range(0, args.frames - 1, args.nsfp_every))  # NSFP is run on these pairs only

    def on_pairs(flows):
        m = BucketedEPE(CLASS_NAMES)
        for t in pairs:
            evaluate(frames[t:t + 2], [flows[t]], m)
        return m

    rows_all, rows_pairs = [], []
    t0 = time.perf_counter()
    nn = baseline_flows(frames, nearest_neighbor_flow)
    t_nn = time.perf_counter() - t0
    zero = baseline_flows(frames, zero_flow)
    from flowkit.train.teachers import prepare_frames
    from flowkit.train.teachers.sequence import to_frame_flow

    # The 20-frame fit, timed end to end like label_frames (ground removal, compensation,
    # fit, conversion), and scored at epoch checkpoints for the budget curve.
    ef = EulerFlow(**ef_config(args))
    budget_rows, paused = [], [0.0]
    t0, c0 = time.perf_counter(), time.process_time()
    prep = prepare_frames(frames)

    def checkpoint(epoch, loss):
        if epoch in args.budgets:
            t1 = time.perf_counter()
            flows = [to_frame_flow(prep, t, f) for t, f in enumerate(ef.current_flows())]
            r = evaluate(frames, flows).result()
            budget_rows.append({"epochs": epoch, "seconds": t1 - t0 - paused[0], "loss": loss,
                                "mean_dynamic_norm_epe": r.mean_dynamic_norm_epe, "per_class": r.per_class})
            paused[0] += time.perf_counter() - t1

    motion = ef.fit(prep.clouds, callback=checkpoint)
    ef_flows = [to_frame_flow(prep, t, f) for t, f in enumerate(motion)]
    t_ef, cpu_ef = time.perf_counter() - t0 - paused[0], time.process_time() - c0
    out["eulerflow_stats"] = {**ef.stats_, "wall_s": t_ef, "process_cpu_s": cpu_ef}
    out["eulerflow_history"] = ef.history_
    print_budget(budget_rows, len(frames), ef.stats_)
    out["budget"] = budget_rows
    nsfp_flows, nsfp_times = {}, []
    nsfp_stats = []
    for t in pairs:
        m = NSFP(**nsfp_config(args))
        t1 = time.perf_counter()
        motion = m.fit(prep.clouds[t], prep.clouds[t + 1])
        nsfp_times.append(time.perf_counter() - t1)
        print(f"NSFP pair {t}: {nsfp_times[-1]:.1f} s wall, {m.stats_['cpu_s']:.1f} s CPU, "
              f"{m.stats_['iterations']} iterations (best {m.stats_['best_iteration']})", flush=True)
        nsfp_flows[t] = to_frame_flow(prep, t, motion)
        nsfp_stats.append(m.stats_)
    out["nsfp_stats"] = nsfp_stats
    full_nsfp = [nsfp_flows.get(t) for t in range(len(frames) - 1)]
    rows_pairs = [row(f"EulerFlow ({args.frames} frames)", on_pairs(ef_flows), t_ef / (len(frames) - 1)),
                  row("NSFP", on_pairs(full_nsfp), float(np.median(nsfp_times))),
                  row("nearest neighbour", on_pairs(nn), t_nn / (len(frames) - 1)),
                  row("zero flow (ego motion only)", on_pairs(zero))]
    print_rows(f"Quality on sim test seed {seed}, pairs {pairs} (seconds = per pair; EulerFlow's is "
               f"its sequence time / {len(frames) - 1})", rows_pairs)
    out["quality_pairs"] = rows_pairs
    print(f"\nEulerFlow {args.frames}-frame sequence: {t_ef:.1f} s wall, {cpu_ef:.1f} s process CPU "
          f"({ef.stats_['epochs']} epochs, best {ef.stats_['best_epoch']}); NSFP median {np.median(nsfp_times):.1f} s/pair; "
          f"nearest neighbour {t_nn:.2f} s for all pairs")
    rows_all.append(row(f"EulerFlow, {args.frames} frames", evaluate(frames, ef_flows), t_ef))
    rows_all.append(row("nearest neighbour", evaluate(frames, nn), t_nn))
    # Sequence length: fit on prefixes, score on the pairs every prefix covers and on all its own.
    common = range(min(args.lengths) - 1)
    length_rows = []
    for n in args.lengths:
        if n == args.frames:
            flows, secs = ef_flows, t_ef
        else:
            flows, secs = teacher_flows(frames[:n], EulerFlow(**ef_config(args)))
        m = BucketedEPE(CLASS_NAMES)
        for t in common:
            evaluate(frames[t:t + 2], [flows[t]], m)
        own = evaluate(frames[:n], flows)
        length_rows.append({"frames": n, "seconds": secs, "first4": m.result().mean_dynamic_norm_epe,
                            "own": own.result().mean_dynamic_norm_epe,
                            "per_class_first4": m.result().per_class})
    print("\n## EulerFlow vs sequence length (same sequence, prefixes)\n")
    print(f"| frames | seconds | mean Dyn. Norm. EPE, first {len(common)} pairs | mean Dyn. Norm. EPE, all its pairs |")
    print("| --- | --- | --- | --- |")
    for r in length_rows:
        print(f"| {r['frames']} | {r['seconds']:.1f} | {r['first4']:.4f} | {r['own']:.4f} |")
    out["length"] = length_rows
    out["track"] = track_drift(frames, prep, ef)


def _box_pose(box):
    """4x4 ego <- box from an (x y z l w h yaw cls id) row."""
    from flowkit.runtime.geometry import yaw_transform

    return yaw_transform(box[6], box[0], box[1], box[2])


def track_drift(frames, prep, ef, horizons=(1, 5, 10, 15)):
    """Drift of Euler tracks from frame 0 vs the true positions of the same object points."""
    from flowkit.runtime.geometry import invert_rigid

    f0 = frames[0]
    speed = np.linalg.norm(f0.flow_compensated, axis=1)
    moving = (f0.instance > 0) & (speed > 0.05) & prep.keep[0]
    pts0 = f0.xyz[moving]
    ids = f0.instance[moving]
    start = transform(prep.to_common[0], pts0.astype(np.float64)).astype(np.float32)
    last = max(h for h in horizons if h < len(frames))
    tracks = ef.track(start, 0, last)
    rows = []
    for h in horizons:
        if h > last:
            continue
        truth = np.full_like(start, np.nan, dtype=np.float64)
        for tid in np.unique(ids):
            b0 = f0.boxes[f0.boxes[:, 8] == tid]
            bh = frames[h].boxes[frames[h].boxes[:, 8] == tid]
            if not len(b0) or not len(bh):
                continue  # object left the scene
            sel = ids == tid
            local = transform(invert_rigid(_box_pose(b0[0])), pts0[sel].astype(np.float64))
            truth[sel] = transform(prep.to_common[h] @ _box_pose(bh[0]), local)
        ok = np.isfinite(truth).all(axis=1)
        drift = np.linalg.norm(tracks[h][ok] - truth[ok], axis=1)
        travelled = np.linalg.norm(truth[ok] - start[ok], axis=1)
        rows.append({"frames": h, "points": int(ok.sum()), "median_drift_m": float(np.median(drift)),
                     "mean_drift_m": float(drift.mean()), "median_travelled_m": float(np.median(travelled))})
    print("\n## EulerFlow point tracks from frame 0 (moving object points)\n")
    print("| horizon (frames) | points | median drift (m) | mean drift (m) | median distance travelled (m) |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['frames']} | {r['points']} | {r['median_drift_m']:.3f} | {r['mean_drift_m']:.3f} | {r['median_travelled_m']:.2f} |")
    return rows


def print_budget(rows, n_frames, stats):
    print(f"\n## EulerFlow vs epoch budget ({n_frames}-frame test sequence, scored during the fit; "
          f"stopped after {stats['epochs']} epochs, best {stats['best_epoch'] + 1}; seconds exclude scoring)\n")
    print("| epochs | optimizer steps | seconds | loss | mean Dyn. Norm. EPE | CAR | PEDESTRIAN | WHEELED_VRU |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        pc = r["per_class"]
        print(f"| {r['epochs']} | {r['epochs'] * n_frames} | {r['seconds']:.1f} | {r['loss']:.3f} | "
              f"{r['mean_dynamic_norm_epe']:.4f} | {pc['CAR'][1]:.3f} | {pc['PEDESTRIAN'][1]:.3f} | {pc['WHEELED_VRU'][1]:.3f} |")
    sys.stdout.flush()


def real(args, out):
    """NSFP on the real pair a (already ground-removed and compensated) vs nearest neighbour."""
    from flowkit.eval.metrics import AV2_CATEGORIES
    from flowkit.train.teachers import NSFP

    if not REAL.exists():
        print(f"\n(real pair not found at {REAL}; skipped)")
        return
    with np.load(REAL) as d:
        data = {k: d[k] for k in d.files}

    def score(pred):
        m = BucketedEPE(AV2_CATEGORIES)
        m.update(data["pc0"], data["flow"], pred, data["classes"].astype(np.int64), mask=data["flow_valid"])
        return m

    rows, times = [], []
    for rep in range(args.real_runs):
        m = NSFP(**nsfp_config(args, seed=rep))
        t0 = time.perf_counter()
        flow = m.fit(data["pc0"], data["pc1"])
        times.append(time.perf_counter() - t0)
        st = m.stats_
        # The iteration it stopped at, and the one whose weights it kept: a fit stopped by
        # patience long before its budget ran out had not fitted the movers yet.
        rows.append(row(f"NSFP seed {rep} ({st['iterations']} iterations, best {st['best_iteration']})",
                        score(flow), times[-1]))
        out.setdefault("real_nsfp_stats", []).append(st)
    t0 = time.perf_counter()
    nn = nearest_neighbor_flow(data["pc0"], data["pc1"], remove_ground=False)
    rows.append(row("nearest neighbour", score(nn), time.perf_counter() - t0))
    rows.append(row("zero flow", score(np.zeros_like(data["pc0"]))))
    cpu = [st["cpu_s"] for st in out["real_nsfp_stats"]]
    if args.real_runs > 1:  # one fit says little: the seed moves the car's score by a factor of ten
        fits = rows[:args.real_runs]
        for name, get in (("mean", lambda r: r["mean_dynamic_norm_epe"]),
                          ("CAR", lambda r: (tuple(r["per_class"]["CAR"]) or (0, float("nan")))[1])):
            v = np.array([get(r) for r in fits])
            print(f"NSFP over {len(v)} seeds, {name}: median {np.median(v):.3f}, min {v.min():.3f}, max {v.max():.3f}")
    print_rows(f"Real AV2 pair a ({len(data['pc0'])} + {len(data['pc1'])} points); NSFP median "
               f"{np.median(times):.1f} s wall, {np.median(cpu):.1f} s process CPU over {len(times)} run(s), "
               f"{np.median(times) / rows[-2]['seconds']:.0f}x the nearest-neighbour time", rows)
    out["real"] = rows


def teacher_predict(teacher: str, cfg: dict):
    """A teacher as a ``predict(pc_t, pc_t1, ego_motion)`` on raw sweeps: ground removed from both
    clouds (``flowkit.runtime.ground``; skipped for a ground-free pair), ``pc_t`` moved by the ego motion,
    the teacher fitted on what is left (EulerFlow on the two frames as a sequence); ground rows get
    the ego motion alone."""
    from flowkit.runtime.ground import ground_mask
    from flowkit.train.teachers import NSFP, EulerFlow

    def fit(a, b):
        return NSFP(**cfg).fit(a, b) if teacher == "nsfp" else EulerFlow(**cfg).fit([a, b])[0]

    def build(ground_removed):
        def predict(pc_t, pc_t1, ego_motion=None):
            a, b = np.asarray(pc_t[:, :3], np.float64), np.asarray(pc_t1[:, :3], np.float64)
            T = np.eye(4) if ego_motion is None else ego_motion
            moved = transform(T, a)
            flow = moved - a
            keep_a = np.ones(len(a), bool) if ground_removed else ~ground_mask(a)
            keep_b = np.ones(len(b), bool) if ground_removed else ~ground_mask(b)
            flow[keep_a] += fit(moved[keep_a], b[keep_b])
            return flow.astype(np.float32)
        return predict
    return build


def clips(args, out):
    """A teacher (NSFP by default; ``--clips-teacher eulerflow``: the pipeline's EulerFlow config,
    steps included) on every real raw pair (phantom motion, Chamfer after warping) and on pair a
    (score, vehicle speeds): flowkit.eval.real_checks with the same ego motion for every method."""
    from flowkit.eval import real_checks as rc
    from flowkit.eval.evaluation import pairs_from_real
    from flowkit.train.distill import TEACHER_CONFIGS

    raw = [rc.with_ego_motion(p) for p in rc.raw_pairs()]
    labelled = list(pairs_from_real(REAL)) if REAL.exists() else None
    if args.clips_teacher == "nsfp":
        cfg = nsfp_config(args)
        label = "(--quick)" if args.quick else json.dumps(args.nsfp_config) if args.nsfp_config else "(CPU default)"
        name = f"NSFP {label}"
    else:
        cfg = {**TEACHER_CONFIGS["eulerflow"], "num_threads": args.threads}
        name = "EulerFlow (pipeline config, steps on)"
    t0 = time.perf_counter()
    results = {name: rc.check_method(teacher_predict(args.clips_teacher, cfg), raw, labelled)}
    print(f"\n## {name} on the real pairs ({time.perf_counter() - t0:.0f} s for {len(raw) + bool(labelled)} fits)\n")
    print(rc.markdown(results))
    out.setdefault("clips", {}).update(results)


def profile(args, out):
    """cProfile of one short EulerFlow fit and one NSFP fit, grouped by where the time goes."""
    from flowkit.train.teachers import NSFP, EulerFlow, prepare_frames

    frames = make_sequence(split_seeds("test", 3)[2], frames=5)
    prep = prepare_frames(frames)
    EulerFlow(**ef_config(args, max_epochs=1, sample=64)).fit(prep.clouds[:2])  # imports and first-call set-up
    for name, fn in (("EulerFlow, 5 frames, 5 epochs",
                      lambda: EulerFlow(**ef_config(args, max_epochs=5, patience=100)).fit(prep.clouds)),
                     ("NSFP, 100 iterations",
                      lambda: NSFP(**nsfp_config(args, max_iters=100)).fit(prep.clouds[0], prep.clouds[1]))):
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.enable()
        fn()
        prof.disable()
        total = time.perf_counter() - t0
        stats = pstats.Stats(prof)
        spent = {}
        for (file, _, func), (_, _, tt, _, _) in stats.stats.items():
            label = f"{file}:{func}".lower()
            # scipy's cKDTree is compiled without profiling hooks, so its time shows up
            # as the self time of the Python function that calls it.
            if label.endswith("chamfer.py:_nn_sq"):
                key = "KD-tree queries (self time of _nn_sq)"
            elif label.endswith("chamfer.py:truncated_chamfer"):
                key = "KD-tree builds over the moving sample (self time of truncated_chamfer)"
            elif label.endswith("chamfer.py:__init__"):
                key = "KD-tree builds of the targets, once"
            elif "run_backward" in label:
                key = "MLP backward (autograd engine)"
            elif "ckdtree" in label and "query" in label:
                key = "KD-tree queries"
            elif "ckdtree" in label:
                key = "KD-tree builds"
            elif "torch._c._nn.linear" in label or "relu" in label or "addmm" in label:
                key = "MLP forward (linear + relu)"
            elif "adam" in label:
                key = "Adam step"
            elif "numpy" in label and ("choice" in label or "permutation" in label):
                key = "sampling"
            else:
                key = "other (Python glue, loss arithmetic, tensor copies)"
            spent[key] = spent.get(key, 0.0) + tt
        print(f"\n## Profile: {name} ({total:.1f} s wall)\n")
        print("| part | seconds (self time) | share |")
        print("| --- | --- | --- |")
        for k, v in sorted(spent.items(), key=lambda kv: -kv[1]):
            print(f"| {k} | {v:.2f} | {100 * v / total:.0f}% |")
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(8)
        out.setdefault("profile", {})[name] = {"total_s": total, "groups": spent, "top": s.getvalue()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sections", nargs="*", default=["profile", "real", "quality"],
                   help="quality (includes the epoch budget, sequence length and tracks), real, profile, clips")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--lengths", type=int, nargs="+", default=[5, 10, 20])
    p.add_argument("--nsfp-every", type=int, default=7, help="run NSFP on every k-th pair of the sequence")
    p.add_argument("--budgets", type=int, nargs="+", default=[2, 5, 10, 20, 30, 40, 60, 80],
                   help="epochs at which the main EulerFlow fit is scored")
    p.add_argument("--real-runs", type=int, default=1)
    p.add_argument("--json", default=None, help="also write all results here")
    p.add_argument("--quick", action="store_true", help="tiny teacher configs: checks the script runs, numbers mean nothing")
    p.add_argument("--clips-teacher", choices=("nsfp", "eulerflow"), default="nsfp",
                   help="the teacher of the clips section")
    p.add_argument("--nsfp-config", type=nsfp_overrides, default={},
                   help="NSFP settings over the CPU default: 'paper' or a JSON object, e.g. '{\"lr\": 0.003}'")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    out = {"args": vars(args)}
    for s in args.sections:
        {"quality": quality_and_length, "real": real, "profile": profile, "clips": clips}[s](args, out)
        if args.json:  # after every section, so a long run keeps what it has
            Path(args.json).write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
