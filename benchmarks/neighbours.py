"""The nearest-neighbour queries of one ``predict``: pykdtree (``PointTree``) against scipy's cKDTree.

    python benchmarks/neighbours.py [--repeats 11]

For each real pair (``$FLOWKIT_REAL_DATA``'s AV2 pairs and the first pair of each real clip),
one default ``flowkit.Estimator().predict`` runs with every tree it builds and every query it
asks recorded. The recorded work (the builds and the queries, in order) is then replayed with
``flowkit.runtime.neighbours.PointTree`` and with ``scipy.spatial.cKDTree`` (leaves of 32, the
faster of scipy's settings here), in turns, and the median milliseconds per predict's worth of
work are printed with their ratio. The answers of the two are compared: whether every distance is
equal, and how many found neighbours differ (ties at an equal distance, broken another way).
"""
from __future__ import annotations

import argparse

import numpy as np


def record(est, pc_t, pc_t1) -> list:
    """[(tree points, [(query points, radius), ...]), ...] of one predict."""
    from flowkit.runtime import neighbours

    work = []
    cls = neighbours.PointTree
    orig_init, orig_query = cls.__init__, cls.query

    def init(self, points):
        orig_init(self, points)
        work.append((self.points, []))
        self._log = work[-1][1]

    def query(self, x, radius):
        self._log.append((np.ascontiguousarray(x, dtype=np.float64), float(radius)))
        return orig_query(self, x, radius)

    cls.__init__, cls.query = init, query
    try:
        est.predict(pc_t, pc_t1)
    finally:
        cls.__init__, cls.query = orig_init, orig_query
    return work


def replay_pykdtree(work):
    from flowkit.runtime.neighbours import PointTree

    out = []
    for points, queries in work:
        tree = PointTree(points)
        out += [tree.query(x, r) for x, r in queries]
    return out


def replay_scipy(work):
    from scipy.spatial import cKDTree

    out = []
    for points, queries in work:
        tree = cKDTree(points, leafsize=32)
        out += [tree.query(x, distance_upper_bound=r) for x, r in queries]
    return out


def compare(a, b) -> tuple[bool, int]:
    """(all distances equal, how many found neighbours differ). A differing neighbour at an equal
    distance is a tie, broken another way (clouds stored at low precision have many)."""
    same, ties = len(a) == len(b), 0
    for (da, ja), (db, jb) in zip(a, b):
        hit = np.isfinite(da)
        same &= np.array_equal(da, db)
        ties += int((ja[hit] != jb[hit]).sum())
    return same, ties


def pairs() -> list:
    from flowkit.data.locations import real_clips_dir, real_data_dir

    out = []
    real = real_data_dir()
    for name in ("av2_pair_a", "av2_pair_b_unlabeled"):
        if (real / f"{name}.npz").exists():
            d = np.load(real / f"{name}.npz")
            out.append((name, d["pc0"], d["pc1"]))
    clips = real_clips_dir()
    for name in ("kitti_hdl64_6frames", "kitti_raw_0002_3frames", "ouster_os1_128_3frames"):
        if (clips / f"{name}.npz").exists():
            d = np.load(clips / f"{name}.npz")
            out.append((name, d["points_0"][:, :3], d["points_1"][:, :3]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=11)
    args = ap.parse_args()

    import flowkit
    from flowkit.bench.timing import cpu_description, round_robin

    print(f"CPU: {cpu_description()}")
    est = flowkit.Estimator()
    rows = pairs()
    if not rows:
        raise SystemExit("no real data: set FLOWKIT_REAL_DATA / FLOWKIT_REAL_CLIPS")
    print(f"{'pair':24s} {'trees':>5s} {'queries':>7s} {'query rows':>10s} {'pykdtree ms':>11s} "
          f"{'cKDTree ms':>10s} {'ratio':>6s} {'same dist':>9s} {'ties':>5s}")
    for name, a, b in rows:
        work = record(est, a, b)
        wall, _ = round_robin({"pykdtree": lambda: replay_pykdtree(work), "scipy": lambda: replay_scipy(work)},
                              repeats=args.repeats, warmup=1)
        same, ties = compare(replay_pykdtree(work), replay_scipy(work))
        n_q = sum(len(q) for _, q in work)
        n_rows = sum(len(x) for _, q in work for x, _ in q)
        pk, sc = wall["pykdtree"].median_ms, wall["scipy"].median_ms
        print(f"{name:24s} {len(work):5d} {n_q:7d} {n_rows:10d} {pk:11.1f} {sc:10.1f} {pk / sc:6.2f} {str(same):>9s} {ties:5d}")


if __name__ == "__main__":
    main()
