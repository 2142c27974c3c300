"""Ground removal and ego-motion estimation: quality and latency.

    python benchmarks/ground_egomotion.py [--quick] [--runs 7]

Ground removal: precision / recall of the ground label and the share of
object points called ground, on synthetic sweeps with exact labels (seeds 10
to 13, not used for tuning), and the share of points flagged on the real
Argoverse 2 pairs (both come with the ground already removed, so the right
answer there is "almost nothing"). Baseline in the same run: the plain
lowest-point-per-cell rule (ground if within 0.3 m of the lowest point of its
1 m cell). Optional comparisons, when installed: patchworkpp, linefit.

Ego motion: translation and rotation error against the known poses of
synthetic sequences and ray-cast pairs, the real pair a (compensated: the
truth is the identity) and the real pair b (no poses: pc1 is moved by a known
transform and the estimate must move with it). Baseline in the same run:
flowkit.eval.baselines.icp_transform (point-to-point trimmed ICP).

Latency: median wall and CPU time of ``--runs`` runs after a warm-up, with
BLAS limited to 2 threads (the KD-tree queries run on one). On a shared
machine read the CPU figures and the ratios to the baseline of the same run.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "2")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the ray-cast scene used by the tests

from raycast_scene import scan_pair  # noqa: E402

from flowkit.data.locations import real_data_dir  # noqa: E402
from flowkit.eval.baselines import icp_transform  # noqa: E402
from flowkit.runtime.egomotion import estimate  # noqa: E402
from flowkit.runtime.geometry import invert_rigid, transform, yaw_transform  # noqa: E402
from flowkit.runtime.ground import GroundConfig, ground_mask  # noqa: E402
from flowkit.sim import make_sequence  # noqa: E402

REAL = real_data_dir()


def lowest_point_rule(xyz, cell=1.0, height=0.3):
    """Baseline: ground if within ``height`` of the lowest point of its cell."""
    ij = np.floor(xyz[:, :2] / cell).astype(np.int64)
    ij -= ij.min(axis=0)
    flat = ij[:, 0] * (ij[:, 1].max() + 1) + ij[:, 1]
    zmin = np.full(flat.max() + 1, np.inf)
    np.minimum.at(zmin, flat, xyz[:, 2])
    return xyz[:, 2] - zmin[flat] <= height


def optional_methods():
    out = {}
    try:
        import pypatchworkpp

        params = pypatchworkpp.Parameters()
        params.verbose = False
        params.sensor_height = 1.8  # these clouds are ego frames with the road at z ~ 0
        pw = pypatchworkpp.patchworkpp(params)

        def patchwork(xyz):
            q = np.c_[xyz[:, :3] - [0.0, 0.0, 1.8], np.zeros(len(xyz))].astype(np.float64)
            pw.estimateGround(q)
            m = np.zeros(len(xyz), bool)
            m[pw.getGroundIndices()] = True
            return m

        out["patchwork++"] = patchwork
    except ImportError:
        pass
    try:
        import linefit

        seg = linefit.ground_seg()
        out["linefit"] = lambda xyz: seg.run(np.float32(xyz[:, :3]) - np.float32([0.0, 0.0, 1.8])).astype(bool)
    except ImportError:
        pass
    return out


def median_ms(fn, runs):
    """Median wall and CPU (this process, all threads) milliseconds over ``runs`` calls.

    On a shared machine the wall time includes waiting for other processes;
    the CPU time does not, so both are printed."""
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(runs):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def errors(T, truth):
    D = invert_rigid(truth) @ T
    angle = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return 100 * float(np.linalg.norm(D[:3, 3])), float(angle)


def ground_section(methods, sensors, seeds, runs):
    print("\n## Ground removal on synthetic sweeps (seeds %s)" % ",".join(map(str, seeds)))
    print("| sensor | points | method | precision | recall | objects called ground | left-alone check* |")
    print("|---|---|---|---|---|---|---|")
    frames = {s: [make_sequence(seed, frames=1, sensor=s)[0] for seed in seeds] for s in sensors}
    for sensor, fl in frames.items():
        for name, fn in methods.items():
            P, R, F, L = [], [], [], []
            for f in fl:
                g, xyz = f.is_ground, f.xyz
                m = fn(xyz)
                obj = (f.classes >= 0) & ~g
                P.append((m & g).sum() / max(m.sum(), 1))
                R.append((m & g).sum() / g.sum())
                F.append(m[obj].mean())
                L.append(fn(xyz[~g]).mean())
            n = int(np.mean([len(f.xyz) for f in fl]))
            print(f"| {sensor} | {n} | {name} | {np.mean(P):.3f} | {np.mean(R):.3f} | {100 * np.mean(F):.1f} % | {100 * np.mean(L):.1f} % |")
    print("* share of points flagged when the true ground is removed first (ideal 0).")

    print("\n## Ground removal on the real pairs (ground already removed: ideal 0)")
    print("| method | pair a: all | pair a: object points | pair a: moving points | pair b: all |")
    print("|---|---|---|---|---|")
    a = np.load(REAL / "av2_pair_a.npz")
    b = np.load(REAL / "av2_pair_b_unlabeled.npz")
    objects = a["classes"] >= 0
    moving = np.linalg.norm(a["flow"], axis=1) > 0.05
    for name, fn in methods.items():
        m, mb = fn(a["pc0"]), fn(b["pc0"][:, :3])
        print(f"| {name} | {100 * m.mean():.1f} % | {100 * m[objects].mean():.1f} % | "
              f"{100 * m[moving].mean():.1f} % | {100 * mb.mean():.1f} % |")

    clips_section(methods)

    print(f"\n## Ground removal latency (median of {runs}; wall ms / CPU ms)")
    big = make_sequence(10, frames=1, sensor="vls128")[0].xyz
    clouds = {"pair a (81k)": a["pc0"], "pair b (88k)": b["pc0"][:, :3],
              f"sim hdl64 ({len(frames['hdl64'][0].xyz) // 1000}k)": frames["hdl64"][0].xyz if "hdl64" in frames else None,
              f"sim vls128 ({len(big) // 1000}k)": big}
    print("| cloud | " + " | ".join(methods) + " |")
    print("|---|" + "---|" * len(methods))
    for cname, xyz in clouds.items():
        if xyz is None:
            continue
        row = ["%.1f / %.1f" % median_ms(lambda: fn(xyz), runs) for fn in methods.values()]
        print(f"| {cname} | " + " | ".join(row) + " |")


def clips_section(methods):
    """Raw real sweeps (frames 0 and 1 of each clip, inside 35 m) against the label-free road
    reference of flowkit.eval.real_checks.surface_shape, plus the labelled boxes of the AV2 sweep."""
    from flowkit.data.locations import real_clips_dir
    from flowkit.eval.real_checks import CLIPS, ground_check

    clips = real_clips_dir()
    if not clips.exists():
        print(f"\n(real clips not found at {clips}: raw-sweep section skipped)")
        return
    print("\n## Ground removal on raw real sweeps (frames 0 and 1; label-free reference)")
    print("| clip | frame | method | flagged | road reference found | vertical structure flagged |")
    print("|---|---|---|---|---|---|")
    for file, sensor in CLIPS:
        with np.load(clips / file) as d:
            sweeps = [d["points_0"], d["points_1"]]
        for k, pts in enumerate(sweeps):
            for name, fn in methods.items():
                r = ground_check(fn, pts)
                print(f"| {sensor} | {k} | {name} | {100 * r['flagged']:.1f} % | {100 * r['road_recall']:.1f} % "
                      f"of {r['road']} | {100 * r['vertical_flagged']:.1f} % |")
    path = clips / "av2_detection_frame.npz"
    if path.exists():
        with np.load(path) as d:
            pts, boxes = d["points"][:, :3].astype(np.float64), d["boxes"]
        from flowkit.trackflow.boxes import Boxes

        upper = np.array(boxes[:, :7], np.float64)
        upper[:, 2] += 0.15  # each box without its lowest 0.3 m
        upper[:, 5] -= 0.3
        inside = Boxes.from_params(upper).contains(pts).any(axis=1)
        print(f"\nAV2 sweep with {len(boxes)} labelled boxes: share of the {inside.sum()} points inside a box "
              "and 0.3 m or more above its bottom that are called ground (ideal 0)")
        for name, fn in methods.items():
            r = ground_check(fn, pts)
            print(f"- {name}: {100 * fn(pts)[inside].mean():.1f} %; road reference found "
                  f"{100 * r['road_recall']:.1f} %, vertical flagged {100 * r['vertical_flagged']:.1f} %")


def ego_cases(quick):
    cases = []
    for seed in (0, 1, 2):
        s0, s1, truth = scan_pair(seed, speed=10.0 + 7.5 * seed, yaw_rate=0.2 + 0.3 * seed)
        cases.append(("ray-cast street", s0["points"], s1["points"], truth, 0))
    sensors = ("vlp32",) if quick else ("vlp16", "vlp32", "hdl64")
    for sensor in sensors:
        for seed in (10, 11):
            fr = make_sequence(seed, frames=3, sensor=sensor)
            for f0, f1 in zip(fr[:-1], fr[1:]):
                cases.append((f"sim {sensor}", f0.points, f1.points, f0.ego_motion_to(f1), 0))
    a = np.load(REAL / "av2_pair_a.npz")
    for seed in range(5):  # one pair, five source subsamples: shows the spread on a ground-free cloud
        cases.append(("real pair a (truth: identity), seeds 0-4", a["pc0"], a["pc1"], np.eye(4), seed))
    return cases


def ego_section(quick, runs):
    print("\n## Ego motion: error against known motion")
    print("| data | pairs | mean true motion | method | transl. err median / max (cm) | rot. err median / max (deg) | median CPU ms |")
    print("|---|---|---|---|---|---|---|")
    groups = {}
    for name, a, b, truth, seed in ego_cases(quick):
        groups.setdefault(name, []).append((a, b, truth, seed))

    def ours(a, b, seed=0):
        return estimate(a, b, seed=seed)

    def p2p(a, b, seed=0):
        # The baseline on the same inputs: ground removed, then point-to-point ICP.
        xa = np.asarray(a[:, :3], np.float64)
        xb = np.asarray(b[:, :3], np.float64)
        return icp_transform(xa[~ground_mask(xa)], xb[~ground_mask(xb)], seed=seed)

    for name, items in groups.items():
        motion = np.mean([np.linalg.norm(t[:3, 3]) for _, _, t, _ in items])
        for mname, fn in (("flowkit.runtime.egomotion.estimate", ours), ("baseline point-to-point ICP", p2p)):
            errs, times = [], []
            for a, b, truth, seed in items:
                t0 = time.process_time()
                T = fn(a, b, seed)
                times.append(time.process_time() - t0)
                errs.append(errors(T, truth))
            e = np.array(errs)
            print(f"| {name} | {len(items)} | {motion:.2f} m | {mname} | {np.median(e[:, 0]):.2f} / {e[:, 0].max():.2f} | "
                  f"{np.median(e[:, 1]):.3f} / {e[:, 1].max():.3f} | {1e3 * np.median(times):.0f} |")

    b = np.load(REAL / "av2_pair_b_unlabeled.npz")
    pc0, pc1 = b["pc0"], b["pc1"]
    base = estimate(pc0, pc1)
    K = yaw_transform(0.05, 1.5, -0.4, 0.05)
    moved = pc1.copy()
    moved[:, :3] = transform(K, pc1[:, :3].astype(np.float64))
    t_err, r_err = errors(estimate(pc0, moved), K @ base)
    from scipy.spatial import cKDTree

    tree = cKDTree(pc1[:, :3])
    keep = ~ground_mask(pc0)
    d_id, _ = tree.query(pc0[keep, :3])
    d_est, _ = tree.query(transform(base, pc0[keep, :3].astype(np.float64)))
    print("\n## Ego motion on the real pair b (no poses)")
    print(f"- estimated motion: {100 * np.linalg.norm(base[:3, 3]):.1f} cm, "
          f"{np.degrees(np.arccos(np.clip((np.trace(base[:3, :3]) - 1) / 2, -1, 1))):.3f} deg "
          f"(= {np.linalg.norm(base[:3, 3]) / 0.1:.2f} m/s at 10 Hz)")
    print(f"- nearest-neighbour distance pc0 -> pc1, median: {100 * np.median(d_id):.2f} cm unaligned, "
          f"{100 * np.median(d_est):.2f} cm aligned; within 5 cm: {100 * (d_id < 0.05).mean():.1f} % -> "
          f"{100 * (d_est < 0.05).mean():.1f} %")
    print(f"- pc1 moved by a known 1.56 m / 2.9 deg transform: estimate follows it within {t_err:.2f} cm, {r_err:.3f} deg")
    print(f"\n## Ego-motion latency on the real pairs (median of {runs}; wall ms / CPU ms)")
    a = np.load(REAL / "av2_pair_a.npz")
    print("| pair | estimate | baseline point-to-point ICP | ratio (wall, CPU) | ground_mask alone |")
    print("|---|---|---|---|---|")
    for pname, x, y in (("pair a", a["pc0"], a["pc1"]), ("pair b", pc0, pc1)):
        t_ours = median_ms(lambda: ours(x, y), runs)
        t_base = median_ms(lambda: p2p(x, y), runs)
        t_gm = median_ms(lambda: ground_mask(x), runs)
        print(f"| {pname} | {t_ours[0]:.0f} / {t_ours[1]:.0f} | {t_base[0]:.0f} / {t_base[1]:.0f} | "
              f"{t_ours[0] / t_base[0]:.2f}, {t_ours[1] / t_base[1]:.2f} | {t_gm[0]:.1f} / {t_gm[1]:.1f} |")


def plot_real_pairs(directory: Path):
    """BEV and side views of both real pairs, flagged ground in red: the way to judge a
    ground remover where no labels exist (both pairs show no road surface at all)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    for name, file in (("pair_a", "av2_pair_a.npz"), ("pair_b", "av2_pair_b_unlabeled.npz")):
        pc = np.load(REAL / file)["pc0"][:, :3]
        m = ground_mask(pc)
        near = (np.abs(pc[:, 0]) < 60) & (np.abs(pc[:, 1]) < 60)
        r = np.hypot(pc[:, 0], pc[:, 1])
        fig, ax = plt.subplots(1, 2, figsize=(16, 7))
        ax[0].scatter(pc[near & ~m, 0], pc[near & ~m, 1], s=0.2, c=pc[near & ~m, 2], cmap="viridis", vmin=-1, vmax=4)
        ax[0].scatter(pc[near & m, 0], pc[near & m, 1], s=0.5, c="r")
        ax[0].set_aspect("equal")
        ax[0].set_title(f"{name}: BEV, ground_mask in red ({100 * m.mean():.1f} %)")
        ax[1].scatter(r[near & ~m], pc[near & ~m, 2], s=0.2, c="0.5")
        ax[1].scatter(r[near & m], pc[near & m, 2], s=0.5, c="r")
        ax[1].set_ylim(-3, 6)
        ax[1].set_xlabel("range (m)")
        ax[1].set_ylabel("z (m)")
        ax[1].set_title("side view: no road surface to remove")
        out = directory / f"ground_{name}.png"
        fig.savefig(out, dpi=70)
        plt.close(fig)
        print(f"wrote {out}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer sensors and seeds")
    ap.add_argument("--runs", type=int, default=7, help="timed runs per latency figure")
    ap.add_argument("--plots", type=Path, help="also write BEV/side-view PNGs of the real pairs here")
    args = ap.parse_args()
    if args.plots:
        plot_real_pairs(args.plots)
    methods = {"flowkit.ground_mask": ground_mask,
               "the same without the pit filter": lambda x: ground_mask(x, GroundConfig(pit_depth=0.0)),
               "lowest point per 1 m cell": lowest_point_rule}
    methods.update(optional_methods())
    sensors = ("vlp32", "hdl64") if args.quick else ("vlp16", "vlp32", "hdl64")
    seeds = (10, 11) if args.quick else (10, 11, 12, 13)
    print(f"# Ground removal and ego motion (numpy {np.__version__}, {os.cpu_count()} CPUs visible, 2 threads)")
    ground_section(methods, sensors, seeds, args.runs)
    ego_section(args.quick, args.runs)


if __name__ == "__main__":
    main()
