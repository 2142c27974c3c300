"""FastFlow3D student in torch: sizes, input contract, batching, gradients."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_fixtures import tiny_config  # noqa: E402

from flowkit.runtime import preprocess as pp  # noqa: E402
from flowkit.train.student import (  # noqa: E402
    CONFIGS,
    FastFlow3D,
    FastFlow3DConfig,
    count_macs,
    count_parameters,
    to_tensors,
)

torch.set_num_threads(1)


def _pair(cfg, n=3000, seed=0):
    rng = np.random.default_rng(seed)
    a = np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(-2, 2, n)].astype(np.float32)
    b = a + rng.normal(0, 0.1, a.shape).astype(np.float32)
    return pp.prepare_pair(a, b, cfg.grid, remove_ground=False)


def test_paper_config_parameter_count():
    with torch.device("meta"):
        assert count_parameters(FastFlow3D("paper")) == 6_815_619


def test_cpu_config_is_at_least_10x_cheaper(real_pair_a):
    macs = {}
    for name, cfg in CONFIGS.items():
        pair = pp.prepare_pair(real_pair_a["pc0"], real_pair_a["pc1"], cfg.grid, remove_ground=False)
        macs[name] = count_macs(cfg, pair.arrays())
        assert macs[name]["total"] == macs[name]["conv"] + macs[name]["linear"]
        assert macs[name]["conv"] > 0.9 * macs[name]["total"]  # the U-Net dominates
    assert macs["paper"]["total"] > 1e11  # the 512^2 U-Net is 100+ GMAC per pair
    assert macs["paper"]["total"] >= 10 * macs["cpu"]["total"]
    model = FastFlow3D(CONFIGS["cpu"])
    assert count_macs(model, pair.arrays()) == macs["cpu"]  # a model counts like its config


def test_config_roundtrip_and_validation():
    cfg = CONFIGS["cpu"]
    assert FastFlow3DConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="divisible"):
        FastFlow3DConfig(grid=pp.Grid(x_range=(-50.0, 50.0), y_range=(-50.0, 50.0), pillar_size=(1.0, 1.0)))


def test_forward_contract_and_batching():
    cfg = tiny_config()
    model = FastFlow3D(cfg).eval()
    pairs = [_pair(cfg, seed=s, n=2000 + 300 * s) for s in range(3)]
    with torch.no_grad():
        single = [model(**to_tensors(p.arrays())) for p in pairs]
        batched = model(**to_tensors(pp.collate(pairs)), batch_size=3)
    for p, out in zip(pairs, single):
        assert out.shape == (p.t.num_points, 3) and out.dtype == torch.float32
    assert torch.allclose(torch.cat(single), batched, atol=1e-5)


def test_pillar_average_is_exact_mean():
    cfg = tiny_config()
    model = FastFlow3D(cfg).eval()
    pair = _pair(cfg)
    inp = to_tensors(pair.arrays())
    with torch.no_grad():
        avg = model.pillar_average(inp["points_t"], inp["pillar_offsets_t"]).numpy()
        enc = model.pillar_net(inp["points_t"]).numpy().astype(np.float64)
    off = pair.t.pillar_offsets
    want = np.stack([enc[off[k]:off[k + 1]].mean(0) for k in range(pair.t.num_pillars)])
    assert np.abs(avg - want).max() < 1e-5


def test_training_step_reaches_every_parameter():
    cfg = tiny_config()
    model = FastFlow3D(cfg).train()
    pairs = [_pair(cfg, seed=s) for s in range(2)]
    out = model(**to_tensors(pp.collate(pairs)), batch_size=2)
    out.pow(2).mean().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing


def _split(arrays: dict) -> tuple:
    """Network inputs -> (frame t's encoder inputs, frame t+1's, frame t's head inputs)."""
    t = to_tensors(arrays)
    return ((t["points_t"], t["pillar_offsets_t"], t["pillar_cells_t"]),
            (t["points_t1"], t["pillar_offsets_t1"], t["pillar_cells_t1"]),
            (t["points_t"], t["pillar_cells_t"], t["point_pillars_t"]))


@pytest.mark.parametrize("batch", [1, 3])
def test_forward_is_decode_of_two_encoded_frames(batch):
    # What the streaming graphs compute (one frame encoded at a time) is the one-graph forward.
    cfg = tiny_config()
    torch.manual_seed(0)
    model = FastFlow3D(cfg).eval()
    with torch.no_grad():
        for m in model.modules():  # non-trivial BatchNorm, as in a trained student
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    pairs = [_pair(cfg, seed=s, n=2000 + 300 * s) for s in range(batch)]
    arrays = pairs[0].arrays() if batch == 1 else pp.collate(pairs)
    frame_t, frame_t1, head = _split(arrays)
    with torch.no_grad():
        want = model(**to_tensors(arrays), batch_size=batch)
        levels_t = model.encode_frame(*frame_t, batch_size=batch)
        levels_t1 = model.encode_frame(*frame_t1, batch_size=batch)
        got = model.decode(levels_t, levels_t1, *head, batch_size=batch)
    assert len(levels_t) == len(cfg.encoder_channels) + 1
    assert levels_t[0].shape == (batch, cfg.pillar_channels, cfg.grid.ny, cfg.grid.nx)
    assert [x.shape[1] for x in levels_t[1:]] == list(cfg.encoder_channels)
    assert got.shape == want.shape == (sum(p.t.num_points for p in pairs), 3)
    assert (got - want).abs().max().item() <= 1e-6
    assert want.abs().max().item() > 1e-3  # not zeros on both sides


def test_ensemble_encode_and_decode_average_the_members():
    from flowkit.train.student import StudentEnsemble

    cfg = tiny_config()
    torch.manual_seed(0)
    ens = StudentEnsemble([FastFlow3D(cfg), FastFlow3D(cfg)]).eval()
    arrays = _pair(cfg).arrays()
    frame_t, frame_t1, head = _split(arrays)
    with torch.no_grad():
        levels_t, levels_t1 = ens.encode_frame(*frame_t), ens.encode_frame(*frame_t1)
        got = ens.decode(levels_t, levels_t1, *head)
        want = ens(**to_tensors(arrays))
    # Each level holds both members' channels, member 0's first.
    assert levels_t[0].shape[1] == 2 * cfg.pillar_channels
    assert torch.equal(levels_t[1][:, :cfg.encoder_channels[0]], ens.members[0].encode_frame(*frame_t)[1])
    assert (got - want).abs().max().item() <= 1e-6
