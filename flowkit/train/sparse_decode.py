"""The U-Net's finest decoder step and final convolution, evaluated only at the cells the head reads.

The head reads the U-Net output at the pillars of ``pc_t`` alone, a few percent of the BEV grid.
The finest level has the most cells, and everything from its decoder step to the output is
linear: two 1x1 convolutions, a x2 bilinear upsampling and three 3x3 convolutions, with no
activation between them. So an export may compute that part at the cells that the output at the
pillars depends on, and nowhere else:

- the needed cells are the pillars of ``pc_t`` grown by 1, 2 and 3 cells (one ring per 3x3
  convolution), found by max-pooling their mask (:class:`NeededCells`);
- a 3x3 convolution at a ring is one gather of each cell's 9 neighbours among the needed rows (a
  neighbour outside the ring below, or outside the grid, reads a zero row, as the zero padding
  of the dense map does) and one matrix product;
- the upsampled map at the needed cells is the bilinear formula itself (two coarse rows per axis,
  weights 1/4 and 3/4, clamped at the grid's edge), the skip map a 1x1 convolution of the joined
  pseudo-images gathered there.

The result equals the dense evaluation up to float rounding (``tests/test_sparse_decode.py``
compares the two), with the same weights, so a model exported either way is the same model. The
coarser levels stay dense: most of their cells are needed. Batch size 1 only (the exported case).
Whether it is faster depends on the config and the cloud (:func:`pays_off`).
"""
from __future__ import annotations

import torch
from torch.nn import functional as F


def pays_off(cfg) -> bool:
    """Whether the exports of a ``FastFlow3DConfig`` decode sparsely by default: where the finest level
    joins 32 channels or more. Narrower, its dense convolutions are so cheap that the gathers cost
    as much as they save, and more on sweeps whose pillars lie far apart (docs/speed.md, "The finest
    level at the needed cells only")."""
    return 2 * cfg.pillar_channels >= 32


# Kernel offsets (dy, dx) in the order of a 3x3 weight's (kh, kw) positions.
_OFFSETS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]


class NeededCells:
    """The cells the output at ``cells`` (flat, of an ``ny`` x ``nx`` grid) depends on, ring by ring.

    ``cells`` grown by 1, 2 and 3 cells (Chebyshev; inside the grid) are where the finest step's
    second and first fuse convolution, and the maps the first one reads, are needed. Every grown set
    is kept as rows of the largest (``self.cells``, ascending), so one table of the grid finds any
    cell's row and each ring's rows come from the max-pooled mask of the ring inside it.
    """

    def __init__(self, cells: torch.Tensor, ny: int, nx: int):
        self.nx, self.width = nx, nx + 2  # a one-cell border: every neighbour of a grid cell has a padded index
        mask = torch.zeros(ny * nx, dtype=torch.float32).index_put((cells,), torch.ones(cells.shape[0]))
        rings = [mask.reshape(1, 1, ny, nx)]
        for _ in range(3):
            rings.append(F.max_pool2d(rings[-1], 3, 1, 1))
        self.cells = torch.nonzero(rings[3].reshape(-1)).reshape(-1)
        # rows[k]: the rows of self.cells within k + 1 cells of ``cells``.
        self.rows = [torch.nonzero(r.reshape(-1)[self.cells]).reshape(-1) for r in rings[1:3]]
        n = self.cells.shape[0]
        table = torch.zeros((ny + 2) * self.width, dtype=torch.int64) + n  # n: a cell that is not needed
        self.table = table.index_put((self._padded(self.cells),), torch.arange(n, dtype=torch.int64))
        self.offsets = torch.tensor([dy * self.width + dx for dy, dx in _OFFSETS], dtype=torch.int64)

    def _padded(self, cells):
        return (cells // self.nx + 1) * self.width + cells % self.nx + 1

    def near(self, at: torch.Tensor, known: torch.Tensor | None) -> torch.Tensor:
        """(len(at), 9): for each cell ``at`` and kernel offset, the neighbour's index among the rows
        ``known`` of ``self.cells`` (all of them for None), or ``len(known)`` where it is not one of them."""
        rows = self.table[self._padded(at).unsqueeze(1) + self.offsets.unsqueeze(0)]  # in self.cells; n: none
        if known is None:
            return rows
        n, k = self.cells.shape[0], known.shape[0]
        position = (torch.zeros(n + 1, dtype=torch.int64) + k).index_put((known,), torch.arange(k, dtype=torch.int64))
        return position[rows]


def conv3x3(rows: torch.Tensor, near: torch.Tensor, conv) -> torch.Tensor:
    """``conv`` (a 3x3 Conv2d with padding 1) of a map known at ``rows`` (R, Cin) and zero elsewhere,
    at the cells whose neighbours' rows are ``near`` (Q, 9; R: none): (Q, Cout), one matrix product."""
    w = conv.weight
    ext = torch.cat([rows, rows.new_zeros(1, rows.shape[1])], dim=0)
    patches = ext[near].reshape(near.shape[0], 9 * w.shape[1])  # offset-major, as the kernel below
    return torch.matmul(patches, w.permute(2, 3, 1, 0).reshape(9 * w.shape[1], w.shape[0])) + conv.bias


def _bilinear_taps(i: torch.Tensor, n: int) -> list:
    """The two coarse indices and weights of x2 bilinear upsampling (align_corners=False) along one axis."""
    k0 = torch.div(i - 1, 2, rounding_mode="floor")
    w1 = torch.where(i % 2 == 0, 0.75, 0.25)
    return [(k0.clamp(0, n - 1), (1.0 - w1).unsqueeze(1)), ((k0 + 1).clamp(0, n - 1), w1.unsqueeze(1))]


def decode_at(unet, joined: list, cells: torch.Tensor) -> torch.Tensor:
    """``unet.decode(joined)`` read at the flat cells ``cells`` of a batch of one: (len(cells), C0).

    The same values as ``FastFlow3D.gather_cells(unet.decode(joined), cells)``; the coarse decoder
    steps run densely, the finest one and the final convolution at the needed cells only.
    """
    x = joined[-1]
    for step, skip in zip(unet.decoder[:-1], reversed(joined[1:-1])):
        x = step(x, skip)
    last, skip_map = unet.decoder[-1], joined[0]
    ny, nx = skip_map.shape[2], skip_map.shape[3]
    need = NeededCells(cells, ny, nx)
    at = need.cells

    # The upsampled coarse map there: the coarse 1x1 convolution (dense, on the coarse grid) read at
    # the four bilinear taps of each cell.
    coarse = last.coarse(x)[0]
    hc, wc = coarse.shape[1], coarse.shape[2]
    coarse = coarse.reshape(coarse.shape[0], hc * wc).transpose(0, 1)  # (Hc * Wc, C) rows
    up = None
    for ky, wy in _bilinear_taps(at // nx, hc):
        for kx, wx in _bilinear_taps(at % nx, wc):
            term = coarse[ky * wc + kx] * (wy * wx)
            up = term if up is None else up + term
    # The skip map there: the 1x1 convolution of the joined pseudo-images.
    rows = skip_map.reshape(skip_map.shape[1], -1)[:, at].transpose(0, 1)
    skip = torch.matmul(rows, last.skip.weight[:, :, 0, 0].t()) + last.skip.bias

    first, second = last.fuse
    ring2, ring1 = need.rows[1], need.rows[0]
    y = conv3x3(torch.cat([up, skip], dim=1), need.near(at[ring2], None), first)  # upsampled channels first, as in UpStep
    y = conv3x3(y, need.near(at[ring1], ring2), second)
    return conv3x3(y, need.near(cells, ring1), unet.final)
