"""The learned detector's pre- and post-processing (flowkit.trackflow.learned) and its export."""
import numpy as np
import pytest

pytest.importorskip("filterpy")  # flowkit.trackflow needs the trackflow extra

from flowkit.trackflow.boxes import CAR, PEDESTRIAN, Boxes  # noqa: E402
from flowkit.trackflow.learned import NUM_FEATURES, BevConfig, bev_input, decode  # noqa: E402

CFG = BevConfig()


def street(seed=0):
    """A flat road at z = -1.7 m (a roof sensor's frame) with a car-sized block and a person."""
    rng = np.random.default_rng(seed)
    road = np.column_stack([rng.uniform(-30, 30, 40000), rng.uniform(-30, 30, 40000), np.full(40000, -1.7)])
    car = np.column_stack([rng.uniform(8, 12.5, 3000), rng.uniform(2, 4, 3000), rng.uniform(-1.5, -0.2, 3000)])
    person = np.column_stack([rng.uniform(-5.3, -4.8, 400), rng.uniform(6, 6.5, 400), rng.uniform(-1.6, 0.0, 400)])
    return np.concatenate([road, car, person])


def test_bev_input_uses_heights_above_the_ground_whatever_the_sensor_height():
    pts = street()
    x, ground = bev_input(pts, CFG)
    assert x.shape == (1, NUM_FEATURES, CFG.size, CFG.size) and x.dtype == np.float32
    assert ground.shape == (CFG.out_size, CFG.out_size)
    i, j = int((10 + CFG.half_range_m) / CFG.cell_m), int((3 + CFG.half_range_m) / CFG.cell_m)
    assert x[0, 0, i, j] == 1.0  # the car's cells are occupied
    assert x[0, 2, i, j] * CFG.max_height_m == pytest.approx(1.5, abs=0.1)  # its top, 1.5 m above the road
    road_cell = int((-20 + CFG.half_range_m) / CFG.cell_m)
    assert x[0, 0, road_cell, road_cell] == 0.0  # the road itself is removed
    raised = pts + [0, 0, 3.0]  # the same street seen from 3 m higher up
    assert np.array_equal(bev_input(raised, CFG)[0], x)
    assert np.allclose(ground[i // 2, j // 2], -1.7, atol=0.05)


def test_bev_input_of_an_empty_or_all_nan_cloud_is_empty():
    for pts in (np.zeros((0, 3)), np.full((5, 3), np.nan)):
        x, _ = bev_input(pts, CFG)
        assert not x.any()


def test_decode_reads_back_the_training_targets():
    pytest.importorskip("torch")
    from flowkit.train.detector import targets

    pts = street()
    _, ground = bev_input(pts, CFG)
    truth = Boxes.from_params(np.array([[10.25, 3.0, -0.85, 4.5, 2.0, 1.3, 0.3],
                                        [-5.05, 6.25, -0.8, 0.5, 0.5, 1.6, -1.0]]),
                              label=np.array([CAR, PEDESTRIAN]))
    heat, reg, mask = targets(truth, np.array([3000, 400]), ground, CFG)
    assert mask.sum() == 2 and heat.max() == 1.0
    peaks = np.where(heat == 1.0, heat, 0.0)  # what the graph's non-maximum suppression leaves
    out = decode(peaks, reg, ground, CFG, min_score=0.5)
    order = np.argsort(out.label)[::-1]
    assert out.label[order].tolist() == [CAR, PEDESTRIAN]
    assert np.allclose(out.params[order], truth.params, atol=1e-4)


def test_targets_skip_boxes_with_too_few_points():
    pytest.importorskip("torch")
    from flowkit.train.detector import MIN_POINTS, targets

    truth = Boxes.from_params(np.array([[10.0, 3.0, -0.8, 4.5, 2.0, 1.3, 0.0]]), label=np.array([CAR]))
    _, _, mask = targets(truth, np.array([MIN_POINTS - 1]), np.zeros((CFG.out_size, CFG.out_size)), CFG)
    assert mask.sum() == 0


def test_an_exported_detector_runs_through_onnx_and_needs_its_metadata(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import onnx

    from flowkit.trackflow.learned import LearnedDetector
    from flowkit.train.detector import BevDetector, export

    path = tmp_path / "det.onnx"
    export(BevDetector(width=8), CFG, path, training={"steps": 0})
    det = LearnedDetector(path, min_score=0.0)
    assert det.config == CFG
    boxes = det(street())
    assert isinstance(boxes, Boxes) and len(boxes) > 0 and np.isfinite(boxes.params).all()
    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(proto, str(bare))
    with pytest.raises(ValueError, match="not a flowkit learned detector"):
        LearnedDetector(bare)


def test_circle_nms_keeps_the_stronger_of_two_close_peaks_of_one_class():
    from flowkit.trackflow.learned import NMS_RADIUS_M, circle_nms

    r = NMS_RADIUS_M[CAR]
    xy = np.array([[0.0, 0.0], [0.5 * r, 0.0], [2.0 * r, 0.0], [0.1, 0.0]])
    score = np.array([0.5, 0.9, 0.8, 0.7])
    label = np.array([CAR, CAR, CAR, PEDESTRIAN])
    # The weaker car beside the strongest goes; the far car and the pedestrian (another class) stay.
    assert circle_nms(xy, score, label).tolist() == [False, True, True, True]


def test_the_shipped_detector_finds_the_cars_of_a_sim_test_frame():
    from flowkit.sim import make_sequence, split_seeds
    from flowkit.trackflow.learned import LearnedDetector, shipped_detector

    if not shipped_detector().exists():
        pytest.skip("models/detector.onnx is not in this checkout")
    frame = make_sequence(split_seeds("test", 1)[0], frames=1)[0]
    gt = Boxes.from_sim(frame.boxes, frame.class_names)
    inside = gt.point_box_index(frame.points[:, :3])
    seen = (gt.label == CAR) & (np.bincount(inside[inside >= 0], minlength=len(gt)) >= 20)
    seen &= np.abs(gt.params[:, :2]).max(axis=1) <= 40
    found = LearnedDetector(num_threads=1)(frame.points)
    cars = found.params[found.label == CAR, :2]
    assert seen.sum() >= 3 and len(cars)
    hit = np.linalg.norm(gt.params[seen, None, :2] - cars[None], axis=2).min(axis=1) <= 1.0
    assert hit.mean() >= 0.7, f"found {hit.sum()} of {seen.sum()} cars"


def test_train_detector_command_trains_exports_and_resumes(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from flowkit.cli import main
    from flowkit.trackflow.learned import LearnedDetector

    out, model = tmp_path / "work", tmp_path / "det.onnx"
    argv = ["train-detector", "--out", str(out), "--frames", "2", "--steps", "2", "--batch", "1",
            "--save-every", "1", "--threads", "1", "--export", str(model)]
    assert main(argv) == 0
    assert (out / "frames.npz").exists() and (out / "checkpoint.pt").exists()
    boxes = LearnedDetector(model, min_score=0.0)(street())
    assert isinstance(boxes, Boxes) and np.isfinite(boxes.params).all()
    assert main(argv) == 0  # the same command again resumes from the checkpoint: no step left to run
    assert "resumed at step 2" in (out / "log.txt").read_text()
    capsys.readouterr()
    # The folder keeps its 2 frames and its 2-step schedule: other values are refused by name.
    assert main(["train-detector", "--out", str(out), "--batch", "3", "--steps", "2"]) == 2
    assert "--batch 3" in capsys.readouterr().err
    assert main(["train-detector", "--out", str(out), "--frames", "2", "--batch", "1", "--steps", "3"]) == 2
    assert "--steps 2" in capsys.readouterr().err
    # A checkpoint of the two-level network does not load into the three-level one: refused by name.
    assert main([*argv, "--levels", "3"]) == 2
    assert "--levels 2" in capsys.readouterr().err


@pytest.mark.parametrize("levels", [2, 3])
def test_both_detector_networks_give_one_output_cell_per_two_raster_cells(levels):
    torch = pytest.importorskip("torch")
    from flowkit.train.detector import BevDetector

    net = BevDetector(width=8, levels=levels).eval()
    heat, reg = net(torch.zeros(1, NUM_FEATURES, CFG.size, CFG.size))
    assert heat.shape[-2:] == reg.shape[-2:] == (CFG.out_size, CFG.out_size)
    # Two levels is the shipped network: no modules of the third, so its checkpoints load as before.
    coarse = [k for k in net.state_dict() if k.startswith(("down2.", "up2."))]
    assert (len(coarse) == 0) == (levels == 2)
    with pytest.raises(ValueError, match="levels"):
        BevDetector(levels=4)


@pytest.mark.parametrize("bad, message", [(["--steps", "0"], "--steps"), (["--batch", "5", "--frames", "4"], "--batch"),
                                          (["--lr", "0"], "--lr"), (["--lr", "inf"], "--lr"),
                                          (["--export", "."], "--export")])
def test_train_detector_command_rejects_bad_options_before_any_work(tmp_path, capsys, bad, message):
    from flowkit.cli import main

    assert main(["train-detector", "--out", str(tmp_path / "w"), *bad]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_trackflow_gathers_the_learned_boxes_points_from_farther_out(tmp_path):
    # The learned detector's boxes hold part of each object, so TrackFlow's default box margin is
    # wider with it; any other detector keeps AV2's 0.2 m, and an explicit margin always wins.
    from flowkit.trackflow import TrackFlow
    from flowkit.trackflow.learned import LearnedDetector, shipped_detector
    from flowkit.trackflow.pipeline import LEARNED_BOX_MARGIN

    if not shipped_detector().exists():
        pytest.skip("models/detector.onnx is not in this checkout")
    learned = LearnedDetector(num_threads=1)
    assert TrackFlow(learned).box_margin == LEARNED_BOX_MARGIN > 0.2
    assert TrackFlow().box_margin == 0.2
    assert TrackFlow(lambda points: Boxes.empty()).box_margin == 0.2
    assert TrackFlow(learned, box_margin=0.3).box_margin == 0.3
    with pytest.raises(ValueError, match="box_margin"):
        TrackFlow(learned, box_margin=-1.0)
