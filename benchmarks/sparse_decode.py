"""The network alone, exported with a dense and with a sparse finest level, timed in turns on real clouds.

    python benchmarks/sparse_decode.py [--config cpu cpu-wide paper] [--repeats 15]

For each config a student with untrained weights (the time does not depend on them; BatchNorm
statistics randomized as in ``flowkit.train.export.random``) is exported twice, with
``sparse_decode=False`` and ``True`` (:mod:`flowkit.train.sparse_decode`). Both sessions (the
runtime's, 2 threads) and the 4-GFLOP GEMM yardstick (``flowkit.bench.yardstick``) run in turns on
the network inputs of each real cloud (pair a and the first pair of every raw real pair present),
and the script prints the median milliseconds, the sparse/dense ratio, each time in yardstick
units, the multiply-accumulates each graph executes (``count_macs``) and the largest difference of
their outputs.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np


def clouds():
    from flowkit.data.locations import labelled_pair
    from flowkit.eval.real_checks import raw_pairs

    out = []
    if labelled_pair().exists():
        with np.load(labelled_pair()) as d:
            out.append(("av2_pair_a", d["pc0"][:, :3], d["pc1"][:, :3]))
    return out + [(p.name, p.pc_t[:, :3], p.pc_t1[:, :3]) for p in raw_pairs()]


def main(argv=None) -> int:
    import torch

    from flowkit.bench.timing import cpu_description, round_robin
    from flowkit.bench.yardstick import gemm_call
    from flowkit.runtime import preprocess as pp
    from flowkit.runtime.geometry import xyz32
    from flowkit.runtime.session import open_session
    from flowkit.train.export import export
    from flowkit.train.student import CONFIGS, FastFlow3D, count_macs

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", nargs="+", default=["cpu", "cpu-wide"], choices=sorted(CONFIGS))
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    data = clouds()
    if not data:
        print("no real data found ($FLOWKIT_REAL_DATA, $FLOWKIT_REAL_CLIPS)", file=sys.stderr)
        return 1
    gemm, _ = gemm_call(args.threads)
    print(f"CPU: {cpu_description()}; {args.threads} threads; median of {args.repeats} in turns")
    print("| config | cloud | pillars | dense ms | sparse ms | sparse / dense | dense x GEMM | sparse x GEMM "
          "| GMAC dense / sparse | max diff (m) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    torch.set_num_threads(1)
    for name in args.config:
        torch.manual_seed(0)
        model = FastFlow3D(CONFIGS[name]).eval()
        with torch.no_grad():
            for m in model.modules():
                if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                    m.running_mean.uniform_(-0.5, 0.5)
                    m.running_var.uniform_(0.5, 2.0)
        grid = model.cfg.grid
        with tempfile.TemporaryDirectory() as tmp:
            sessions = {}
            for kind in ("dense", "sparse"):
                path = Path(tmp) / f"{kind}.onnx"
                export(model, path, sparse_decode=kind == "sparse", tolerance=1e-3)
                sessions[kind] = open_session(path, num_threads=args.threads)
            for cloud, a, b in data:
                pair = pp.prepare_pair(xyz32(a), xyz32(b), grid, remove_ground=True)
                feeds = pair.arrays()
                out = {k: s.run(None, feeds)[0] for k, s in sessions.items()}
                calls = {k: (lambda s=s, f=feeds: s.run(None, f)) for k, s in sessions.items()}
                calls["gemm"] = gemm
                wall, _ = round_robin(calls, repeats=args.repeats, warmup=1)
                d, s, g = (wall[k].median_ms for k in ("dense", "sparse", "gemm"))
                macs = [count_macs(model.cfg, feeds, sparse=k)["total"] / 1e9 for k in (False, True)]
                print(f"| {name} | {cloud} | {pair.t.num_pillars} | {d:.1f} | {s:.1f} | {s / d:.3f} | {d / g:.2f} "
                      f"| {s / g:.2f} | {macs[0]:.3f} / {macs[1]:.3f} | {np.abs(out['dense'] - out['sparse']).max():.1e} |",
                      flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
