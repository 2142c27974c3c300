"""``flowkit.Estimator``: scene flow from two point clouds with one ONNX file, on CPU.

Flow convention (Argoverse 2 labels): ``pc_t + flow`` is where each point of
``pc_t`` is at time t+1, in ``pc_t1``'s coordinates. With a known ego motion
``T`` (4x4, frame t+1 <- frame t) the flow is ``(T p - p) + object_motion``.

What ``predict`` does, in order (every stage is a plain function in
:mod:`flowkit.runtime.preprocess`):

1. validate both clouds ((N, 3) or (N, >3), float16/32/64 or integer; extra
   columns such as intensity are ignored) and ``ego_motion``;
2. with ``ego_motion``, move ``pc_t`` into ``pc_t1``'s frame (the ego part of the
   flow is ``T p - p``, computed in float64 from the input as given); without
   it both clouds must already be in ``pc_t1``'s sensor frame (the grid is
   centred on that sensor; clouds in a map frame fall outside it, which gives a
   UserWarning and zero flow);
3. remove ground from both clouds (:func:`flowkit.runtime.ground.ground_mask`, on the
   points inside the grid's x, y footprint) when the model metadata says the
   model was trained without ground;
4. crop to the model's grid and voxelize (vectorized numpy; with two threads, both clouds at once);
5. run the network on the kept points (with two threads, the next steps' nearest-neighbour tree
   over ``pc_t1`` is built meanwhile);
6. zero the motion of every cluster of movers that the next cloud does not
   support (``static_gate``, on by default: :mod:`flowkit.runtime.gate`; needs pykdtree);
7. fit each cluster of moving points rigidly onto ``pc_t1`` by ICP, and search
   the small clusters the network left static or slow for motion (``refine``, on by
   default: :mod:`flowkit.runtime.refine`; needs pykdtree);
8. assemble one row per input row: kept points get ``ego + network``; ground and
   out-of-range points get the ego part only (zero object motion); rows with
   NaN or inf in x, y or z are ignored by the network and come back as NaN rows
   (so are float64 values beyond float32's range, which become inf, and rows whose
   flow would overflow float32).

``predict`` is safe to call from several threads at once: the onnxruntime
session is shared (onnxruntime allows concurrent ``run`` calls) and nothing
else is mutated.
"""
from __future__ import annotations

import importlib
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flowkit.runtime import model_meta
from flowkit.runtime import preprocess as pp
from flowkit.runtime.gate import gate_config
from flowkit.runtime.geometry import as_points, as_rigid, describe, finite_rows, xyz32
from flowkit.runtime.refine import refine_config
from flowkit.runtime.session import check_graph, check_threads, open_session
from flowkit.runtime.steps import after_network, network_beside_tree
from flowkit.runtime.threads import two_threads


@dataclass
class Prediction:
    """Everything ``predict_details`` knows about one pair. Arrays have one row per row of ``pc_t``.

    - ``flow`` (N, 3) float32: ``ego_flow + object_flow``, what ``predict`` returns
    - ``ego_flow`` (N, 3) float32: ``T p - p`` (zeros when ``ego_motion`` is None)
    - ``object_flow`` (N, 3) float32: network output; 0 for ground and out-of-range rows
    - ``valid`` (N,) bool: x, y, z and the flow finite in float32 (invalid rows are NaN in all three flows)
    - ``ground`` (N,) bool: removed as ground (all False when the model keeps ground)
    - ``in_range`` (N,) bool: inside the model's grid after ego compensation
    - ``predicted`` (N,) bool: rows the network saw (valid, in range, not ground)
    - ``ego_motion`` (4, 4) float64 or None: the transform used (estimated or given)
    - ``timings_ms``: milliseconds per stage (validate, compensate, ground, voxelize, network,
      assemble, total; plus ego_estimate with ``ego_motion="estimate"``, gate with ``static_gate`` and
      refine with ``refine``). The steps' nearest-neighbour tree counts in the first step after the
      network on one thread; on two it is built while the network runs, and network includes any
      wait for it
    - ``refined_clusters``: clusters whose rigid fit replaced the network's motion (0 without ``refine``)
    - ``gated_clusters``: clusters whose motion the static gate set to zero (0 without ``static_gate``)
    - ``ego_info``: the :class:`flowkit.runtime.egomotion.EgoMotionInfo` of ``ego_motion="estimate"`` (else None);
      when its ``degenerate`` is set, ``predict`` has also warned with ``DegenerateEgoMotionWarning``
    """

    flow: np.ndarray
    ego_flow: np.ndarray
    object_flow: np.ndarray
    valid: np.ndarray
    ground: np.ndarray
    in_range: np.ndarray
    predicted: np.ndarray
    ego_motion: np.ndarray | None
    timings_ms: dict = field(default_factory=dict)
    refined_clusters: int = 0
    gated_clusters: int = 0
    ego_info: object = None


class Estimator:
    """A FastFlow3D scene-flow model from a flowkit ONNX file: ``predict(pc_t, pc_t1)``.

    Parameters
    ----------
    path : str or Path, optional
        The ONNX file. None (the default) is ``$FLOWKIT_MODEL`` when set, else the shipped model
        (:func:`flowkit.runtime.paths.default_model`).
    num_threads : int, optional
        onnxruntime intra-op threads, 1 to 1024; None is one per physical core. Unless it is 1
        (or this process may use one CPU only), ``predict`` also overlaps some of its own work on two
        threads (:mod:`flowkit.runtime.threads`).
    remove_ground : bool, optional
        None follows the model's metadata; True or False overrides it.
    allow_spinning : bool
        Let idle onnxruntime workers busy-wait between runs. Off by default: the numpy steps
        between network runs need those cores (:mod:`flowkit.runtime.session`).
    refine : bool or RefineConfig
        After the network, fit each cluster of moving points rigidly onto ``pc_t1``, and search
        the small clusters it left static or slow (pedestrians) for motion. On by default: the network
        alone under-predicts real vehicles' speed. ``refine=False, static_gate=False`` is the
        network alone, the fastest and least accurate setting.
    static_gate : bool or GateConfig
        Set to zero the motion of every cluster of movers whose predicted motion does not bring it
        closer to ``pc_t1`` than no motion does. On by default: it removes the motion a network
        trained in simulation predicts on real static structure.

    Attributes
    ----------
    meta : ModelMeta
        What the file says about itself (grid, preprocessing, training summary).
    grid : Grid
        The pillar grid the network was built for.

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    ValueError
        The file is not a flowkit ONNX model, its metadata is malformed, or its graph does not
        run on the grid its metadata describes.
    """

    def __init__(self, path=None, *, num_threads: int | None = None, remove_ground: bool | None = None,
                 allow_spinning: bool = False, refine=True, static_gate=True):
        if path is None:
            from flowkit.runtime.paths import default_model

            path = default_model()
        if not isinstance(path, (str, Path)) and not hasattr(path, "__fspath__"):
            raise TypeError(f"path must be a path to a flowkit ONNX file, got {type(path).__name__}")
        if remove_ground is not None and not isinstance(remove_ground, (bool, np.bool_)):
            raise TypeError(f"remove_ground must be None, True or False, got {remove_ground!r}")
        self.refine = refine_config(refine)
        self.gate = gate_config(static_gate)
        self.path = Path(path)
        self.session = open_session(self.path, num_threads=check_threads(num_threads), allow_spinning=allow_spinning)
        self.meta = model_meta.from_session(self.session, str(self.path))
        self.grid = self.meta.grid
        if not self.meta.ego_compensated:
            # predict always moves pc_t into pc_t1's frame before the network; a model trained on
            # uncompensated pairs would silently get input unlike its training data.
            raise ValueError(
                f"{self.path}: the model expects clouds that are not ego-compensated "
                "(metadata preprocessing.ego_compensated is false); the runtime only supports "
                "ego_compensated models"
            )
        self.remove_ground = self.meta.ground_removed if remove_ground is None else bool(remove_ground)
        self.num_threads = num_threads
        self._parallel = two_threads(num_threads)  # overlap work on two cores (flowkit.runtime.threads)
        check_graph(lambda xyz: self.session.run(None, pp.prepare_pair(xyz, xyz, self.grid, remove_ground=False)
                                                 .arrays())[0], self.grid, self.path)

    @property
    def name(self) -> str:
        return self.meta.name

    def stream(self):
        """A :class:`flowkit.runtime.stream.FlowStream` for this model: ``push(pc)`` returns the previous
        frame's flow and encodes every frame once. Needs the streaming pair next to the model
        file (``flowkit export-stream MODEL.onnx`` writes it)."""
        from flowkit.runtime.stream import FlowStream

        return FlowStream(self.path, num_threads=self.num_threads, remove_ground=self.remove_ground,
                          refine=self.refine or False, static_gate=self.gate or False)

    def __repr__(self) -> str:
        g = self.grid
        return (f"Estimator({str(self.path)!r}, model={self.name!r}, grid={g.nx}x{g.ny} pillars of "
                f"{g.pillar_size[0]} m, remove_ground={self.remove_ground})")

    def predict(self, pc_t, pc_t1, *, ego_motion=None) -> np.ndarray:
        """(len(pc_t), 3) float32 flow; see the module docstring for the convention."""
        return self.predict_details(pc_t, pc_t1, ego_motion=ego_motion).flow

    def predict_details(self, pc_t, pc_t1, *, ego_motion=None) -> Prediction:
        """Like :meth:`predict`, plus masks, the ego and object parts and timings per stage.

        ``ego_motion``: None (clouds share one frame), a 4x4 rigid transform
        (frame t+1 <- frame t), or ``"estimate"`` to estimate it with
        :func:`flowkit.runtime.egomotion.estimate`.
        """
        t_start = time.perf_counter()
        timings = {}
        pts_t = as_points(pc_t, "pc_t")
        pts_t1 = as_points(pc_t1, "pc_t1")
        xyz_t, xyz_t1 = xyz32(pts_t), xyz32(pts_t1)
        n = len(xyz_t)
        if n and len(xyz_t1) == 0:
            raise ValueError(f"pc_t1 is empty ({describe(pts_t1)}): flow needs points at t+1")
        valid = finite_rows(xyz_t)
        if isinstance(ego_motion, str) and ego_motion == "estimate":
            timings["validate"] = 1e3 * (time.perf_counter() - t_start)
            t0 = time.perf_counter()
            # Nothing to compensate in an empty pc_t; estimating would only fail on it.
            T, ego_info = self._ego_motion(ego_motion, xyz_t, xyz_t1) if n else (None, None)
            timings["ego_estimate"] = 1e3 * (time.perf_counter() - t0)
        else:
            T, ego_info = self._ego_motion(ego_motion, xyz_t, xyz_t1)
            timings["validate"] = 1e3 * (time.perf_counter() - t_start)

        pair = self._prepare(pts_t, xyz_t, xyz_t1, T, timings)
        if T is None and not pair.in_range_t.any() and valid.any():
            warnings.warn(
                f"none of the {int(valid.sum())} finite points of pc_t is inside the model's grid "
                f"(x {self.grid.x_range}, y {self.grid.y_range}, z {self.grid.z_range} m): the flow is all zeros. "
                "Without ego_motion both clouds must be in pc_t1's sensor frame, not a map frame; "
                "pass ego_motion to compensate raw sensor frames",
                UserWarning, stacklevel=3,
            )
        object_flow = np.zeros_like(xyz_t)

        # The steps after the network test against and register onto what the network saw of pc_t1
        # (they drop non-finite rows themselves).
        steps = bool(pair.t.num_points) and (self.gate is not None or self.refine is not None)
        seen_t1 = xyz_t1[~pair.ground_t1] if steps else None
        tree = None
        t0 = time.perf_counter()
        if pair.t.num_points:
            out, tree = network_beside_tree(lambda: self.session.run(None, pair.arrays())[0], seen_t1, self._parallel)
            # Row scatter through a 12-byte void view: one 1-D copy instead of a strided 2-D one (~2x faster).
            object_flow.view("V12").reshape(-1)[pair.t.point_index] = out.view("V12").reshape(-1)
        timings["network"] = 1e3 * (time.perf_counter() - t0)

        predicted = np.zeros(n, bool)
        predicted[pair.t.point_index] = True
        refined = gated = 0
        if steps:
            object_flow, gated, refined = after_network(pair.xyz_t, seen_t1, object_flow, predicted,
                                                        self.gate, self.refine, timings, tree=tree)

        t0 = time.perf_counter()
        if T is not None:
            ego_flow = pair.ego_flow_t
            flow = ego_flow + object_flow
        else:
            ego_flow = np.zeros_like(xyz_t)
            flow = object_flow.copy()
        # A finite row far out (near float32's limit) can overflow in the ego part: it is invalid too.
        valid &= finite_rows(flow)
        if not valid.all():
            bad = ~valid
            flow[bad] = np.nan
            ego_flow[bad] = np.nan
            object_flow[bad] = np.nan
        timings["assemble"] = 1e3 * (time.perf_counter() - t0)
        timings["total"] = 1e3 * (time.perf_counter() - t_start)
        return Prediction(flow, ego_flow, object_flow, valid, pair.ground_t, pair.in_range_t, predicted, T, timings,
                          refined, gated, ego_info)

    def network_inputs(self, pc_t, pc_t1, *, ego_motion=None) -> pp.PairInputs:
        """The pair as :meth:`predict` prepares it for the network: validated, moved into ``pc_t1``'s
        frame, ground removed as the model says, cropped and voxelized. ``.arrays()`` are the network's
        inputs by name (for timing the graph alone, or running it in another runtime)."""
        pts_t, pts_t1 = as_points(pc_t, "pc_t"), as_points(pc_t1, "pc_t1")
        xyz_t, xyz_t1 = xyz32(pts_t), xyz32(pts_t1)
        T, _ = self._ego_motion(ego_motion, xyz_t, xyz_t1)
        return self._prepare(pts_t, xyz_t, xyz_t1, T, None)

    def _prepare(self, pts_t, xyz_t, xyz_t1, T, timings):
        # The original pc_t (not its float32 copy) with an ego motion: the ego flow is computed in
        # float64 from it.
        return pp.prepare_pair(pts_t if T is not None else xyz_t, xyz_t1, self.grid, ego_motion=T,
                               remove_ground=self.remove_ground, timings=timings, parallel=self._parallel)

    @staticmethod
    def _ego_motion(ego_motion, xyz_t, xyz_t1):
        if ego_motion is None:
            return None, None
        if isinstance(ego_motion, str):
            if ego_motion != "estimate":
                raise ValueError(f"ego_motion must be None, a 4x4 rigid transform or 'estimate', got {ego_motion!r}")
            try:
                egomotion = importlib.import_module("flowkit.runtime.egomotion")
            except ModuleNotFoundError as exc:
                if exc.name != "flowkit.runtime.egomotion":
                    raise
                raise RuntimeError(
                    "ego_motion='estimate' needs flowkit.runtime.egomotion, which this installation lacks; "
                    "pass a 4x4 ego_motion or None"
                ) from None
            T, info = egomotion.estimate(xyz_t, xyz_t1, return_info=True)
            if info.degenerate:
                # Identity along the unobserved direction is a guess, not a measurement: say so.
                warnings.warn(
                    f"ego_motion='estimate': the clouds do not constrain every direction of the motion "
                    f"(weakest direction {100 * info.weakest_share:.2f} % of the constraint; a plane, a line or a "
                    "corridor); the estimate along it is unreliable. Pass a measured ego_motion",
                    egomotion.DegenerateEgoMotionWarning, stacklevel=3)
            return as_rigid(T, "estimated ego_motion"), info
        return as_rigid(ego_motion, "ego_motion"), None
