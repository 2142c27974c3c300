"""ZeroFlow distillation: unlabelled sequences -> teacher pseudo-labels -> FastFlow3D student -> ONNX.

Stages (each resumes where it stopped; every long loop shows a tqdm bar):

1. gather    sequences into the sequence format under ``work/sequences``
             (sim train split, a user directory, or Argoverse 2 logs)
2. samples   the runtime's preprocessing (ego compensation, ground removal,
             crop) per labelled pair, cached under ``work/samples``
3. labels    teacher pseudo-labels through the store of
             :mod:`flowkit.train.pseudolabel` (``work/labels/<teacher>``),
             locally or on Ray
4. train     the student on the pseudo-labels (:mod:`flowkit.train.train_loop`),
             checkpoint ``work/checkpoints/<run>.pt``
5. export    ONNX with metadata and training summary, torch/onnxruntime parity checked
6. evaluate  the ONNX file on held-out sim TEST sequences and the real pair,
             next to its teacher, NSFP and the baselines (teacher outputs on
             the test data are cached in ``work/eval``)
7. card      ``<out>.md`` + ``<out>.json`` next to the model

Stage 2 runs after stage 3 for each sequence (it needs the labels); the list
above is the order of the data, not of the code.

Validation: on sim data the held-out validation sequences come from the sim
VAL split and are scored against its exact flow (a small labelled validation
set, as ZeroFlow uses AV2 val); it is only logged, never used to pick the
weights, so the shipped model is the last step's weights (or their moving
average with ``--ema``). For user data the last
sequence(s) are held out and scored against their pseudo-labels.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from flowkit.eval.evaluation import DEFAULT_REAL_PAIR, EvalReport
from flowkit.fileutil import atomic_write
from flowkit.train import data as D
from flowkit.train.train_loop import TrainConfig, load_checkpoint

# Teacher configs the pipeline uses by default. Spelled out in full (not left to
# the teachers' defaults) so that the pseudo-label store's config hash, and
# therefore every cached label, survives a change of those defaults.
TEACHER_CONFIGS = {
    # EulerFlow, then the runtime's gate, refinement and search on each pair (steps=True): better
    # than the bare field on sim TEST (docs/teachers.md, "The teacher table").
    # min_steps: a sequence shorter than 10 frames still gets the 600 optimizer steps of a 10-frame one.
    "eulerflow": dict(width=128, depth=8, window=3, cycle_weight=0.01, lr=1e-3, max_epochs=60,
                      patience=10, min_delta=1e-4, sample=2048, seed=0, steps=True, min_steps=600),
    # NSFP: the published optimizer settings with the iteration budget and loss sample size
    # that docs/teachers.md measured to converge on CPU.
    "nsfp": dict(width=128, depth=8, lr=8e-3, max_iters=450, patience=100, min_delta=5e-5, ema=0.9,
                 sample=4096, seed=0),
    # A flowkit ONNX model as the teacher (self-training); its file is named with
    # --teacher-config '{"path": "models/zeroflow_ensemble.onnx"}'.
    "model": dict(),
}
# --quick: a smaller field and budget, only to exercise every stage end to end.
QUICK_TEACHER_CONFIGS = {
    "eulerflow": dict(width=64, depth=4, window=3, cycle_weight=0.01, lr=2e-3, max_epochs=15,
                      patience=5, min_delta=1e-4, sample=1024, seed=0, steps=True),
    "nsfp": dict(width=64, depth=4, lr=8e-3, max_iters=150, patience=50, min_delta=5e-5, ema=0.9,
                 sample=2048, seed=0),
    "model": dict(),
}


@dataclass
class DistillConfig:
    out: Path = Path("models/zeroflow.onnx")
    work: Path = Path("runs/distill")
    data: Path | None = None          # user sequences; None: the sim train split
    sim_train: int = 8                # sequences of the sim train split
    sim_train_indices: tuple | None = None  # or: these positions of the train split
    sim_val: int = 2
    sim_test: int = 3
    frames: int = D.SIM_FRAMES        # frames per sim sequence
    sim_style: str = "boxes"          # sim world: "boxes" or "mesh" (flowkit.sim.meshes)
    workers: int | None = None        # processes rendering sim sequences and preprocessing pairs (None: one per core)
    train_fraction: float = 1.0       # use the first fraction of the train sequences (data scaling)
    teacher: str = "eulerflow"
    teacher_config: dict = field(default_factory=lambda: dict(TEACHER_CONFIGS["eulerflow"]))
    nsfp_config: dict = field(default_factory=lambda: dict(TEACHER_CONFIGS["nsfp"]))
    student: object = "cpu"           # a name in flowkit.train.student.CONFIGS or a FastFlow3DConfig
    # Finished training checkpoints of other runs (same student config) whose students join this
    # run's in one exported graph that outputs their mean flow; () exports this run's student alone.
    ensemble_with: tuple = ()
    # A finished training checkpoint (same student config) whose weights the student starts from:
    # fine-tuning on new data or labels. None: random weights.
    init: Path | None = None
    train: TrainConfig = field(default_factory=TrainConfig)
    backend: str = "local"            # pseudo-labelling: "local" or "ray"
    ray_address: str | None = None
    label_threads: int = 1
    real_pair: Path | None = DEFAULT_REAL_PAIR
    eval_teachers: bool = True        # run the teacher and NSFP on the test data (cached)
    eval_icp: bool = True
    nsfp_stride: int = 5              # NSFP on every k-th test pair (0: not at all)
    card: bool = True
    progress: bool = True
    command: str = ""

    @property
    def run_name(self) -> str:
        return Path(self.out).stem


def _student_config(cfg: DistillConfig):
    from flowkit.train.student import CONFIGS

    if isinstance(cfg.student, str):
        if cfg.student not in CONFIGS:
            raise ValueError(f"student must be one of {sorted(CONFIGS)} or a FastFlow3DConfig, got {cfg.student!r}")
        return CONFIGS[cfg.student]
    return cfg.student


def _log(msg: str) -> None:
    print(f"[distill {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


# -- stages 1-3 -------------------------------------------------------------------------------------
def gather(cfg: DistillConfig) -> tuple[dict, dict, dict]:
    """Stage 1: ``(train, val, test)`` as ``{name: sequence directory}``."""
    seq_dir = Path(cfg.work) / "sequences"
    render = {"frames": cfg.frames, "progress": cfg.progress, "workers": cfg.workers, "style": cfg.sim_style}
    if cfg.data is not None:
        found = D.gather_dir(cfg.data)
        names = sorted(found)
        n_val = max(1, len(names) // 10) if len(names) >= 2 else 0
        train = {n: found[n] for n in names[:len(names) - n_val]}
        val = {n: found[n] for n in names[len(names) - n_val:]}
    else:
        train = D.gather_sim("train", cfg.sim_train, seq_dir, indices=cfg.sim_train_indices, **render)
        val = D.gather_sim("val", cfg.sim_val, seq_dir, **render)
    if cfg.train_fraction < 1.0:
        keep = max(1, int(round(len(train) * cfg.train_fraction)))
        train = dict(list(train.items())[:keep])
    test = D.gather_sim("test", cfg.sim_test, seq_dir, **render) if cfg.sim_test else {}
    return train, val, test


def teacher_ground_config(cfg: DistillConfig):
    """The ground-removal config of the teacher's input, pinned in ``work/ground_config.json`` at first use.

    The store's label hash includes it; pinning keeps finished labels valid
    when the library's defaults change between two runs of one work directory.
    """
    from dataclasses import fields

    from flowkit.runtime.ground import GroundConfig

    path = Path(cfg.work) / "ground_config.json"
    if path.exists():
        stored = json.loads(path.read_text())
        # Added after the first work directories were labelled: those labels were made without it.
        stored.setdefault("pit_depth", 0.0)
        known = {f.name for f in fields(GroundConfig)}
        if set(stored) != known:
            raise ValueError(f"{path} was written by another flowkit version (fields {sorted(stored)}); "
                             f"use a new --work directory")
        return GroundConfig(**stored)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(asdict(GroundConfig()), indent=1))
    return GroundConfig()


def label(cfg: DistillConfig, sequences: dict, teacher: str, teacher_config: dict, out_dir) -> None:
    """Stage 3: pseudo-label ``sequences`` into the store (finished sequences are skipped)."""
    from flowkit.train.pseudolabel import pseudolabel

    if not sequences:
        return
    kwargs = dict(teacher=teacher, out_dir=out_dir, teacher_config=teacher_config, threads=cfg.label_threads,
                  progress=cfg.progress, ground_config=teacher_ground_config(cfg))
    if cfg.backend == "ray":
        pseudolabel(sequences, backend="ray", address=cfg.ray_address, **kwargs)
    else:
        pseudolabel(sequences, backend="local", **kwargs)


def _stored_key(label_dir: Path) -> str:
    return json.loads((label_dir / "_done.json").read_text())["key"]


def samples_for(cfg: DistillConfig, sequences: dict, label_root: Path | None, grid) -> list:
    """Stage 2 for each sequence: cached samples from frames + labels (pseudo, or exact when ``label_root`` is None).

    Sequences without a valid cache are preprocessed in ``cfg.workers`` processes, each writing its
    sequence's cache file; the samples are then read back in sequence order."""
    from tqdm.auto import tqdm

    cache = Path(cfg.work) / "samples"
    jobs = []
    for name, path in sequences.items():
        if label_root is None:
            key = D.sample_key(f"exact:{_hash(json.loads((Path(path) / 'manifest.json').read_text()))}", grid)
            file = cache / "exact" / f"{name}.npz"
        else:
            key = D.sample_key(_stored_key(Path(label_root) / name), grid)
            file = cache / Path(label_root).name / f"{name}.npz"
        jobs.append((name, path, label_root, grid, file, key))
    loaded = {job[0]: D.load_samples(job[4], job[5]) for job in jobs}
    todo = [job for job in jobs if loaded[job[0]] is None]
    with tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="preprocess pairs", disable=not cfg.progress) as bar:
        # Each job writes its sequence's cache file; the arrays are read back here, not sent between processes.
        D.run_jobs(_preprocess_sequence, todo, cfg.workers, bar)
    out = []
    for name, *_, file, key in jobs:
        samples = loaded[name] if loaded[name] is not None else D.load_samples(file, key)
        if samples is None:
            raise RuntimeError(f"preprocessing {name} wrote no readable samples to {file}")
        out += samples
    return out


def _preprocess_sequence(name, path, label_root, grid, file, key) -> None:
    """Preprocess one sequence into its cache ``file`` (module level so that worker processes can run it)."""
    from flowkit.data.io import read_sequence
    from flowkit.train.pseudolabel import read_labels

    frames = read_sequence(path)
    if label_root is None:
        labels = [{"flow": f.flow, "valid": np.isfinite(f.flow).all(axis=1)} for f in frames[:-1]]
    else:
        labels = read_labels(Path(label_root) / name)
    D.save_samples(file, D.samples_from_frames(frames, labels, grid, name), key)


# -- stages 4-5 ---------------------------------------------------------------------------------------
def train_student(cfg: DistillConfig, train_samples, val_samples, data_key: str, init=None):
    """Stage 4. ``init``: ``(FastFlow3D, info)`` of :func:`load_finished` to start from, or None."""
    from flowkit.train.train_loop import train

    student = _student_config(cfg)
    ckpt = Path(cfg.work) / "checkpoints" / f"{cfg.run_name}.pt"
    log_path = Path(cfg.work) / "checkpoints" / f"{cfg.run_name}.val.jsonl"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    if not ckpt.exists():
        log_path.unlink(missing_ok=True)  # a fresh run: lines left by an earlier run under this name are not its own

    def log(v):
        _log("validation " + ", ".join(f"{k}={v[k]:.4g}" if isinstance(v[k], float) else f"{k}={v[k]}" for k in v))
        with open(log_path, "a") as fh:
            fh.write(json.dumps({k: float(x) if isinstance(x, (np.floating, float)) else x for k, x in v.items()}) + "\n")

    # The checkpoint keeps every invocation that trained it (a run may be resumed or extended).
    invocation = f"{time.strftime('%Y-%m-%d %H:%M:%S')} | {cfg.command}"
    start = {} if init is None else {"init_weights": init[0].state_dict(), "init_key": init[1]["sha256"]}
    return train(train_samples, val_samples, student, cfg.train, ckpt, data_key=data_key,
                 progress=cfg.progress, log=log, invocation=invocation, **start)


def load_finished(path, student_cfg, flag: str) -> tuple:
    """The student of a finished training checkpoint and a summary of it: ``(FastFlow3D, info)``.

    A checkpoint of another student config than ``student_cfg`` is refused
    (``flag`` names the option in the error). A checkpoint trained with a
    moving average gives the average, as its own export would.
    """
    from flowkit.train.export_stream import student_from_checkpoint

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{flag}: no such checkpoint file: {path}")
    try:
        ck = load_checkpoint(path)
        student = student_from_checkpoint(ck, path)
    except ValueError as exc:
        raise ValueError(f"{flag}: {exc}") from None
    if student.cfg != student_cfg:
        raise ValueError(f"{flag}: {path} holds a {student.cfg.name!r} student "
                         f"({student.cfg.to_dict()}), not this run's {student_cfg.name!r} ({student_cfg.to_dict()})")
    state = ck.get("state") or {}  # exported-weights files carry no training state
    info = {"checkpoint": str(path), "sha256": _file_hash(path)[:16], "steps": state.get("step"),
            "weights": "moving average" if ck.get("ema") else "last step",
            "train_config": ck.get("train"), "invocations": state.get("invocations", [])}
    return student, info


def ensemble_members(checkpoints, student_cfg) -> tuple:
    """The students of ``checkpoints`` and a summary of each: ``([FastFlow3D], [info])``.

    Loaded before any work, so a member of another config than ``student_cfg`` is refused up front.
    """
    loaded = [load_finished(p, student_cfg, "--ensemble-with") for p in checkpoints]
    return [m for m, _ in loaded], [i for _, i in loaded]


def export_model(cfg: DistillConfig, model, summary: dict, test_seq: dict) -> dict:
    from flowkit.train.export_onnx import export

    verify = cfg.real_pair if cfg.real_pair is not None and Path(cfg.real_pair).exists() else None
    if verify is None and test_seq:
        from flowkit.data.io import read_sequence

        frames = read_sequence(next(iter(test_seq.values())))
        verify = (frames[0].points[:, :3], frames[1].points[:, :3])
    meta = export(model, cfg.out, name=cfg.run_name, training_summary=summary, verify_with=verify)
    os.chmod(cfg.out, 0o644)
    return meta


# -- stage 6 --------------------------------------------------------------------------------------------
class StoredFlow:
    """A method that answers with flows computed earlier (teacher labels), matched by the input cloud."""

    def __init__(self, name: str):
        self.__name__ = name
        self.flows = {}

    @staticmethod
    def _key(pc_t) -> str:
        xyz = np.ascontiguousarray(np.asarray(pc_t)[:, :3], dtype=np.float32)
        return hashlib.sha1(xyz.tobytes()).hexdigest()

    def add(self, pc_t, flow) -> None:
        self.flows[self._key(pc_t)] = flow

    def __call__(self, pc_t, pc_t1, *, ego_motion=None):
        try:
            return self.flows[self._key(pc_t)]
        except KeyError:
            raise KeyError(f"{self.__name__}: no stored flow for this cloud") from None


def teacher_method(name: str, config: dict):
    """A teacher as an evaluation method on one pair: ground removal, compensation, fit, AV2 flow."""
    from flowkit.data.frame import Frame
    from flowkit.runtime.geometry import invert_rigid
    from flowkit.train.pseudolabel import make_teacher
    from flowkit.train.teachers import label_frames

    teacher = make_teacher(name, {**config, "num_threads": 1})

    def method(pc_t, pc_t1, *, ego_motion=None):
        T = np.eye(4) if ego_motion is None else np.asarray(ego_motion, dtype=np.float64)
        frames = [Frame(points=pc_t, pose=np.eye(4), timestamp=0.0),
                  Frame(points=pc_t1, pose=invert_rigid(T), timestamp=0.1)]
        return label_frames(frames, teacher)[0]["flow"]

    method.__name__ = name
    return method


def stored_method(name: str, store: Path, seq_frames: dict) -> tuple:
    """``(name, StoredFlow, cache key)`` replaying the labels in ``store`` for the sequences ``seq_frames``."""
    from flowkit.train.pseudolabel import read_labels

    stored = StoredFlow(name)
    for seq, frames in seq_frames.items():
        labels = read_labels(store / seq)
        if len(labels) != len(frames) - 1:
            raise ValueError(f"{store / seq}: {len(labels)} labelled frames for a sequence of {len(frames)}")
        for frame, lab in zip(frames, labels):
            stored.add(frame.points, lab["flow"])
    return name, stored, _hash([_stored_key(store / n) for n in seq_frames])


def strided_pairs(seq_frames: dict, stride: int) -> dict:
    """``{"<seq>-<t:06d>": frames[t:t + 2]}`` for every ``stride``-th pair: how pair fits (NSFP) are stored."""
    return {f"{name}-{t:06d}": frames[t:t + 2] for name, frames in seq_frames.items()
            for t in range(0, len(frames) - 1, stride)}


def on_stride(pair, stride: int) -> bool:
    """Whether an evaluation pair (named ``<seq>/<t>``) is one of :func:`strided_pairs`."""
    return int(pair.name.rsplit("/", 1)[1]) % stride == 0


def stored_pair_method(name: str, store: Path, sub: dict):
    """A StoredFlow replaying the one-pair fits in ``store`` for the entries of :func:`strided_pairs`."""
    from flowkit.train.pseudolabel import read_labels

    stored = StoredFlow(name)
    for key, frames in sub.items():
        stored.add(frames[0].points, read_labels(store / key)[0]["flow"])
    return stored


def _cached_report(cfg: DistillConfig, tag: str, key: str, compute):
    """An EvalReport from ``work/eval/reports`` when its key matches, else computed and stored (JSON)."""
    path = Path(cfg.work) / "eval" / "reports" / f"{tag}.json"
    if path.exists():
        try:
            stored = json.loads(path.read_text())
            if stored["key"] == key:
                return EvalReport.from_json(stored["report"])
        except (ValueError, KeyError, TypeError):  # unreadable or from another version: recompute
            pass
    report = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    # atomic; runs sharing a work directory may race here harmlessly
    atomic_write(path, json.dumps({"key": key, "report": report.to_json()}).encode())
    return report


def _file_hash(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def evaluate_all(cfg: DistillConfig, test_seq: dict) -> dict:
    """Stage 6: ``{"sim_test": [EvalReport...], "real": [EvalReport...]}`` for the model and its comparisons."""
    import flowkit
    from flowkit.eval import baselines
    from flowkit.eval.evaluation import pairs_from_frames, pairs_from_real
    from flowkit.data.io import read_sequence
    from flowkit.train.pseudolabel import DONE

    student_key = _file_hash(cfg.out)
    # The student with the static gate alone (what it learned), and as predict runs it, with the
    # rigid refinement, so the card says what the refinement adds on the same pairs. The keys hold the
    # runtime settings, so a change of them is measured again.
    gate = asdict(flowkit.GateConfig())
    students = [(f"{cfg.run_name} (ONNX student)", flowkit.Estimator(cfg.out, num_threads=2, refine=False).predict,
                 _hash([student_key, "gate", gate])),
                (f"{cfg.run_name} (ONNX student + refine)", flowkit.Estimator(cfg.out, num_threads=2).predict,
                 _hash([student_key, "gate", gate, "refine", asdict(flowkit.RefineConfig())]))]
    results = {"sim_test": [], "sim_test_subset": [], "real": []}

    if test_seq:
        pairs, seq_frames = [], {}
        for name, path in test_seq.items():
            seq_frames[name] = read_sequence(path)
            pairs += list(pairs_from_frames(seq_frames[name], name=name))
        data_key = _hash(sorted(_hash(json.loads((Path(p) / "manifest.json").read_text())) for p in test_seq.values()))
        methods = list(students)
        if cfg.eval_teachers:
            # The teacher labels each whole test sequence (it is a sequence method) through the store.
            store = Path(cfg.work) / "eval" / cfg.teacher
            label(cfg, test_seq, cfg.teacher, cfg.teacher_config, store)
            methods.append(stored_method(f"{cfg.teacher} (teacher)", store, seq_frames))
            ref_store = Path(cfg.work) / "eval" / "eulerflow"
            if cfg.teacher == "model" and all((ref_store / n / DONE).exists() for n in test_seq):
                # Self-training: the model that labelled was itself distilled, so EulerFlow's outputs on
                # the same test data, where the work directory has them, stay the reference the student
                # is judged against. Nothing new is fitted for them.
                methods.append(stored_method("eulerflow (stored)", ref_store, seq_frames))
        methods += [("zero flow", baselines.zero_flow, "zero"), ("nearest neighbour", baselines.nearest_neighbor_flow, "nn")]
        if cfg.eval_icp:
            methods.append(("ICP", baselines.icp_flow, "icp"))
        results["sim_test"] = _eval_set(cfg, "sim", pairs, methods, data_key)

        if cfg.eval_teachers and cfg.teacher != "nsfp" and cfg.nsfp_stride > 0:
            # NSFP fits every pair from scratch (minutes per pair on a shared 2-core CPU), so it runs on
            # every ``nsfp_stride``-th pair only, and all methods are scored again on that subset.
            sub = strided_pairs(seq_frames, cfg.nsfp_stride)
            store = Path(cfg.work) / "eval" / "nsfp"
            label(cfg, sub, "nsfp", cfg.nsfp_config, store)
            nsfp = stored_pair_method("nsfp", store, sub)
            sub_pairs = [p for p in pairs if on_stride(p, cfg.nsfp_stride)]
            sub_methods = methods + [("nsfp", nsfp, _hash([_stored_key(store / n) for n in sub]))]
            results["sim_test_subset"] = _eval_set(cfg, f"simsub{cfg.nsfp_stride}", sub_pairs, sub_methods,
                                                   _hash([data_key, cfg.nsfp_stride]))

    if cfg.real_pair is not None and Path(cfg.real_pair).exists():
        real = list(pairs_from_real(cfg.real_pair))
        data_key = _file_hash(cfg.real_pair)
        methods = list(students)
        if cfg.eval_teachers:
            methods.append((f"{cfg.teacher} (teacher, 2 frames)", teacher_method(cfg.teacher, cfg.teacher_config),
                            _hash([cfg.teacher, cfg.teacher_config])))
            if cfg.teacher != "nsfp":
                methods.append(("nsfp", teacher_method("nsfp", cfg.nsfp_config), _hash(["nsfp", cfg.nsfp_config])))
        methods += [("zero flow", baselines.zero_flow, "zero"), ("nearest neighbour", baselines.nearest_neighbor_flow, "nn")]
        if cfg.eval_icp:
            methods.append(("ICP", baselines.icp_flow, "icp"))
        results["real"] = _eval_set(cfg, "real", real, methods, data_key)
    results["real_checks"] = _real_checks(cfg)
    return results


def _real_checks(cfg: DistillConfig) -> dict:
    """The label-free real-lidar check (:mod:`flowkit.eval.real_checks`) of the student, with and without
    the refinement, on the real raw pairs present, plus vehicle speeds on the labelled pair."""
    import flowkit
    from flowkit.eval import real_checks as rc
    from flowkit.eval.evaluation import pairs_from_real

    raw = [rc.with_ego_motion(p) for p in rc.raw_pairs()]
    labelled = list(pairs_from_real(cfg.real_pair)) if cfg.real_pair is not None and Path(cfg.real_pair).exists() else None
    if not raw and not labelled:
        return {}
    out = {}
    for name, kw in (("default predict", {}), ("refine=False", {"refine": False}), ("network alone", {"refine": False, "static_gate": False})):
        out[name] = rc.check_method(lambda ground_removed, kw=kw: flowkit.Estimator(
            cfg.out, num_threads=2, remove_ground=False if ground_removed else None, **kw).predict, raw, labelled)
    return out


def _eval_set(cfg: DistillConfig, tag: str, pairs, methods, data_key: str) -> list:
    from flowkit.eval.evaluation import evaluate

    out = []
    for mname, fn, key in methods:
        name = f"{tag}-" + hashlib.sha1(mname.encode()).hexdigest()[:8]
        out.append(_cached_report(cfg, name, _hash([key, data_key]),
                                  lambda fn=fn, mname=mname: evaluate(fn, pairs, name=mname, progress=cfg.progress)))
    return out


def latency(cfg: DistillConfig, runs: int = 7) -> dict:
    """Median ``predict`` time on the real pair (or a sim pair) with 2 threads, and the NN baseline's in the same run."""
    import flowkit
    from flowkit.eval import baselines

    if cfg.real_pair is not None and Path(cfg.real_pair).exists():
        with np.load(cfg.real_pair) as d:
            a, b, label_ = d["pc0"], d["pc1"], Path(cfg.real_pair).name
    else:
        from flowkit.sim import make_sequence, split_seeds

        fr = make_sequence(split_seeds("test", 1)[0], frames=2)  # a test-split scene, never a training one
        a, b, label_ = fr[0].points, fr[1].points, "sim test pair"
    est = flowkit.Estimator(cfg.out, num_threads=2)
    est.predict(a, b)  # warm-up: session allocations
    times, nn_times, stages = [], [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        det = est.predict_details(a, b)
        times.append(time.perf_counter() - t0)
        stages.append(det.timings_ms)
        t0 = time.perf_counter()
        baselines.nearest_neighbor_flow(a, b)
        nn_times.append(time.perf_counter() - t0)
    med = float(np.median(times) * 1e3)
    nn = float(np.median(nn_times) * 1e3)
    per_stage = {k: float(np.median([s[k] for s in stages])) for k in stages[0]}
    return {"data": label_, "points": int(len(a)), "threads": 2, "runs": runs, "median_ms": med,
            "nearest_neighbour_median_ms": nn, "ratio_vs_nearest_neighbour": med / nn,
            "median_ms_per_stage": per_stage,
            "machine": f"{platform.processor() or platform.machine()}, shared by other jobs while measured"}


# -- the whole pipeline --------------------------------------------------------------------------------
def run(cfg: DistillConfig) -> dict:
    """All stages; returns the summary that the model card is written from."""
    from flowkit.train.student import count_macs, count_parameters, to_tensors

    t_start = time.perf_counter()
    times = {}
    student_cfg = _student_config(cfg)
    grid = student_cfg.grid

    def lap(name, t0):
        times[name] = round(time.perf_counter() - t0, 1)
        _log(f"{name} done in {times[name]:.1f} s")

    others, members = ensemble_members(cfg.ensemble_with, student_cfg)
    init = None
    if cfg.init is not None:  # refused before any work
        if Path(cfg.init).resolve() == (Path(cfg.work) / "checkpoints" / f"{cfg.run_name}.pt").resolve():
            raise ValueError(f"--init {cfg.init} is this run's own checkpoint (it is rewritten as the run trains); "
                             "give this run another --out name")
        init = load_finished(cfg.init, student_cfg, "--init")
    t0 = time.perf_counter()
    train_seq, val_seq, test_seq = gather(cfg)
    overlap = set(train_seq) & (set(val_seq) | set(test_seq))
    if overlap:
        raise ValueError(f"sequences used for training and evaluation: {sorted(overlap)}")
    lap("gather", t0)

    t0 = time.perf_counter()
    label_root = Path(cfg.work) / "labels" / cfg.teacher
    label(cfg, train_seq, cfg.teacher, cfg.teacher_config, label_root)
    if cfg.data is not None:
        label(cfg, val_seq, cfg.teacher, cfg.teacher_config, label_root)
    lap("pseudo-label", t0)

    t0 = time.perf_counter()
    train_samples = samples_for(cfg, train_seq, label_root, grid)
    val_samples = samples_for(cfg, val_seq, label_root if cfg.data is not None else None, grid)
    lap("preprocess", t0)
    data_key = _hash([_stored_key(label_root / n) for n in train_seq])

    t0 = time.perf_counter()
    model, train_summary = train_student(cfg, train_samples, val_samples, data_key, init)
    lap("train", t0)
    if others:
        from flowkit.train.student import StudentEnsemble

        model = StudentEnsemble([model, *others])

    pair0 = D.to_inputs(val_samples[0] if val_samples else train_samples[0], grid)[0]
    data_summary = {
        "source": str(cfg.data) if cfg.data is not None else "flowkit.sim train split",
        "train_sequences": sorted(train_seq), "val_sequences": sorted(val_seq), "test_sequences": sorted(test_seq),
        "frames_per_sequence": cfg.frames if cfg.data is None else None,
        "train_pairs": len(train_samples), "val_pairs": len(val_samples),
        "train_points_per_pair_mean": float(np.mean([len(s.pc_t) for s in train_samples])),
        "train_fraction": cfg.train_fraction,
        "validation_target": "pseudo-labels" if cfg.data is not None else "exact sim flow (sim val split)",
    }
    summary = {
        "trained": True, "method": "ZeroFlow distillation (FastFlow3D student on teacher pseudo-labels)",
        "data": data_summary, "teacher": {"name": cfg.teacher, "config": cfg.teacher_config},
        "student": {"config": student_cfg.name, "parameters": count_parameters(model),
                    "macs_per_pair_on_val_pair": count_macs(model, to_tensors(pair0.arrays()))["total"]},
        "training": {k: v for k, v in train_summary.items() if k not in ("validation", "invocations")},
        "validation": train_summary["validation"][-1] if train_summary["validation"] else None,
        "command": cfg.command, "invocations": train_summary["invocations"], "code": _code_version(),
    }
    if init is not None:
        summary["init"] = init[1]
    if members:
        summary["ensemble"] = {"members": 1 + len(members), "others": members}
    t0 = time.perf_counter()
    summary = portable(summary, cfg.work)
    meta = export_model(cfg, model, summary, test_seq)
    lap("export", t0)

    t0 = time.perf_counter()
    results = evaluate_all(cfg, test_seq)
    lap("evaluate", t0)
    t0 = time.perf_counter()
    lat = latency(cfg)
    lap("latency", t0)
    times["total"] = round(time.perf_counter() - t_start, 1)
    summary.update({"export_check": meta.export_check, "latency": lat, "stage_seconds": times,
                    "validation_curve": train_summary["validation"]})
    if cfg.card:
        from flowkit.train.model_card import write_card

        write_card(cfg, summary, results)
    _log(f"model {cfg.out} ({Path(cfg.out).stat().st_size / 1e6:.2f} MB), total {times['total']:.0f} s")
    return {"summary": summary, "results": results}


def _code_version() -> dict:
    """flowkit version and the git commit of the code that ran (when it is a checkout or a snapshot)."""
    import subprocess

    import flowkit

    root = Path(flowkit.__file__).resolve().parents[1]
    commit = None
    if (root / "SNAPSHOT_COMMIT").exists():  # a copy of a commit (git archive) with this pipeline's files
        commit = (root / "SNAPSHOT_COMMIT").read_text().strip()
    else:
        try:
            commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                    timeout=10).stdout.strip() or None
        except (OSError, subprocess.SubprocessError):
            pass
    return {"flowkit_version": flowkit.__version__, "commit": commit}


def _jsonable(obj):
    """Plain JSON types (numpy scalars become floats/ints)."""
    return json.loads(json.dumps(obj, default=lambda x: x.item() if hasattr(x, "item") else str(x)))


def portable(obj, work) -> dict:
    """``obj`` (JSON-able) with this machine's folders taken out of every string, for the model's
    metadata and card: the work directory becomes ``WORK``, paths under the checkout become
    relative to it and paths beside it start with ``../``."""
    root = Path(__file__).resolve().parents[2]
    prefixes = [(str(Path(work).resolve()), "WORK"), (str(root) + "/", ""), (str(root.parent) + "/", "../")]
    text = json.dumps(_jsonable(obj))
    for old, new in prefixes:  # longest first: the work directory may sit inside the checkout
        text = text.replace(json.dumps(old)[1:-1], json.dumps(new)[1:-1])
    return json.loads(text)


# -- command line --------------------------------------------------------------------------------------
def build_parser():
    import argparse

    from flowkit.train.student import CONFIGS

    p = argparse.ArgumentParser(
        prog="distill_and_export.py",
        description="Train a FastFlow3D student on teacher pseudo-labels and export it to ONNX (ZeroFlow).")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--data", type=Path, help="directory of sequences (sequence format) or Argoverse 2 logs")
    src.add_argument("--sim", type=int, metavar="N", help="use N sequences of the sim train split (default 8)")
    src.add_argument("--sim-seeds", metavar="I,J,...", help="use these positions of the sim train split")
    p.add_argument("--sim-val", type=int, default=None, help="sim val sequences for validation (default 2)")
    p.add_argument("--sim-test", type=int, default=None, help="sim test sequences for evaluation (default 3)")
    p.add_argument("--frames", type=int, default=None, help=f"frames per sim sequence (default {D.SIM_FRAMES})")
    p.add_argument("--sim-style", choices=("boxes", "mesh"), default=None,
                   help="sim world for train, val and test: primitives or procedural meshes (default boxes)")
    p.add_argument("--train-fraction", type=float, default=1.0, help="use the first fraction of the train sequences")
    p.add_argument("--teacher", choices=sorted(TEACHER_CONFIGS), default="eulerflow")
    p.add_argument("--teacher-config", type=json.loads, default=None, help="JSON overrides of the teacher config")
    p.add_argument("--student", choices=sorted(CONFIGS), default="cpu",
                   help="student size (flowkit.train.student.CONFIGS; default cpu)")
    p.add_argument("--ensemble-with", type=Path, nargs="+", metavar="CHECKPOINT", default=None,
                   help="finished training checkpoints (same --student) whose students join this run's: the "
                        "exported graph outputs their mean flow (one U-Net per member)")
    p.add_argument("--init", type=Path, default=None, metavar="CHECKPOINT",
                   help="start the student from the weights of a finished training checkpoint (same --student; "
                        "WORK/checkpoints/NAME.pt of an earlier run) instead of random ones: fine-tuning on new "
                        "data or labels. The optimizer, the schedule and the step count start fresh")
    p.add_argument("--out", type=Path, default=None,
                   help="the ONNX model to write, its card beside it (default models/zeroflow.onnx; "
                        "with --quick, WORK/quick.onnx so that a smoke run leaves the shipped model alone)")
    p.add_argument("--work", type=Path, default=Path("runs/distill"), help="labels, samples, checkpoints (not the repo)")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--minutes", type=float, default=None,
                   help="training time budget: the step count is cut to what fits at the measured speed "
                        "(re-estimated every 10 steps)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--no-speed-weighting", action="store_true")
    p.add_argument("--static-threshold", type=float, metavar="MPS",
                   help="set pseudo-label vectors slower than MPS m/s to zero before the loss (default 0: off)")
    p.add_argument("--ema", type=float, metavar="DECAY",
                   help="keep a moving average of the weights with this decay per step and validate and export it; "
                        "1/(1-DECAY) should be well below the step count, e.g. 0.999 for several thousand steps "
                        "(default: off, the last step's weights)")
    aug = p.add_mutually_exclusive_group()
    aug.add_argument("--augment", action="store_true",
                     help="random rotation about z (+-180 deg, see --max-yaw) and a mirror of y with p=0.5")
    aug.add_argument("--no-augment", action="store_true", help="no rotation / mirror augmentation (the default)")
    p.add_argument("--max-yaw", type=float, metavar="DEG",
                   help="rotation range of the augmentation, +-DEG degrees (implies --augment)")
    p.add_argument("--threads", type=int, default=2, help="torch threads for training")
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="pseudo-labelling backend")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="processes rendering sim sequences and preprocessing pairs (default: one per CPU core)")
    p.add_argument("--ray-address", default=None)
    p.add_argument("--real-pair", type=Path, default=DEFAULT_REAL_PAIR)
    p.add_argument("--no-eval-teachers", action="store_true", help="skip the teacher/NSFP rows of the evaluation")
    p.add_argument("--no-icp", action="store_true")
    p.add_argument("--nsfp-stride", type=int, default=5, help="run NSFP on every k-th sim test pair (0: never)")
    p.add_argument("--no-card", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--quick", action="store_true", help="tiny data, small teacher, few steps (smoke test, <10 min)")
    return p


def config_from_args(args, argv=None) -> DistillConfig:
    train = TrainConfig(num_threads=args.threads)
    out = args.out
    if out is None:
        out = Path(args.work) / "quick.onnx" if args.quick else Path("models/zeroflow.onnx")
    cfg = DistillConfig(out=out, work=args.work, data=args.data, teacher=args.teacher,
                        teacher_config=dict(TEACHER_CONFIGS[args.teacher]), student=args.student,
                        backend=args.backend, ray_address=args.ray_address, real_pair=args.real_pair,
                        eval_teachers=not args.no_eval_teachers, eval_icp=not args.no_icp, nsfp_stride=args.nsfp_stride, card=not args.no_card,
                        progress=not args.no_progress, train_fraction=args.train_fraction,
                        command=" ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv)))
    if args.quick:
        cfg = replace(cfg, sim_train=2, sim_val=1, sim_test=1, frames=4,
                      teacher_config=dict(QUICK_TEACHER_CONFIGS[args.teacher]),
                      nsfp_config=dict(QUICK_TEACHER_CONFIGS["nsfp"]), eval_icp=False)
        train = replace(train, steps=40, warmup=5, val_every=20, checkpoint_every=20)
    if args.sim is not None:
        cfg.sim_train = args.sim
    if args.sim_seeds:
        try:
            cfg.sim_train_indices = tuple(sorted({int(x) for x in args.sim_seeds.split(",")}))
        except ValueError:
            raise ValueError(f"--sim-seeds must be comma-separated integers, got {args.sim_seeds!r}") from None
        if min(cfg.sim_train_indices) < 0:
            raise ValueError(f"--sim-seeds must be >= 0, got {args.sim_seeds!r}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    for name, value in (("sim_val", args.sim_val), ("sim_test", args.sim_test), ("frames", args.frames),
                        ("workers", args.workers), ("sim_style", args.sim_style)):
        if value is not None:
            setattr(cfg, name, value)
    if args.teacher_config is not None:
        cfg.teacher_config.update(_teacher_overrides(args.teacher, args.teacher_config))
    elif args.teacher == "model":
        raise ValueError("--teacher model needs the model file: --teacher-config '{\"path\": \"M.onnx\"}'")
    overrides = {k: v for k, v in (("steps", args.steps), ("batch_size", args.batch_size), ("lr", args.lr),
                                              ("max_minutes", args.minutes)) if v is not None}
    if args.no_speed_weighting:
        overrides["speed_weighting"] = False
    if args.static_threshold is not None:
        if not args.static_threshold >= 0:
            raise ValueError(f"--static-threshold must be >= 0 m/s, got {args.static_threshold}")
        overrides["static_threshold_mps"] = args.static_threshold
    if args.ema is not None:
        if not 0 < args.ema < 1:
            raise ValueError(f"--ema must be in (0, 1), got {args.ema}")
        overrides["ema_decay"] = args.ema
    if args.max_yaw is not None:
        if args.no_augment:
            raise ValueError("--max-yaw sets the augmentation's rotation range; it cannot go with --no-augment")
        if not 0 <= args.max_yaw <= 180:
            raise ValueError(f"--max-yaw must be in [0, 180] degrees, got {args.max_yaw}")
    if args.augment or args.max_yaw is not None:
        overrides.update(max_yaw_deg=180.0 if args.max_yaw is None else args.max_yaw, flip_prob=0.5)
    elif args.no_augment:
        overrides.update(max_yaw_deg=0.0, flip_prob=0.0)
    # Checked before any data is gathered: a zero or negative value here would
    # either fail deep inside training or (--minutes) silently train nothing useful.
    for flag, key in (("--steps", "steps"), ("--batch-size", "batch_size"), ("--lr", "lr"), ("--minutes", "max_minutes")):
        if key in overrides and not overrides[key] > 0:
            raise ValueError(f"{flag} must be > 0, got {overrides[key]}")
    cfg.train = replace(train, **overrides)
    cfg.init = args.init
    if args.ensemble_with:
        missing = [str(p) for p in args.ensemble_with if not Path(p).is_file()]
        if missing:
            raise ValueError(f"--ensemble-with: no such checkpoint file(s): {missing}")
        cfg.ensemble_with = tuple(Path(p) for p in args.ensemble_with)
    if cfg.frames < 2:
        raise ValueError(f"--frames must be >= 2, got {cfg.frames}")
    if not 0 < cfg.train_fraction <= 1:
        raise ValueError(f"--train-fraction must be in (0, 1], got {cfg.train_fraction}")
    return cfg


def _teacher_overrides(teacher: str, overrides) -> dict:
    """``--teacher-config`` as given, after checking it names only fields of the teacher's config with valid values."""
    from dataclasses import fields

    from flowkit.train.teachers import EulerFlowConfig, ModelTeacherConfig, NSFPConfig

    config_class = {"eulerflow": EulerFlowConfig, "nsfp": NSFPConfig, "model": ModelTeacherConfig}[teacher]
    if not isinstance(overrides, dict):
        raise ValueError(f"--teacher-config must be a JSON object, got {type(overrides).__name__} {overrides!r}")
    known = {f.name for f in fields(config_class)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"--teacher-config: unknown field(s) {unknown} for teacher {teacher!r}; "
                         f"known: {sorted(known)}")
    try:
        config_class(**{**TEACHER_CONFIGS[teacher], **overrides})  # raises ValueError naming a bad value
    except ValueError as exc:
        raise ValueError(f"--teacher-config: {exc}") from None
    return overrides


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args, ["python", "export/distill_and_export.py", *argv])
        if args.quick and args.out is None:
            _log(f"--quick without --out: writing the model and its card to {cfg.out}")
        run(cfg)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"distill_and_export.py: error: {exc}", file=sys.stderr)
        return 2
    return 0
