"""The repository's scripts (examples/, benchmarks/) loaded as modules, so tests can call their main()."""
from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_script(relpath: str):
    """The module of ``ROOT / relpath``, e.g. ``load_script("benchmarks/heldout.py")``; a fresh copy per call."""
    path = ROOT / relpath
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
