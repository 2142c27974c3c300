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

import json

from flowkit.preprocess import FEATURE_LAYOUT, INPUT_NAMES, Grid

METADATA_KEY = "flowkit"
FORMAT = "flowkit-sceneflow"
FORMAT_VERSION = 1
OUTPUT_NAMES = ("flow",)

_REQUIRED = ("format", "format_version", "model", "grid", "features", "inputs", "outputs", "preprocessing", "training")


def build(*, name: str, config: dict, grid: Grid, training: dict | None = None,
          ego_compensated: bool = True, ground_removed: bool = True, members: int = 1) -> dict:
    """Metadata for a FastFlow3D export (``config``: ``FastFlow3DConfig.to_dict()``).

    ``members`` > 1: the graph is the mean of that many students of ``config``
    (``flowkit.train.student.StudentEnsemble``); single students leave the entry out.
    """
    import flowkit

    model = {"architecture": "FastFlow3D", "name": name, "config": config}
    if members != 1:
        model["members"] = int(members)
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "flowkit_version": flowkit.__version__,
        "model": model,
        "grid": grid.to_dict(),
        "features": {"layout": list(FEATURE_LAYOUT), "uses_intensity": False},
        "inputs": list(INPUT_NAMES),
        "outputs": list(OUTPUT_NAMES),
        "preprocessing": {
            "ego_compensated": bool(ego_compensated),
            "ground_removed": bool(ground_removed),
            "ground_method": "flowkit.ground.ground_mask" if ground_removed else None,
        },
        "training": dict(training) if training else {"trained": False, "note": "untrained (random weights)"},
    }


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


def dumps(meta: dict) -> str:
    return json.dumps(meta, sort_keys=True)


def loads(text: str, source: str = "model") -> dict:
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{source}: flowkit metadata is not valid JSON: {exc}") from None
    return validate(meta, source)


def from_custom_map(custom: dict, source: str = "model") -> dict:
    """Metadata from onnxruntime's ``get_modelmeta().custom_metadata_map``."""
    if METADATA_KEY not in custom:
        raise ValueError(
            f"{source} is an ONNX model but not a flowkit model: its metadata has no {METADATA_KEY!r} entry "
            "(export models with flowkit.train.export_onnx.export)"
        )
    return loads(custom[METADATA_KEY], source)


def read(path) -> dict:
    """Read and validate the metadata of an ONNX file (uses onnxruntime, no onnx package needed)."""
    from flowkit.estimator import open_session

    _, meta = open_session(path, num_threads=1)
    return meta


def write(model_proto, meta: dict) -> None:
    """Set the flowkit entry of an ``onnx.ModelProto``'s metadata_props (replacing an old one)."""
    validate(meta)
    props = model_proto.metadata_props
    for i in reversed(range(len(props))):
        if props[i].key == METADATA_KEY:
            del props[i]
    entry = props.add()
    entry.key = METADATA_KEY
    entry.value = dumps(meta)
