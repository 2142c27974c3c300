"""The metadata that makes a flowkit ONNX file self-describing.

An exported model carries one JSON document in its ONNX ``metadata_props``
under the key ``flowkit``. The runtime needs nothing but the file: the grid,
the feature layout, the network input names and the preprocessing the model
expects are all read from here.

Schema (format version 1)::

    {
      "format": "flowkit-sceneflow", "format_version": 1, "flowkit_version": "0.1.0",
      "model": {"architecture": "FastFlow3D", "name": "...", "config": {...}},
                 (+ "members": k for the mean of k students of that config in one graph)
      "grid": {"x_range": [lo, hi], "y_range": [...], "z_range": [...], "pillar_size": [sx, sy]},
      "features": {"layout": ["x", "y", "z", ...], "uses_intensity": false},
      "inputs": ["points_t", ...], "outputs": ["flow"],
      "preprocessing": {"ego_compensated": true, "ground_removed": true, "ground_method": "..."},
      "training": {...free-form summary...},
      "export_check": {"max_abs_diff_m": ..., "data": "...", "num_points": ...}   (optional)
    }
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from flowkit.runtime.preprocess import FEATURE_LAYOUT, INPUT_NAMES, Grid

METADATA_KEY = "flowkit"
FORMAT = "flowkit-sceneflow"
FORMAT_VERSION = 1
OUTPUT_NAMES = ("flow",)
GROUND_METHOD = "flowkit.runtime.ground.ground_mask"

_REQUIRED = ("format", "format_version", "model", "grid", "features", "inputs", "outputs", "preprocessing", "training")
# Top-level entries ModelMeta reads into fields; anything else a file carries is kept in ``extra``.
_KNOWN = (*_REQUIRED, "flowkit_version", "export_check", "quantization")


@dataclass(frozen=True)
class ModelMeta:
    """What a flowkit ONNX file says about itself (the JSON document above, typed).

    Parameters
    ----------
    name : str
        The model's name.
    config : dict
        The network's settings (``FastFlow3DConfig.to_dict()``): the training side rebuilds the
        network from it.
    grid : Grid
        The pillar grid the network was built for.
    members : int
        1, or the number of students whose mean the graph computes.
    ego_compensated, ground_removed : bool
        The preprocessing the network expects: ``pc_t`` moved into ``pc_t1``'s frame, and the
        ground taken out (by ``ground_method``).
    training : dict
        A free-form summary of how the weights were made.
    export_check, quantization : dict or None
        The exporter's check against PyTorch, and the quantizer's settings, when there are any.
    """

    name: str
    config: dict
    grid: Grid
    members: int = 1
    ego_compensated: bool = True
    ground_removed: bool = True
    ground_method: str | None = GROUND_METHOD
    training: dict = field(default_factory=lambda: {"trained": False, "note": "untrained (random weights)"})
    export_check: dict | None = None
    quantization: dict | None = None
    flowkit_version: str = ""
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, meta, source: str = "model") -> "ModelMeta":
        """Check a metadata document (see :func:`validate`) and read it."""
        validate(meta, source)
        model, pre = meta["model"], meta["preprocessing"]
        return cls(name=model["name"], config=dict(model.get("config", {})), grid=Grid.from_dict(meta["grid"]),
                   members=int(model.get("members", 1)), ego_compensated=pre["ego_compensated"],
                   ground_removed=pre["ground_removed"], ground_method=pre.get("ground_method"),
                   training=dict(meta["training"]), export_check=meta.get("export_check"),
                   quantization=meta.get("quantization"), flowkit_version=str(meta.get("flowkit_version", "")),
                   extra={k: v for k, v in meta.items() if k not in _KNOWN})

    def to_dict(self) -> dict:
        """The JSON document written into the ONNX file."""
        model = {"architecture": "FastFlow3D", "name": self.name, "config": dict(self.config)}
        if self.members != 1:
            model["members"] = int(self.members)
        out = {
            **self.extra,
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "flowkit_version": self.flowkit_version,
            "model": model,
            "grid": self.grid.to_dict(),
            "features": {"layout": list(FEATURE_LAYOUT), "uses_intensity": False},
            "inputs": list(INPUT_NAMES),
            "outputs": list(OUTPUT_NAMES),
            "preprocessing": {"ego_compensated": bool(self.ego_compensated), "ground_removed": bool(self.ground_removed),
                              "ground_method": self.ground_method},
            "training": dict(self.training),
        }
        if self.export_check is not None:
            out["export_check"] = dict(self.export_check)
        if self.quantization is not None:
            out["quantization"] = dict(self.quantization)
        return out

    def replace(self, **changes) -> "ModelMeta":
        """A copy with ``changes`` (field names) applied."""
        return dataclasses.replace(self, **changes)


def build(*, name: str, config: dict, grid: Grid, training: dict | None = None,
          ego_compensated: bool = True, ground_removed: bool = True, members: int = 1) -> ModelMeta:
    """Metadata for a FastFlow3D export (``config``: ``FastFlow3DConfig.to_dict()``).

    ``members`` > 1: the graph is the mean of that many students of ``config``
    (``flowkit.train.student.StudentEnsemble``).
    """
    import flowkit

    meta = ModelMeta(name=name, config=dict(config), grid=grid, members=int(members),
                     ego_compensated=bool(ego_compensated), ground_removed=bool(ground_removed),
                     ground_method=GROUND_METHOD if ground_removed else None,
                     flowkit_version=flowkit.__version__,
                     **({"training": dict(training)} if training else {}))
    # Through JSON and back: what build returns equals what read returns from the written file.
    return loads(dumps(meta))


def validate(meta, source: str = "model") -> dict:
    """Check a metadata dict; raise ValueError naming what is wrong. Returns it unchanged.

    Every entry is type-checked before it is used, so a hand-edited or foreign
    document gives a ValueError, never an AttributeError/TypeError/KeyError.
    """
    if not isinstance(meta, dict):
        raise ValueError(f"{source}: flowkit metadata must be a JSON object, got {type(meta).__name__}")
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise ValueError(f"{source}: flowkit metadata lacks {missing}")
    if meta["format"] != FORMAT:
        raise ValueError(f"{source}: metadata format is {meta['format']!r}, expected {FORMAT!r}")
    if meta["format_version"] != FORMAT_VERSION:
        raise ValueError(
            f"{source}: metadata format_version {meta['format_version']} is not supported "
            f"by this flowkit (supports {FORMAT_VERSION}); upgrade flowkit or re-export the model"
        )
    for key in ("model", "grid", "features", "preprocessing", "training"):
        _need(meta[key], dict, source, key)
    model = meta["model"]
    if model.get("architecture") != "FastFlow3D":
        raise ValueError(f"{source}: model.architecture is {model.get('architecture')!r}, expected 'FastFlow3D'")
    if not isinstance(model.get("name"), str):
        raise ValueError(f"{source}: model.name must be a string, got {model.get('name')!r}")
    _need(model.get("config", {}), dict, source, "model.config")
    members = model.get("members", 1)
    if not isinstance(members, int) or isinstance(members, bool) or members < 1:
        raise ValueError(f"{source}: model.members must be a whole number >= 1, got {members!r}")
    try:
        Grid.from_dict(meta["grid"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{source}: invalid grid in metadata: {exc!r}") from None
    layout = meta["features"].get("layout")
    if not isinstance(layout, list) or layout != list(FEATURE_LAYOUT):
        raise ValueError(f"{source}: features.layout {layout!r} is not the one this flowkit builds")
    _need(meta["inputs"], list, source, "inputs")
    _need(meta["outputs"], list, source, "outputs")
    if meta["inputs"] != list(INPUT_NAMES) or meta["outputs"] != list(OUTPUT_NAMES):
        raise ValueError(f"{source}: network inputs/outputs {meta['inputs']} -> {meta['outputs']} are not supported")
    pre = meta["preprocessing"]
    for key in ("ego_compensated", "ground_removed"):
        if not isinstance(pre.get(key), bool):
            raise ValueError(f"{source}: preprocessing.{key} must be true or false")
    if "export_check" in meta:
        _need(meta["export_check"], dict, source, "export_check")
    return meta


def _need(value, kind, source: str, key: str) -> None:
    if not isinstance(value, kind):
        raise ValueError(f"{source}: metadata entry {key!r} must be a JSON {'object' if kind is dict else 'array'}, "
                         f"got {type(value).__name__}")


def _as_dict(meta) -> dict:
    return meta.to_dict() if isinstance(meta, ModelMeta) else meta


def dumps(meta) -> str:
    """The JSON text of a :class:`ModelMeta` (or of a metadata document)."""
    return json.dumps(_as_dict(meta), sort_keys=True)


def loads(text: str, source: str = "model") -> ModelMeta:
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{source}: flowkit metadata is not valid JSON: {exc}") from None
    return ModelMeta.from_dict(meta, source)


def from_custom_map(custom: dict, source: str = "model") -> ModelMeta:
    """Metadata from onnxruntime's ``get_modelmeta().custom_metadata_map``."""
    if METADATA_KEY not in custom:
        raise ValueError(
            f"{source} is an ONNX model but not a flowkit model: its metadata has no {METADATA_KEY!r} entry "
            "(export models with flowkit.train.export.export)"
        )
    return loads(custom[METADATA_KEY], source)


def from_session(session, source: str = "model") -> ModelMeta:
    """The metadata of an open onnxruntime session's model; its input names must be the runtime's."""
    from flowkit.runtime.session import custom_metadata

    meta = from_custom_map(custom_metadata(session), source)
    names = [i.name for i in session.get_inputs()]
    if names != list(INPUT_NAMES):
        raise ValueError(f"{source}: network inputs {names} do not match its flowkit metadata {list(INPUT_NAMES)}")
    return meta


def read(path) -> ModelMeta:
    """Read and check the metadata of an ONNX file (with onnxruntime; the onnx package is not needed)."""
    from flowkit.runtime.session import open_session

    return from_session(open_session(path, num_threads=1, optimize=False), str(path))


def write(model_proto, meta) -> None:
    """Set the flowkit entry of an ``onnx.ModelProto``'s metadata_props (replacing an old one)."""
    text = dumps(meta)
    validate(json.loads(text))
    props = model_proto.metadata_props
    for i in reversed(range(len(props))):
        if props[i].key == METADATA_KEY:
            del props[i]
    entry = props.add()
    entry.key = METADATA_KEY
    entry.value = text
