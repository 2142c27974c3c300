"""Old module paths, forwarded to the modules' new homes for one release.

Before the runtime, data and evaluation code moved into subpackages, every module sat at the root
of ``flowkit``. ``import flowkit.estimator`` (or ``flowkit.metrics`` as an attribute) still works:
it returns the module from its new place, the same object, and warns once with a
DeprecationWarning naming the new path. The same holds for ``flowkit.train.export_onnx`` and
``flowkit.train.export_stream`` (now the package ``flowkit.train.export``).
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

_PACKAGES = {
    "runtime": ("estimator", "stream", "preprocess", "ground", "refine", "gate", "egomotion", "geometry",
                "model_meta", "paths"),
    "data": ("frame", "io", "bag"),
    "eval": ("metrics", "evaluation", "baselines", "viz", "real_checks", "rerun_log"),
}
MOVED = {f"flowkit.{name}": f"flowkit.{package}.{name}" for package, names in _PACKAGES.items() for name in names}
# The exporters of flowkit.train became the package flowkit.train.export. export_random left
# export_onnx (for flowkit.train.export.random), so that old path forwards to the package, which
# holds every public name the module had (export, parity, export_random, OPSET, DEFAULT_TOLERANCE).
MOVED.update({
    "flowkit.train.export_onnx": "flowkit.train.export",
    "flowkit.train.export_stream": "flowkit.train.export.stream",
})


def forward(old: str):
    """The module that ``old`` (e.g. ``flowkit.estimator``) now is, with a DeprecationWarning."""
    new = MOVED[old]
    warnings.warn(f"{old} moved to {new}; the old path will be removed in the next release",
                  DeprecationWarning, stacklevel=3)
    return importlib.import_module(new)


class _Finder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, name, path=None, target=None):
        return importlib.util.spec_from_loader(name, self) if name in MOVED else None

    def create_module(self, spec):
        return forward(spec.name)  # the real module: its own __name__ and __spec__ stay as they are

    def exec_module(self, module):
        pass


def install() -> None:
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.append(_Finder())
