"""flowkit.runtime.egomotion against kiss-icp and small_gicp: ego-motion error and time per pair, in one run.

    python benchmarks/egomotion_libraries.py [--sequences 3] [--frames 6]

Pairs: consecutive frames of sim TEST sequences (exact poses, moving traffic, about 50k points) and
the real clip pairs whose poses are known (``flowkit.eval.real_checks.raw_pairs``: the Ouster OS-1-128
clip's shipped poses, about 107k points per sweep). Each method
estimates the motion frame t+1 <- frame t from the two raw sweeps alone:
- flowkit: ``flowkit.runtime.egomotion.estimate`` with its defaults;
- small_gicp: ``small_gicp.align`` (GICP, 0.25 m downsampling, 1 m correspondences, 2 threads);
- kiss-icp: a fresh ``KissICP`` pipeline (default config, no deskewing) fed frame t and then t+1.

For every pair it reports the translation error (m) and rotation error (deg) against the true
motion, as medians and 90th percentiles, and the median time per pair on each kind of pair with its
ratio to flowkit's time measured in the same run.
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def methods() -> dict:
    import small_gicp
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    from flowkit.runtime.egomotion import estimate

    def gicp(a, b):
        res = small_gicp.align(b, a, registration_type="GICP", downsampling_resolution=0.25,
                               max_correspondence_distance=1.0, num_threads=2)
        return np.asarray(res.T_target_source)

    def kiss(a, b):
        cfg = load_config(None)
        cfg.data.deskew = False
        odo = KissICP(cfg)
        odo.register_frame(a, np.zeros(len(a)))
        odo.register_frame(b, np.zeros(len(b)))
        return np.linalg.inv(np.asarray(odo.last_pose))  # pose of t+1 in frame t's coordinates, inverted

    return {"flowkit.runtime.egomotion": estimate, "small_gicp": gicp, "kiss-icp": kiss}


def pairs(sequences: int, frames: int) -> list:
    """(name, pc_t, pc_t1, true T) for sim test pairs and the real clips with poses."""
    from flowkit.data.frame import ego_motion
    from flowkit.eval import real_checks as rc
    from flowkit.sim import make_sequence, split_seeds

    out = []
    for seed in split_seeds("test", sequences + 1)[1:]:
        seq = make_sequence(seed, frames=frames)
        out += [(f"sim {seed}:{t}", seq[t].xyz.astype(np.float64), seq[t + 1].xyz.astype(np.float64),
                 ego_motion(seq[t], seq[t + 1])) for t in range(frames - 1)]
    for p in rc.raw_pairs() + rc.raw_pairs(frames=(1, 2)):
        if p.ego_motion is not None:
            out.append((f"real {p.name}", p.pc_t[:, :3].astype(np.float64), p.pc_t1[:, :3].astype(np.float64),
                        p.ego_motion))
    return out


def main(argv=None) -> int:
    from flowkit.bench import cpu_description

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", type=int, default=3)
    ap.add_argument("--frames", type=int, default=6)
    args = ap.parse_args(argv)
    M = methods()
    data = pairs(args.sequences, args.frames)
    errors = {m: {"sim": [], "real": []} for m in M}
    times = {m: {"sim": [], "real": []} for m in M}
    for name, a, b, T in data:
        kind = name.split()[0]
        for m, fn in M.items():  # round-robin, so a busy spell hits every method alike
            t0 = time.perf_counter()
            E = fn(a, b)
            times[m][kind].append(time.perf_counter() - t0)
            D = np.linalg.inv(T) @ E
            errors[m][kind].append((float(np.linalg.norm(D[:3, 3])), rotation_deg(D[:3, :3])))
    n_sim = sum(n.startswith("sim") for n, *_ in data)
    print(f"CPU: {cpu_description()}; {n_sim} sim test pairs, {len(data) - n_sim} real pairs with poses\n")
    print("| method | sim: translation error median / p90 (m) | sim: rotation median / p90 (deg) "
          "| real: translation (m), each pair | real: rotation (deg) | time per sim pair (x flowkit) "
          "| time per real pair (x flowkit) |")
    print("| --- | --- | --- | --- | --- | ---: | ---: |")

    def timing(m, kind):
        if not times[m][kind]:
            return "-"
        med, base = float(np.median(times[m][kind])), float(np.median(times["flowkit.runtime.egomotion"][kind]))
        return f"{1e3 * med:.0f} ms ({med / base:.2f}x)"

    for m in M:
        sim = np.array(errors[m]["sim"]).reshape(-1, 2)
        real = errors[m]["real"]
        cell = (lambda c: f"{np.median(sim[:, c]):.3f} / {np.percentile(sim[:, c], 90):.3f}") if len(sim) else (lambda c: "-")
        print(f"| {m} | {cell(0)} | {cell(1)} | {', '.join(f'{e[0]:.3f}' for e in real) or '-'} | "
              f"{', '.join(f'{e[1]:.2f}' for e in real) or '-'} | {timing(m, 'sim')} | {timing(m, 'real')} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
