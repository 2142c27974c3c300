"""FastFlow3D, the ZeroFlow student, in torch.

Architecture (facts from the ZeroFlow/FastFlow3D papers and reference code):
a pillar encoder (Linear without bias -> BatchNorm1d -> ReLU, then the per-pillar
AVERAGE of its points' features), a BEV pseudo-image per frame, a U-Net whose
encoder weights are shared by both frames and whose scales are joined by
channel concatenation, and a per-point head on [joined pseudo-image feature,
U-Net output, offset from the pillar centre].

Input contract (the same tensors, names and order as the ONNX graph; build
them with :func:`flowkit.runtime.preprocess.prepare_pair` and ``.arrays()``, then
``torch.from_numpy`` each one):

==================  ===========  =======  ================================================
name                shape        dtype    meaning
==================  ===========  =======  ================================================
points_t            (N, 9)       float32  point features of kept pc_t points, sorted by pillar
pillar_offsets_t    (P + 1,)     int64    CSR offsets: pillar k owns rows offsets[k]:offsets[k+1]
pillar_cells_t      (P,)         int64    flat BEV cell (iy * nx + ix) of each pillar, unique
point_pillars_t     (N,)         int64    pillar (0..P-1) of each row of points_t
points_t1           (M, 9)       float32  same for pc_t1
pillar_offsets_t1   (Q + 1,)     int64
pillar_cells_t1     (Q,)         int64
==================  ===========  =======  ================================================

Output: (N, 3) float32 flow for the rows of ``points_t`` (metres per frame, in
the common frame), i.e. for input rows ``pair.t.point_index`` of pc_t.

Batching: :func:`flowkit.runtime.preprocess.collate` concatenates several pairs (cell
indices shifted by ``b * grid.num_cells``); call ``model(**batch,
batch_size=B)``. The ONNX export always has ``batch_size=1``. BatchNorm sees all
points / pixels of the batch, so batches of several pairs train best.

The network in two parts: :meth:`FastFlow3D.encode_frame` (one frame's voxels
-> its feature pyramid: pseudo-image and U-Net encoder stages; no other frame
involved) and :meth:`FastFlow3D.decode` (both frames' pyramids and frame t's
points -> flow). ``forward`` is their composition; the streaming export
(:mod:`flowkit.train.export.stream`) writes one graph of each.
"""
from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field, replace

import torch
from torch import nn
from torch.nn import functional as F

from flowkit.runtime.preprocess import INPUT_NAMES, NUM_FEATURES, Grid
from flowkit.train.sparse_decode import decode_at, pays_off

_ACTIVATIONS = {"gelu": nn.GELU, "relu": nn.ReLU}


@dataclass(frozen=True)
class FastFlow3DConfig:
    """Size of a FastFlow3D student.

    ``encoder_channels[k]`` / ``encoder_blocks[k]``: channels of U-Net encoder
    stage k and the number of stride-1 conv blocks after its stride-2 block.
    Decoder widths follow from these (each step's width is that of the skip it
    joins), as in the reference design.
    """

    name: str = "paper"
    grid: Grid = field(default_factory=Grid)
    pillar_channels: int = 32
    encoder_channels: tuple = (64, 128, 256)
    encoder_blocks: tuple = (3, 5, 5)
    head_hidden: int = 32
    activation: str = "gelu"  # of the conv blocks and the head; "relu" fuses into onnxruntime's CPU convs

    def __post_init__(self):
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}")
        if len(self.encoder_channels) != len(self.encoder_blocks):
            raise ValueError("encoder_channels and encoder_blocks must have the same length")
        factor = 2 ** len(self.encoder_channels)
        if self.grid.nx % factor or self.grid.ny % factor:
            raise ValueError(
                f"grid of {self.grid.nx}x{self.grid.ny} pillars must be divisible by {factor} "
                f"for a {len(self.encoder_channels)}-stage U-Net"
            )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["grid"] = self.grid.to_dict()
        d["encoder_channels"] = list(self.encoder_channels)
        d["encoder_blocks"] = list(self.encoder_blocks)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FastFlow3DConfig":
        d = dict(d)
        d["grid"] = Grid.from_dict(d["grid"])
        d["encoder_channels"] = tuple(d["encoder_channels"])
        d["encoder_blocks"] = tuple(d["encoder_blocks"])
        return cls(**d)


# CPU class: 0.4 m pillars (256^2, a car is still ~11x5 pillars), a quarter of the
# encoder width, one stride-1 block per stage: ~88x fewer MACs than "paper"
# on the real AV2 pair. Widths are multiples of 8 because onnxruntime's
# CPU convolutions work on blocks of 8/16 channels. ReLU instead of GELU:
# onnxruntime fuses it into the convolution (measured ~12% less network time).
_CPU = FastFlow3DConfig(name="cpu", grid=Grid(pillar_size=(0.4, 0.4)), pillar_channels=8,
                        encoder_channels=(16, 32, 64), encoder_blocks=(1, 1, 1), head_hidden=32, activation="relu")

CONFIGS = {
    # REFERENCE: 0.2 m pillars on a 102.4 m square (512^2), 32 pillar channels, 6,815,619 parameters.
    "paper": FastFlow3DConfig(),
    "cpu": _CPU,
    # Larger CPU students on the same grid (so one cache of training samples serves all three):
    # two stride-1 blocks per stage (a wider receptive field, ~1.2x the training step time), and
    # twice the width (~4x the convolution MACs, ~3x the step time). Neither scored better than
    # "cpu" on held-out sim data at 600 steps (docs/results/distillation_log.md, "Held-out sequences").
    "cpu-deep": replace(_CPU, name="cpu-deep", encoder_blocks=(2, 2, 2)),
    "cpu-wide": replace(_CPU, name="cpu-wide", pillar_channels=16, encoder_channels=(32, 64, 128)),
}


def conv_block(cin: int, cout: int, stride: int = 1, activation: str = "gelu") -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.BatchNorm2d(cout), _ACTIVATIONS[activation]())


class UpStep(nn.Module):
    """Decoder step: 1x1 conv on the coarse map, bilinear x2, 1x1 conv on the skip, concat, two 3x3 convs."""

    def __init__(self, coarse: int, skip: int, out: int):
        super().__init__()
        self.coarse = nn.Conv2d(coarse, skip, 1)
        self.skip = nn.Conv2d(skip, skip, 1)
        self.fuse = nn.Sequential(nn.Conv2d(2 * skip, out, 3, 1, 1), nn.Conv2d(out, out, 3, 1, 1))

    def forward(self, coarse, skip):
        up = F.interpolate(self.coarse(coarse), scale_factor=2.0, mode="bilinear", align_corners=False)
        # conv(cat[up, skip]) computed as conv(up) + conv(skip) with the two halves
        # of the same weight: identical result, without materializing the concat.
        conv, second = self.fuse
        k = up.shape[1]
        x = F.conv2d(up, conv.weight[:, :k], conv.bias, padding=1) + F.conv2d(self.skip(skip), conv.weight[:, k:], padding=1)
        return second(x)


class UNet(nn.Module):
    def __init__(self, cfg: FastFlow3DConfig):
        super().__init__()
        stages, cin = [], cfg.pillar_channels
        for cout, blocks in zip(cfg.encoder_channels, cfg.encoder_blocks):
            act = cfg.activation
            stages.append(nn.Sequential(conv_block(cin, cout, 2, act), *[conv_block(cout, cout, 1, act) for _ in range(blocks)]))
            cin = cout
        self.encoder = nn.ModuleList(stages)
        # Joined widths per scale, fine to coarse: both frames concatenated.
        joined = [2 * cfg.pillar_channels] + [2 * c for c in cfg.encoder_channels]
        steps, coarse = [], joined[-1]
        for skip in reversed(joined[:-1]):
            steps.append(UpStep(coarse, skip, skip))
            coarse = skip
        self.decoder = nn.ModuleList(steps)
        self.final = nn.Conv2d(joined[0], joined[0], 3, 1, 1)

    def pyramid(self, images):
        """Yield ``images`` (n, C, H, W), then the output of each encoder stage in turn.

        The encoder weights are shared: ``images`` may be one frame's canvases or
        both frames' as one batch. A generator, so a caller can work on each level
        as soon as it exists (``forward`` joins each one before the next stage
        runs, the op order of the exported graph).
        """
        yield images
        for stage in self.encoder:
            images = stage(images)
            yield images

    def decode(self, joined):
        """The joined pyramid (both frames' channels per scale, fine to coarse) -> the output map at level 0's size."""
        x = joined[-1]
        for step, skip in zip(self.decoder, reversed(joined[:-1])):
            x = step(x, skip)
        return self.final(x)

    def forward(self, frames):
        """``frames``: (2B, C, H, W), images t and t+1 of pair b at 2b and 2b+1 -> (output map, joined level 0).

        Running both frames as one batch shares the encoder weights and makes
        the joined (channel-concatenated) maps a free reshape.
        """
        joined = [join_pairs(x) for x in self.pyramid(frames)]
        return self.decode(joined), joined[0]


def join_pairs(x):
    """(2B, C, H, W) with frame t of pair b at 2b and t+1 at 2b+1 -> (B, 2C, H, W), t's channels first.

    The same tensor as ``torch.cat([x[0::2], x[1::2]], dim=1)``, without a copy.
    """
    return x.reshape(-1, 2 * x.shape[1], x.shape[2], x.shape[3])


class FastFlow3D(nn.Module):
    """FastFlow3D student; see the module docstring for the input contract."""

    input_names = INPUT_NAMES
    # True: with a batch of one, the finest decoder level runs at the cells the head reads only
    # (flowkit.train.sparse_decode; the same values). The exports set it; training leaves it off.
    sparse_decode = False

    def __init__(self, cfg: FastFlow3DConfig | str = "paper"):
        super().__init__()
        if isinstance(cfg, str):
            cfg = CONFIGS[cfg]
        self.cfg = cfg
        c = cfg.pillar_channels
        self.pillar_net = nn.Sequential(nn.Linear(NUM_FEATURES, c, bias=False), nn.BatchNorm1d(c), nn.ReLU())
        self.unet = UNet(cfg)
        self.head = nn.Sequential(nn.Linear(4 * c + 3, cfg.head_hidden), _ACTIVATIONS[cfg.activation](),
                                  nn.Linear(cfg.head_hidden, 3))

    def pillar_average(self, points, offsets):
        """Mean of the encoded point features per pillar (rows sorted by pillar, CSR offsets).

        Segment sums come from a float64 cumulative sum: float32 would lose
        ~1e-3 of precision over 10^5 rows, float64 keeps it below 1e-9. The
        running sum at the last row of each pillar minus that of the previous
        pillar is the pillar's sum (only P rows are shifted, never all N).
        """
        x = self.pillar_net(points).double()
        ends = torch.cumsum(x, dim=0)[offsets[1:] - 1]
        sums = ends - torch.cat([ends.new_zeros(1, x.shape[1]), ends[:-1]], dim=0)
        counts = (offsets[1:] - offsets[:-1]).to(torch.float64).unsqueeze(1)
        return (sums / counts).float()

    def pseudo_images(self, pillars_t, cells_t, pillars_t1, cells_t1, batch_size: int):
        """Scatter both frames' pillar features into the BEV canvases: (2B, C, H, W), frame t of pair b at 2b.

        :meth:`pseudo_image` of each frame, interleaved, in one scatter.
        """
        hw = self.cfg.grid.num_cells
        c = pillars_t.shape[1]
        # cell b*hw + k of pair b goes to image 2b (frame t) or 2b + 1 (frame t+1), at channel plane ch.
        image = torch.cat([(cells_t // hw) * 2, (cells_t1 // hw) * 2 + 1])
        cell = torch.cat([cells_t % hw, cells_t1 % hw])
        return self._canvas(image * (c * hw) + cell, c, (pillars_t, pillars_t1), 2 * batch_size)

    def pseudo_image(self, pillars, cells, batch_size: int = 1):
        """Scatter one frame's pillar features into its BEV canvases: (B, C, H, W), pair b's at b."""
        hw = self.cfg.grid.num_cells
        c = pillars.shape[1]
        # Cell b*hw + k of pair b goes to image b; with one pair the cell is its own offset (no division in the graph).
        offsets = cells if batch_size == 1 else (cells // hw) * (c * hw) + cells % hw
        return self._canvas(offsets, c, (pillars,), batch_size)

    def _canvas(self, offsets, c: int, values, images: int):
        """Blocks of (P_i, c) pillar features -> (images, c, H, W) canvases.

        Row p of the concatenated ``values`` goes to flat NCHW element
        ``offsets[p] + ch * H * W`` for each channel ch: a ScatterND of unique
        indices without a reduction, and no layout transpose afterwards. (The
        op order here is that of the shipped one-graph models: keep it, so
        their initializer names stay those ``export_from_onnx`` matches.)
        """
        g = self.cfg.grid
        hw = g.num_cells
        index = offsets.unsqueeze(1) + torch.arange(c, dtype=offsets.dtype, device=offsets.device) * hw
        values = torch.cat(values, dim=0) if len(values) > 1 else values[0]
        canvas = values.new_zeros(images * c * hw)
        canvas = canvas.index_put((index.reshape(-1),), values.reshape(-1))
        return canvas.reshape(images, c, g.ny, g.nx)

    @staticmethod
    def gather_cells(image, cells, batch_size: int = 1):
        """Rows (P, C) of a (B, C, H, W) map at flat cells ``b * H * W + iy * W + ix``."""
        c = image.shape[1]
        # With one pair the (C, H*W) view needs no transpose (the exported case).
        flat = image.reshape(c, -1) if batch_size == 1 else image.transpose(0, 1).reshape(c, -1)
        return flat[:, cells].transpose(0, 1)

    def encode_frame(self, points, pillar_offsets, pillar_cells, batch_size: int = 1) -> tuple:
        """One frame's voxels -> its feature pyramid ``(level0, level1, ..., levelK)``.

        ``points``, ``pillar_offsets``, ``pillar_cells``: one frame's inputs (the
        ``*_t`` or ``*_t1`` tensors of the input contract: a
        :class:`flowkit.runtime.preprocess.Voxels`'s ``features``,
        ``pillar_offsets``, ``pillar_cells``). level0 is the
        pseudo-image (B, C, H, W), level k the output of U-Net encoder stage k.
        Nothing in it depends on the other frame: in a stream each frame is
        encoded once (the encoder graph of :mod:`flowkit.train.export.stream`).
        """
        images = self.pseudo_image(self.pillar_average(points, pillar_offsets), pillar_cells, batch_size)
        return tuple(self.unet.pyramid(images))

    def decode(self, levels_t, levels_t1, points_t, pillar_cells_t, point_pillars_t, batch_size: int = 1):
        """Both frames' pyramids (:meth:`encode_frame`) and frame t's points -> (N, 3) flow of ``points_t``.

        The frames meet here: each level of t and t+1 joined by channel
        concatenation, then the U-Net decoder and the per-point head.
        """
        joined = [torch.cat([a, b], dim=1) for a, b in zip(levels_t, levels_t1)]
        if self._sparse(batch_size):
            return self._head(joined[0], decode_at(self.unet, joined, pillar_cells_t), points_t, pillar_cells_t,
                              point_pillars_t, batch_size)
        return self._head(joined[0], self.unet.decode(joined), points_t, pillar_cells_t, point_pillars_t, batch_size)

    def _sparse(self, batch_size: int) -> bool:
        return self.sparse_decode and batch_size == 1

    def _head(self, joined, out, points_t, pillar_cells_t, point_pillars_t, batch_size: int):
        """Per-point flow from the joined pseudo-images ``joined`` (B, 2C, H, W) and the U-Net output ``out``:
        its map (B, 2C, H, W), or its rows at ``pillar_cells_t`` already (:func:`decode_at`)."""
        # The head's first Linear acts on [joined feature, U-Net feature, offset]. The
        # map features are the same for all points of a pillar, so their share of
        # the Linear (and its bias) runs once per pillar and is gathered per point:
        # the same function as the per-point concat, with P instead of N map lookups.
        # addmm exports as one Gemm whose C input is the gathered pillar part.
        first, act, last = self.head
        n_map = first.in_features - 3
        per_pillar = torch.cat([self.gather_cells(joined, pillar_cells_t, batch_size),
                                out if out.dim() == 2 else self.gather_cells(out, pillar_cells_t, batch_size)], dim=1)
        pillar_hidden = torch.addmm(first.bias, per_pillar, first.weight[:, :n_map].t())
        hidden = torch.addmm(pillar_hidden[point_pillars_t], points_t[:, 6:9], first.weight[:, n_map:].t())
        return last(act(hidden))

    def forward(self, points_t, pillar_offsets_t, pillar_cells_t, point_pillars_t,
                points_t1, pillar_offsets_t1, pillar_cells_t1, batch_size: int = 1):
        """``decode(encode_frame(t), encode_frame(t1), points_t, ...)``, with both frames encoded at once.

        The two frames go through the shared encoder as one batch of 2B images
        (frame t of pair b at 2b, t+1 at 2b+1): in training BatchNorm takes its
        statistics over both frames, and the one-graph export runs each
        convolution once. Joining a level's two frames is then a free reshape
        (:func:`join_pairs`) instead of the concatenation ``decode`` does; the
        values are the same (``tests/test_student.py`` checks it). The traced op
        order is that of the shipped models' export: ``export_from_onnx`` finds
        their weights by the initializer names it gives.
        """
        frames = self.pseudo_images(
            self.pillar_average(points_t, pillar_offsets_t), pillar_cells_t,
            self.pillar_average(points_t1, pillar_offsets_t1), pillar_cells_t1, batch_size,
        )
        if self._sparse(batch_size):
            levels = [join_pairs(x) for x in self.unet.pyramid(frames)]
            return self._head(levels[0], decode_at(self.unet, levels, pillar_cells_t), points_t, pillar_cells_t,
                              point_pillars_t, batch_size)
        out, joined = self.unet(frames)  # UNet.pyramid, join_pairs per level, UNet.decode
        return self._head(joined, out, points_t, pillar_cells_t, point_pillars_t, batch_size)


class StudentEnsemble(nn.Module):
    """The mean flow of several FastFlow3D students of one config, as one network.

    Every member sees the same inputs (one voxelization serves all), so the
    exported graph has the single-student signature and the runtime needs no
    change; the cost is one U-Net per member. Students trained on different data
    or augmentation make partly independent errors on unseen scenes, and their
    mean is measured to be better than either (docs/results/distillation_log.md, "Held-out
    sequences"). Weights averaged across such students do not work: they sit in
    different minima (measured: about zero flow).
    """

    input_names = INPUT_NAMES

    def __init__(self, members):
        super().__init__()
        members = list(members)
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 students, got {len(members)}")
        for i, m in enumerate(members):
            if not isinstance(m, FastFlow3D):  # also refuses a nested ensemble
                raise TypeError(f"ensemble member {i} must be a FastFlow3D, got {type(m).__name__}")
        cfg = members[0].cfg
        for i, m in enumerate(members[1:], 1):
            if m.cfg != cfg:
                raise ValueError(f"ensemble members must share one config (grid and sizes): member {i} is "
                                 f"{m.cfg.name!r} {m.cfg.to_dict()}, member 0 {cfg.name!r} {cfg.to_dict()}")
        self.cfg = cfg
        self.members = nn.ModuleList(members)

    def forward(self, *inputs, batch_size: int = 1, **named):
        flows = [m(*inputs, batch_size=batch_size, **named) for m in self.members]
        return torch.stack(flows).mean(dim=0)

    def encode_frame(self, points, pillar_offsets, pillar_cells, batch_size: int = 1) -> tuple:
        """Every member's :meth:`FastFlow3D.encode_frame`, joined per level along the channels (member 0 first)."""
        pyramids = [m.encode_frame(points, pillar_offsets, pillar_cells, batch_size) for m in self.members]
        return tuple(torch.cat(levels, dim=1) for levels in zip(*pyramids))

    def decode(self, levels_t, levels_t1, points_t, pillar_cells_t, point_pillars_t, batch_size: int = 1):
        """Splits each level of :meth:`encode_frame` back into its members' channels, decodes each member, averages."""
        k, n = len(levels_t), len(self.members)
        chunks = [torch.chunk(level, n, dim=1) for level in (*levels_t, *levels_t1)]
        flows = [m.decode([c[i] for c in chunks[:k]], [c[i] for c in chunks[k:]],
                          points_t, pillar_cells_t, point_pillars_t, batch_size)
                 for i, m in enumerate(self.members)]
        return torch.stack(flows).mean(dim=0)


def members_of(model: nn.Module) -> list:
    """The FastFlow3D students of ``model``: its members for an ensemble, else ``[model]``."""
    return list(model.members) if isinstance(model, StudentEnsemble) else [model]


def with_sparse_decode(model: nn.Module, on: bool | None = True) -> nn.Module:
    """A copy of ``model`` (a student or an ensemble) whose members' ``sparse_decode`` is ``on``; None
    chooses by the config (:func:`flowkit.train.sparse_decode.pays_off`)."""
    on = pays_off(model.cfg) if on is None else on
    model = copy.deepcopy(model)
    for m in members_of(model):
        m.sparse_decode = on
    return model


def to_tensors(arrays: dict) -> dict:
    """numpy network inputs (``PairInputs.arrays()`` or ``collate``) -> torch tensors."""
    return {name: torch.from_numpy(arrays[name]) for name in INPUT_NAMES}


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_macs(model_or_cfg, inputs: dict, *, sparse: bool = False) -> dict:
    """Multiply-accumulates of one forward pass on ``inputs`` (batch size 1).

    ``model_or_cfg``: a FastFlow3D, a StudentEnsemble (the sum over its
    members) or a FastFlow3DConfig (MACs do not depend on the weights). Returns ``{"total", "conv", "linear"}``: counted
    by torch's FlopCounterMode (2 FLOPs per MAC) on a copy of the model on the
    "meta" device, so nothing is computed and even the paper config takes a
    moment. Element-wise ops (norms, activations, the pillar average,
    gathers) are not counted; they are small next to the convolutions.
    ``sparse``: the pass of a sparse export (:mod:`flowkit.train.sparse_decode`), whose finest level's
    work depends on where the pillars are; it runs on the CPU with untrained weights, and its
    matrix products there count as "linear".
    """
    from torch.utils.flop_counter import FlopCounterMode

    if isinstance(model_or_cfg, StudentEnsemble):
        one = count_macs(model_or_cfg.cfg, inputs, sparse=sparse)
        return {k: v * len(model_or_cfg.members) for k, v in one.items()}
    cfg = model_or_cfg.cfg if isinstance(model_or_cfg, FastFlow3D) else model_or_cfg
    with torch.device("cpu" if sparse else "meta"):
        model = FastFlow3D(cfg).eval()
    model.sparse_decode = sparse
    meta_inputs = {k: torch.as_tensor(v).to("cpu" if sparse else "meta") for k, v in inputs.items()}
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(**meta_inputs)
    by_op = counter.get_flop_counts().get("Global", {})
    conv = sum(v for op, v in by_op.items() if "convolution" in str(op)) // 2
    total = counter.get_total_flops() // 2
    return {"total": total, "conv": conv, "linear": total - conv}
