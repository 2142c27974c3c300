"""How much of the dense U-Net an exact evaluation at the needed cells only would execute.

    python benchmarks/needed_macs.py [--model PATH]

The network's output is read only at the pillars of ``pc_t`` (the head gathers there). Walking the
U-Net backwards from those cells gives, for every convolution, the cells whose values some needed
output depends on: a 3x3 convolution widens the region by one cell, a 1x1 one does not, the x2
bilinear upsampling reads the 2x2 coarse cells around each fine cell, and a stride-2 encoder
convolution reads the 3x3 fine cells around each output. Evaluating each layer on its region only,
with the dense values everywhere else it reads, gives the same flow as the dense graph (no
retraining), at the multiply-accumulates printed here. A planning figure for replacing the dense
graph: it counts the convolutions only and assumes nothing about how well a runtime executes
irregular regions.

The last columns count what an export with the sparse finest level (:mod:`flowkit.train.sparse_decode`)
executes: the dense coarse levels, and the finest decoder step and final convolution at the cells
within three of a pillar of ``pc_t`` only.

Clouds: the real pairs and the first pair of every real clip that is present (ego motion not
applied: the occupancy, not the flow, matters here), ground removed as the model's metadata says.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


def _widen(mask: np.ndarray, cells: int) -> np.ndarray:
    from scipy import ndimage

    return ndimage.binary_dilation(mask, structure=np.ones((3, 3), bool), iterations=cells) if cells else mask


def _stride2_reads(out: np.ndarray) -> np.ndarray:
    """Fine cells a 3x3 stride-2 convolution (padding 1) reads for the coarse outputs ``out``."""
    fine = np.zeros((2 * out.shape[0], 2 * out.shape[1]), bool)
    fine[::2, ::2] = out
    return _widen(fine, 1)


def _upsample_reads(fine: np.ndarray) -> np.ndarray:
    """Coarse cells a x2 bilinear upsampling (align_corners=False) reads for the fine cells ``fine``."""
    h, w = fine.shape[0] // 2, fine.shape[1] // 2
    coarse = np.zeros((h, w), bool)
    i, j = np.nonzero(fine)
    for di in (-1, 0):
        for dj in (-1, 0):
            coarse[np.clip((i + 1) // 2 + di, 0, h - 1), np.clip((j + 1) // 2 + dj, 0, w - 1)] = True
    return coarse


def needed_macs(pillar_cells_t: np.ndarray, cfg) -> tuple[int, int]:
    """(MACs at the needed cells, dense MACs) of the convolutions of a FastFlow3DConfig-shaped U-Net
    (one encoder block per stage, as the shipped configs have)."""
    g = cfg["grid"]
    nx = int(round((g["x_range"][1] - g["x_range"][0]) / g["pillar_size"][0]))
    ny = int(round((g["y_range"][1] - g["y_range"][0]) / g["pillar_size"][1]))
    enc, c0 = list(cfg["encoder_channels"]), cfg["pillar_channels"]
    if any(b != 1 for b in cfg["encoder_blocks"]):
        raise ValueError("only configs with one block per encoder stage are counted")
    joined = [2 * c0] + [2 * c for c in enc]
    need0 = np.zeros((ny, nx), bool)
    need0.flat[np.asarray(pillar_cells_t)] = True
    done = [0, 0]

    def conv(cin, cout, k, region, frames=1):
        done[0] += int(region.sum()) * cin * cout * k * k * frames
        done[1] += region.size * cin * cout * k * k * frames

    conv(joined[0], joined[0], 3, need0)  # the final convolution
    out_need, skip_need = _widen(need0, 1), {}
    for level in range(len(enc)):  # decoder steps, fine to coarse: fuse.1, fuse.0 (two halves), skip, coarse
        width = joined[level]
        conv(width, width, 3, out_need)
        fuse0 = _widen(out_need, 1)
        conv(width, width, 3, fuse0)
        conv(width, width, 3, fuse0)
        skip_need[level] = _widen(fuse0, 1)
        conv(width, width, 1, skip_need[level])
        out_need = _upsample_reads(skip_need[level])
        conv(joined[level + 1], width, 1, out_need)
    need = out_need  # the deepest joined level
    for stage in range(len(enc), 0, -1):  # encoder stages, coarse to fine, both frames
        conv(enc[stage - 1], enc[stage - 1], 3, need, frames=2)
        strided = _widen(need, 1)
        conv(c0 if stage == 1 else enc[stage - 2], enc[stage - 1], 3, strided, frames=2)
        need = skip_need[stage - 1] | _stride2_reads(strided)
    return done[0], done[1]


def main(argv=None) -> int:
    from flowkit.data.locations import labelled_pair
    from flowkit.eval.real_checks import raw_pairs
    from flowkit.runtime import model_meta
    from flowkit.runtime import preprocess as pp
    from flowkit.runtime.geometry import xyz32
    from flowkit.runtime.paths import default_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="flowkit ONNX model (default: the shipped one)")
    args = ap.parse_args(argv)
    meta = model_meta.read(args.model or default_model())
    clouds = []
    if labelled_pair().exists():
        with np.load(labelled_pair()) as d:
            clouds.append(("av2_pair_a", d["pc0"], d["pc1"]))
    clouds += [(p.name, p.pc_t, p.pc_t1) for p in raw_pairs()]
    if not clouds:
        print("no real data found ($FLOWKIT_REAL_DATA, $FLOWKIT_REAL_CLIPS)", file=sys.stderr)
        return 1
    from flowkit.train.student import FastFlow3DConfig, count_macs

    cfg = FastFlow3DConfig.from_dict(meta.config)
    print("| cloud | pillars of pc_t | share of cells | GMAC at needed cells | dense GMAC | share "
          "| GMAC of a sparse export (finest level) | of the dense pass |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, a, b in clouds:
        pair = pp.prepare_pair(xyz32(a), xyz32(b), meta.grid, remove_ground=meta.ground_removed)
        got, dense = needed_macs(pair.t.pillar_cells, meta.config)
        # What flowkit.train.sparse_decode executes: convolutions and matrix products of the whole pass.
        sparse = count_macs(cfg, pair.arrays(), sparse=True)["total"] * meta.members
        whole = count_macs(cfg, pair.arrays())["total"] * meta.members  # the dense pass, head included
        print(f"| {name} | {pair.t.num_pillars} | {100 * pair.t.num_pillars / meta.grid.num_cells:.1f} % | "
              f"{got / 1e9:.3f} | {dense / 1e9:.3f} | {100 * got / dense:.0f} % | {sparse / 1e9:.3f} | "
              f"{100 * sparse / whole:.0f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
