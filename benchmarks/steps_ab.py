"""The steps after the network (gate, refinement, search) of a git revision against the working tree.

    python benchmarks/steps_ab.py REV [--repeats 9] [--sim 3] [--predict]

The network's outputs are taken once from a default ``flowkit.Estimator`` on the real pairs (pair a,
then the first pair of every raw real pair, with the same ego motion as ``benchmarks/real_check.py``)
and on the first pairs of ``--sim`` sim VAL sequences. ``flowkit/runtime/{refine,gate,steps}.py`` of
``REV`` are then loaded beside the working tree's (under other module names; the rest of flowkit is
the working tree's), and both versions' ``after_network`` run in turns on the same inputs, each
building its own tree. The script prints the median milliseconds per pair, their ratio, and how many
rows of the flow differ at all (NaN equal to NaN).

``--predict`` times the whole default ``predict`` on the real pairs instead, with the estimator's
steps swapped between the two versions in turns (the network, preprocessing and threads the same).
A tool for comparing code on one machine state: a ratio from one run means more than milliseconds
from two.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
import types

import numpy as np

_MODULES = ("refine", "gate", "steps")


def load_revision(rev: str) -> types.ModuleType:
    """``REV``'s flowkit/runtime/steps.py, importing ``REV``'s refine.py and gate.py (as ``rev_*`` modules)."""
    renames = [(f"flowkit.runtime.{m}", f"rev_{m}") for m in _MODULES]
    loaded = {}
    for name in _MODULES:  # steps imports the other two, so it comes last
        path = f"flowkit/runtime/{name}.py"
        src = subprocess.run(["git", "show", f"{rev}:{path}"], capture_output=True, text=True, check=True).stdout
        for a, b in renames:
            src = src.replace(a, b)
        module = types.ModuleType(f"rev_{name}")
        module.__file__ = path
        sys.modules[module.__name__] = module
        exec(compile(src, f"{rev}:{path}", "exec"), module.__dict__)  # noqa: S102 (a revision of our own code)
        loaded[name] = module
    return loaded


def real_pairs():
    from flowkit.data.locations import labelled_pair
    from flowkit.eval.real_checks import raw_pairs, with_ego_motion

    out = []
    if labelled_pair().exists():
        with np.load(labelled_pair()) as d:
            out.append(("pair_a", d["pc0"], d["pc1"], None))
    return out + [(p.name, p.pc_t, p.pc_t1, p.ego_motion) for p in map(with_ego_motion, raw_pairs())]


def captured(pairs) -> list:
    """[(name, after_network's first four arguments)] of a default predict on each pair."""
    import flowkit
    import flowkit.runtime.estimator as est_module

    cases, real = [], est_module.after_network

    def grab(xyz_t, xyz_t1, flow, candidates, *rest, **kw):
        cases.append((name, [np.array(a, copy=True) for a in (xyz_t, xyz_t1, flow, candidates)]))
        return real(xyz_t, xyz_t1, flow, candidates, *rest, **kw)

    est = flowkit.Estimator(num_threads=2)
    est_module.after_network = grab
    try:
        for name, a, b, ego in pairs:
            est.predict(a, b, ego_motion=ego)
    finally:
        est_module.after_network = real
    return cases


def main(argv=None) -> int:
    import flowkit.runtime.estimator as est_module
    from flowkit.runtime import gate, refine, steps

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rev", help="git revision of the old steps (run from the repository root)")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--sim", type=int, default=3, help="sim VAL sequences (their first 3 pairs each)")
    ap.add_argument("--predict", action="store_true", help="time the whole predict on the real pairs")
    args = ap.parse_args(argv)
    old = load_revision(args.rev)
    pairs = real_pairs()
    if not args.predict and args.sim:
        from flowkit.sim import make_split

        for seed, frames in make_split("val", args.sim, frames=4):
            for i in range(3):
                a, b = frames[i], frames[i + 1]
                pairs.append((f"sim{seed}:{i}", a.points, b.points, np.linalg.solve(b.pose, a.pose)))
    if not pairs:
        print("no pairs: no real data ($FLOWKIT_REAL_DATA, $FLOWKIT_REAL_CLIPS) and --sim 0", file=sys.stderr)
        return 1
    versions = {
        "old": (old["steps"].after_network, old["gate"].GateConfig(), old["refine"].RefineConfig()),
        "new": (steps.after_network, gate.GateConfig(), refine.RefineConfig()),
    }
    print(f"| pair | {args.rev} ms | working tree ms | ratio | rows that differ |")
    print("| --- | ---: | ---: | ---: | ---: |")
    totals = {"old": 0.0, "new": 0.0}
    if args.predict:
        import flowkit

        est, real = flowkit.Estimator(num_threads=2), est_module.after_network

        def swapped(fn, g, r):
            def run(xyz_t, xyz_t1, flow, candidates, gate_cfg, refine_cfg, timings, *, tree=None):
                return fn(xyz_t, xyz_t1, flow, candidates, g if gate_cfg is not None else None,
                          r if refine_cfg is not None else None, timings, tree=tree)
            return run

        try:
            for name, a, b, ego in pairs:
                times, flows = {k: [] for k in versions}, {}
                for _ in range(args.repeats):
                    for key, (fn, g, r) in versions.items():
                        est_module.after_network = swapped(fn, g, r)
                        t0 = time.perf_counter()
                        flows[key] = est.predict(a, b, ego_motion=ego)
                        times[key].append(1e3 * (time.perf_counter() - t0))
                report(name, times, flows, totals)
        finally:
            est_module.after_network = real
    else:
        for name, (xyz_t, xyz_t1, flow, candidates) in captured(pairs):
            times, flows = {k: [] for k in versions}, {}
            for _ in range(args.repeats):
                for key, (fn, g, r) in versions.items():
                    t0 = time.perf_counter()
                    flows[key] = fn(xyz_t, xyz_t1, flow, candidates, g, r, {})[0]
                    times[key].append(1e3 * (time.perf_counter() - t0))
            report(name, times, flows, totals)
    print(f"| all | {totals['old']:.1f} | {totals['new']:.1f} | {totals['new'] / totals['old']:.3f} | |")
    return 0


def report(name, times, flows, totals) -> None:
    med = {k: float(np.median(v)) for k, v in times.items()}
    for k in totals:
        totals[k] += med[k]
    a, b = flows["old"], flows["new"]
    differ = int((~((a == b) | (np.isnan(a) & np.isnan(b)))).any(axis=1).sum())
    print(f"| {name} | {med['old']:.1f} | {med['new']:.1f} | {med['new'] / med['old']:.3f} | {differ} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
