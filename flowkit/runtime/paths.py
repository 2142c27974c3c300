"""Where flowkit finds its default model when a caller names none.

The default model ships in ``models/`` of the source checkout and, in a built
wheel, inside the package as ``flowkit/models/`` (pyproject.toml maps the
folder to that package), so ``flowkit.Estimator()`` works after a plain
``pip install``. The lookup order, first match wins:

1. ``$FLOWKIT_MODEL``, when set (returned even when missing, so the error
   names the file the user asked for);
2. ``models/zeroflow.onnx`` under the current directory (a model the user
   distilled there);
3. ``models/zeroflow.onnx`` of the source checkout this package runs from
   (an editable install);
4. the copy inside the installed package.

When nothing exists, the last candidate is returned and the caller's
"file not found" message names it.
"""
from __future__ import annotations

import os
from pathlib import Path

MODEL_ENV = "FLOWKIT_MODEL"
MODEL_NAME = Path("models") / "zeroflow.onnx"
_ROOT = Path(__file__).resolve().parents[2]
# In a checkout the package sits next to models/ and pyproject.toml; installed, _ROOT is site-packages.
CHECKOUT_MODEL = _ROOT / MODEL_NAME if (_ROOT / "pyproject.toml").exists() else None
PACKAGED_MODEL = Path(__file__).resolve().parents[1] / "models" / "zeroflow.onnx"


def default_model() -> Path:
    """The model to use when none is named (see the module docstring for the order)."""
    env = os.environ.get(MODEL_ENV)
    if env:
        return Path(env)
    for candidate in (Path.cwd() / MODEL_NAME, CHECKOUT_MODEL):
        if candidate is not None and candidate.exists():
            return candidate
    return PACKAGED_MODEL
