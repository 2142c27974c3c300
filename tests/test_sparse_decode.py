"""The finest decoder level evaluated at the needed cells only: the dense network's values, in torch and in
onnxruntime, and exports of it that the weight readers and the stream exporter take back."""
from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from model_fixtures import tiny_config  # noqa: E402

from flowkit.runtime import preprocess as pp  # noqa: E402
from flowkit.runtime.session import open_session  # noqa: E402
from flowkit.train.export import export  # noqa: E402
from flowkit.train.export.weights import decodes_sparsely, student_from_onnx  # noqa: E402
from flowkit.train.sparse_decode import pays_off  # noqa: E402
from flowkit.train.student import (  # noqa: E402
    FastFlow3D,
    StudentEnsemble,
    count_macs,
    to_tensors,
    with_sparse_decode,
)

torch.set_num_threads(1)


def _cloud(grid, n, seed):
    """Random points over the whole grid, some in its corners and along its edges (where the zero
    padding of the dense maps matters), and a moved copy."""
    rng = np.random.default_rng(seed)
    lo = np.array([grid.x_range[0], grid.y_range[0], -1.0])
    hi = np.array([grid.x_range[1], grid.y_range[1], 2.0])
    a = rng.uniform(lo, hi, (n, 3))
    eps = 1e-3
    a[:4, :2] = [[lo[0] + eps, lo[1] + eps], [lo[0] + eps, hi[1] - eps], [hi[0] - eps, lo[1] + eps], [hi[0] - eps, hi[1] - eps]]
    a[4:40, 0] = lo[0] + eps
    a[40:80, 1] = hi[1] - eps
    a = a.astype(np.float32)
    return a, a + rng.normal(0, 0.1, a.shape).astype(np.float32)


def _wide_config():
    """A small config whose finest level joins 32 channels (sparse by default)."""
    return replace(tiny_config(pillar=0.8), name="wide", pillar_channels=16)


def _random_model(cfg, seed=0):
    torch.manual_seed(seed)
    model = FastFlow3D(cfg).eval()
    with torch.no_grad():  # BatchNorm away from the identity, so the graph is not degenerate
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    return model


@pytest.mark.parametrize("make_cfg", [tiny_config, _wide_config])
def test_sparse_decode_gives_the_dense_flow_in_torch(make_cfg):
    cfg = make_cfg()
    dense = _random_model(cfg)
    sparse = with_sparse_decode(dense)
    assert not dense.sparse_decode and sparse.sparse_decode
    for n, seed in ((3000, 1), (40, 2)):  # many pillars, and a few far apart
        pair = pp.prepare_pair(*_cloud(cfg.grid, n, seed), cfg.grid, remove_ground=False)
        args = to_tensors(pair.arrays())
        with torch.no_grad():
            want = dense(**args)
            got = sparse(**args)
            # The stream's decoder graph decodes from the two pyramids.
            levels_t = sparse.encode_frame(args["points_t"], args["pillar_offsets_t"], args["pillar_cells_t"])
            levels_t1 = sparse.encode_frame(args["points_t1"], args["pillar_offsets_t1"], args["pillar_cells_t1"])
            streamed = sparse.decode(levels_t, levels_t1, args["points_t"], args["pillar_cells_t"], args["point_pillars_t"])
        assert float(want.abs().max()) > 0.01
        assert float((got - want).abs().max()) <= 1e-5
        assert float((streamed - want).abs().max()) <= 1e-5


def test_a_batch_of_several_pairs_decodes_densely():
    cfg = tiny_config()
    model = with_sparse_decode(_random_model(cfg))
    pairs = [pp.prepare_pair(*_cloud(cfg.grid, 500, s), cfg.grid, remove_ground=False) for s in (3, 4)]
    batch = {k: torch.from_numpy(v) for k, v in pp.collate(pairs).items()}
    dense = copy.deepcopy(model)
    dense.sparse_decode = False
    with torch.no_grad():
        assert torch.equal(model(**batch, batch_size=2), dense(**batch, batch_size=2))


def test_sparse_export_runs_in_onnxruntime_as_the_dense_one(tmp_path):
    cfg = tiny_config()
    model = _random_model(cfg)
    export(model, tmp_path / "dense.onnx", sparse_decode=False)
    export(model, tmp_path / "sparse.onnx", sparse_decode=True)
    export(model, tmp_path / "default.onnx")
    assert decodes_sparsely(onnx.load(str(tmp_path / "sparse.onnx")))
    assert not decodes_sparsely(onnx.load(str(tmp_path / "dense.onnx")))
    assert decodes_sparsely(onnx.load(str(tmp_path / "default.onnx"))) == pays_off(cfg) is False
    pair = pp.prepare_pair(*_cloud(cfg.grid, 4000, 5), cfg.grid, remove_ground=False)  # not the traced sizes
    feeds = pair.arrays()
    want = open_session(tmp_path / "dense.onnx", num_threads=1).run(None, feeds)[0]
    got = open_session(tmp_path / "sparse.onnx", num_threads=1).run(None, feeds)[0]
    assert got.shape == want.shape == (pair.t.num_points, 3)
    assert float(np.abs(got - want).max()) <= 1e-5


def test_weights_and_stream_pair_come_back_from_a_sparse_export(tmp_path):
    from flowkit.runtime.estimator import Estimator
    from flowkit.runtime.stream import FlowStream
    from flowkit.train.export import export_from_onnx

    cfg = _wide_config()
    assert pays_off(cfg)
    model = _random_model(cfg, seed=3)
    path = tmp_path / "wide.onnx"
    export(model, path)
    assert decodes_sparsely(onnx.load(str(path)))
    back = student_from_onnx(path)
    pair = pp.prepare_pair(*_cloud(cfg.grid, 2500, 6), cfg.grid, remove_ground=False)
    with torch.no_grad():
        assert float((back(**to_tensors(pair.arrays())) - model(**to_tensors(pair.arrays()))).abs().max()) <= 1e-5
    export_from_onnx(path)
    a, b = _cloud(cfg.grid, 3000, 7)
    stream = FlowStream(path, num_threads=1)
    stream.push(a)
    got = stream.push(b)
    want = Estimator(path, num_threads=1).predict(a, b)
    assert np.nanmax(np.abs(want)) > 0.01 and np.nanmax(np.abs(got - want)) <= 1e-5


def test_an_ensemble_exports_sparsely_and_comes_back(tmp_path):
    torch.manual_seed(4)
    cfg = tiny_config()
    ensemble = StudentEnsemble([_random_model(cfg, seed=s) for s in (5, 6)])
    path = tmp_path / "ens.onnx"
    export(ensemble, path, sparse_decode=True)
    back = student_from_onnx(path)
    assert isinstance(back, StudentEnsemble) and len(back.members) == 2


def test_the_sparse_pass_executes_fewer_macs_and_as_many_when_every_cell_is_a_pillar():
    cfg = tiny_config()
    pair = pp.prepare_pair(*_cloud(cfg.grid, 300, 8), cfg.grid, remove_ground=False)
    dense, sparse = count_macs(cfg, pair.arrays())["total"], count_macs(cfg, pair.arrays(), sparse=True)["total"]
    assert 0 < sparse < dense
    g = cfg.grid  # one point at the centre of every pillar: every cell is needed
    iy, ix = np.divmod(np.arange(g.num_cells), g.nx)
    full = np.c_[g.x_range[0] + (ix + 0.5) * g.pillar_size[0], g.y_range[0] + (iy + 0.5) * g.pillar_size[1],
                 np.zeros(g.num_cells)].astype(np.float32)
    pair = pp.prepare_pair(full, full, g, remove_ground=False)
    assert pair.t.num_pillars == g.num_cells
    assert count_macs(cfg, pair.arrays(), sparse=True)["total"] == count_macs(cfg, pair.arrays())["total"]
