#!/usr/bin/env python3
"""Check flowkit.eval.metrics against the reference evaluation, bucketed-scene-flow-eval.

Usage:  python scripts/compare_reference.py [--venv DIR] [--data PATH]

The reference package is installed into a temporary virtual environment (never
into the interpreter running this script): ``pip install --no-deps
bucketed-scene-flow-eval==2.0.25 numpy==<ours>``. Its eval math needs only numpy,
but its package imports open3d, opencv, pandas and pyquaternion at import time;
those are replaced by stub modules (written into the temp venv only) that raise
as soon as anything turns them into data, so a reference code path that truly
used them would fail loudly instead of being silently skipped.

Both implementations score the same cases and every figure (per meta-class
Static EPE and Dynamic Normalized EPE, the means, Threeway EPE cells) must agree
to 1e-6:
  1. the real AV2 pair a with zero, perfect, negated, noisy and random flow;
  2. random scenes with all 30 AV2 categories (including the ignored ones) and
     points beyond the 35 m box;
  3. multi-frame accumulation (frames of different sizes in one evaluator), at
     10 Hz and at 20 Hz (bucket edges and Threeway split follow the rate);
  4. the size-based variant (BACKGROUND / SMALL / MEDIUM / LARGE), multi-frame.
Exit status 0 when everything agrees, 1 otherwise. Needs network access to PyPI
(or a pip cache) once; the project's test suite does not need the reference.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import textwrap
import venv
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from flowkit.data.locations import labelled_pair  # noqa: E402
from flowkit.eval import metrics as M  # noqa: E402

REFERENCE = "bucketed-scene-flow-eval==2.0.25"
TOL = 1e-6
DEFAULT_DATA = labelled_pair()

# Modules the reference imports but its evaluation math never calls.
_STUB = textwrap.dedent('''
    """Import-time stand-in. Attribute access and calls (default arguments, type
    hints) return more stubs; turning one into data raises, so a reference code
    path that really used the module would fail instead of passing silently."""
    class _Stub:
        def __init__(self, name): self._name = name
        def __getattr__(self, attr): return _Stub(self._name + "." + attr)
        def __call__(self, *a, **k): return _Stub(self._name + "()")
        def __mro_entries__(self, bases): return (object,)
        def _used(self, *a, **k): raise RuntimeError(self._name + " is a stub in this comparison venv")
        __array__ = __iter__ = __len__ = __getitem__ = __float__ = __int__ = __index__ = __bool__ = _used
        __add__ = __radd__ = __sub__ = __rsub__ = __mul__ = __rmul__ = __truediv__ = __matmul__ = _used
    def __getattr__(attr): return _Stub(__name__ + "." + attr)
''')
_STUBBED = ("open3d", "cv2", "pandas", "pyquaternion")

# Runs inside the venv: reads cases from an npz, writes the reference's results as JSON.
_RUNNER = textwrap.dedent('''
    import json, sys, tempfile
    import numpy as np
    from bucketed_scene_flow_eval.datastructures import (EgoLidarFlow, PointCloud, PoseInfo, RGBFrameLookup,
        SE3, SupervisedPointCloudFrame, TimeSyncedSceneFlowFrame)
    from bucketed_scene_flow_eval.eval import BucketedEPEEvaluator, ThreeWayEPEEvaluator
    import ast, importlib.util, pathlib, bucketed_scene_flow_eval
    # The dataset package imports scipy, pandas and more; read the two tables from their files instead.
    av2 = pathlib.Path(bucketed_scene_flow_eval.__file__).parent / "datasets" / "argoverse2"
    spec = importlib.util.spec_from_file_location("meta", av2 / "av2_metacategories.py")
    meta = importlib.util.module_from_spec(spec); spec.loader.exec_module(meta)
    BUCKETED_METACATAGORIES, THREEWAY_EPE_METACATAGORIES = meta.BUCKETED_METACATAGORIES, meta.THREEWAY_EPE_METACATAGORIES
    SIZE_MAP = {-1: "BACKGROUND", 0: "SMALL", 1: "MEDIUM", 2: "LARGE"}  # the reference's volume-eval class map
    tree = ast.parse((av2 / "argoverse_scene_flow.py").read_text())
    CATEGORY_MAP = next(ast.literal_eval(n.value) for n in tree.body if isinstance(n, ast.Assign)
                        and getattr(n.targets[0], "id", "") == "CATEGORY_MAP")

    def frame(points, gt, classes, valid):
        pose = PoseInfo(sensor_to_ego=SE3.identity(), ego_to_global=SE3.identity())
        pc = SupervisedPointCloudFrame(full_pc=PointCloud(points.astype(np.float64)), pose=pose,
                                       mask=np.ones(len(points), bool), full_pc_classes=classes.astype(np.int8))
        return TimeSyncedSceneFlowFrame(pc=pc, auxillary_pc=None, rgbs=RGBFrameLookup.empty(), log_id="x",
                                        log_idx=0, log_timestamp=0, flow=EgoLidarFlow(full_flow=gt, mask=valid))

    data = np.load(sys.argv[1])
    out = {}
    for case in json.loads(str(data["cases"])):
        tmp = tempfile.mkdtemp()
        rate = case["rate"]
        if case["size"]:
            b = BucketedEPEEvaluator(SIZE_MAP, bucket_max_speed=20.0 / rate, output_path=tmp + "/b",
                                     meta_class_lookup=meta.BUCKETED_VOLUME_METACATAGORIES)
            evs = (b,)
        else:
            b = BucketedEPEEvaluator(CATEGORY_MAP, bucket_max_speed=20.0 / rate, output_path=tmp + "/b",
                                     meta_class_lookup=BUCKETED_METACATAGORIES)
            t = ThreeWayEPEEvaluator(CATEGORY_MAP, meta_class_lookup=THREEWAY_EPE_METACATAGORIES,
                                     dynamic_threshold_meters_per_frame=0.5 / rate, output_path=tmp + "/t")
            evs = (b, t)
        for f in range(case["frames"]):
            k = case["name"] + "/" + str(f) + "/"
            fr = frame(data[k + "points"], data[k + "gt"], data[k + "classes"], data[k + "valid"])
            for ev in evs:
                ev.eval(EgoLidarFlow(full_flow=data[k + "pred"], mask=data[k + "valid"].copy()), fr)
        bres = b.compute_results(save_results=False)
        matrix = b._build_stat_table(b._category_to_average_stats(b._category_to_per_frame_stats()), 35)
        mean = matrix.get_mean_average_values()
        out[case["name"]] = {"bucketed": {k: list(map(float, v)) for k, v in bres.items()},
                             "mean": [float(mean.static_epe), float(mean.dynamic_error)],
                             "threeway": {} if case["size"] else
                                 {k: list(map(float, v)) for k, v in t.compute_results(save_results=False).items()}}
    json.dump(out, open(sys.argv[2], "w"))
''')


def _make_venv(path: Path) -> Path:
    py = path / "bin" / "python"
    if not py.exists():
        print(f"creating venv {path}", flush=True)
        venv.EnvBuilder(with_pip=True, clear=True).create(path)
    check = subprocess.run([str(py), "-c", "import bucketed_scene_flow_eval"], capture_output=True)
    if check.returncode != 0:
        subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--no-deps", REFERENCE,
                        f"numpy=={np.__version__}"], check=True)
    site = Path(subprocess.run([str(py), "-c", "import site; print(site.getsitepackages()[0])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    for name in _STUBBED:
        (site / f"{name}.py").write_text(_STUB)
    return py


def _cases(data_path: Path):
    """Case dicts: name, frames [(points, gt, pred, classes, valid)], size (bool), rate (Hz)."""
    rng = np.random.default_rng(12345)
    cases = []

    def case(name, frames, size=False, rate=10.0):
        cases.append({"name": name, "frames": frames, "size": size, "rate": rate})

    if data_path.exists():
        from flowkit.data.io import load_real_pair

        d = load_real_pair(data_path)
        if not d["labelled"]:
            raise SystemExit(f"{data_path}: has no flow labels; give the labelled pair a")
        pts, gt, cls, valid = d["pc0"], d["flow"].astype(np.float32), d["classes"], d["flow_valid"]
        noisy = (gt + rng.normal(scale=0.05, size=gt.shape)).astype(np.float32)
        rand = rng.normal(scale=0.5, size=gt.shape).astype(np.float32)
        case("real_a_zero", [(pts, gt, np.zeros_like(gt), cls, valid)])
        case("real_a_perfect", [(pts, gt, gt.copy(), cls, valid)])
        case("real_a_negated", [(pts, gt, -gt, cls, valid)])
        case("real_a_noisy_gt", [(pts, gt, noisy, cls, valid)])
        case("real_a_random", [(pts, gt, rand, cls, valid)])
        # float64 inputs: the reference then sums in float64 too, so the remaining
        # differences of the float32 cases show up as its float32 rounding.
        case("real_a_random_f64", [(pts, gt.astype(np.float64), rand.astype(np.float64), cls, valid)])
    else:
        print(f"note: {data_path} not found; real-pair cases skipped", flush=True)

    def random_frame(n, n_classes=30):
        p = rng.uniform(-60, 60, size=(n, 3)).astype(np.float32)
        c = rng.integers(-1, n_classes, size=n).astype(np.int16)
        g = np.zeros((n, 3), np.float32)
        moving = rng.random(n) < 0.5
        g[moving] = rng.normal(scale=rng.uniform(0.01, 1.5), size=(moving.sum(), 3))
        pr = (g + rng.normal(scale=0.2, size=g.shape)).astype(np.float32)
        return p, g, pr, c, rng.random(n) < 0.9

    case("random_single", [random_frame(20000)])
    case("random_multi_frame", [random_frame(n) for n in (500, 3000, 12000, 50, 8000)])
    case("random_multi_frame_20hz", [random_frame(n) for n in (4000, 9000, 700)], rate=20.0)
    case("size_multi_frame", [random_frame(n, 3) for n in (6000, 2500, 10000)], size=True)
    return cases


def _ours(case):
    rate = case["rate"]
    if case["size"]:
        b, t = M.BucketedEPE.size_based(frame_rate_hz=rate), None
    else:
        b = M.BucketedEPE(M.AV2_CATEGORIES, frame_rate_hz=rate)
        t = M.ThreewayEPE(M.AV2_CATEGORIES, frame_rate_hz=rate)
    for pts, gt, pred, cls, valid in case["frames"]:
        for m in (b, t):
            if m is not None:
                m.update(pts, gt, pred, cls, mask=valid)
    return b.result(), None if t is None else t.result()


def _diff(a, b) -> float:
    a, b = float(a), float(b)
    if np.isnan(a) and np.isnan(b):
        return 0.0
    return abs(a - b) if np.isfinite(a) and np.isfinite(b) else np.inf


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--venv", type=Path, help="reuse/create the reference venv here (default: a temp dir)")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        py = _make_venv(args.venv or tmp / "venv")
        cases = _cases(args.data)
        arrays = {"cases": json.dumps([{"name": c["name"], "frames": len(c["frames"]), "size": c["size"],
                                        "rate": c["rate"]} for c in cases])}
        for c in cases:
            for i, (p, g, pr, cl, v) in enumerate(c["frames"]):
                k = f"{c['name']}/{i}/"
                arrays.update({k + "points": p, k + "gt": g, k + "pred": pr, k + "classes": cl, k + "valid": v})
        np.savez(tmp / "cases.npz", **arrays)
        (tmp / "runner.py").write_text(_RUNNER)
        # The reference prints a line per table it saves; keep that out of the report unless it fails.
        run = subprocess.run([str(py), str(tmp / "runner.py"), str(tmp / "cases.npz"), str(tmp / "ref.json")],
                             cwd=tmp, capture_output=True, text=True)
        if run.returncode != 0:
            print(run.stdout[-4000:], run.stderr[-4000:], sep="\n")
            return 1
        ref = json.loads((tmp / "ref.json").read_text())

    worst_all = 0.0
    print(f"\nflowkit.eval.metrics vs {REFERENCE} (tolerance {TOL:g})")
    print("| case | Hz | frames | points | dyn of CAR or MEDIUM (ours / ref) | mean dyn (ours / ref) | "
          "Threeway FG dyn (ours / ref) | max abs diff |")
    print("| --- | ---: | ---: | ---: | --- | --- | --- | ---: |")
    for c in cases:
        b, t = _ours(c)
        r = ref[c["name"]]
        worst = 0.0
        for cls, (st, dy) in b.per_class.items():
            rs, rd = r["bucketed"].get(cls, (np.nan, np.nan))
            worst = max(worst, _diff(st, rs), _diff(dy, rd))
        worst = max(worst, _diff(b.mean_static_epe, r["mean"][0]), _diff(b.mean_dynamic_norm_epe, r["mean"][1]))
        if set(r["bucketed"]) != set(b.per_class):
            worst = np.inf
        three = "n/a"
        if t is not None:
            for cls, (st, dy) in t.per_class.items():
                rs, rd = r["threeway"][cls]
                worst = max(worst, _diff(st, rs), _diff(dy, rd))
            three = f"{t.foreground_dynamic_epe:.6f} / {r['threeway']['FOREGROUND'][1]:.6f}"
        worst_all = max(worst_all, worst)
        n = sum(int(f[4].sum()) for f in c["frames"])
        key = "MEDIUM" if c["size"] else "CAR"
        print(f"| {c['name']} | {c['rate']:g} | {len(c['frames'])} | {n} | {b.per_class[key][1]:.6f} / "
              f"{r['bucketed'][key][1]:.6f} | {b.mean_dynamic_norm_epe:.6f} / {r['mean'][1]:.6f} | {three} | "
              f"{worst:.2e} |")
    ok = worst_all <= TOL
    print(f"\nlargest absolute difference over all figures: {worst_all:.3e} -> {'AGREE' if ok else 'DISAGREE'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
