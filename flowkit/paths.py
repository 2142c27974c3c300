"""Where flowkit finds its default model when a caller names none.

The model ships in ``models/`` of the source checkout, not inside the
package, so a non-editable install has no copy of its own. The lookup order,
first match wins:

1. ``$FLOWKIT_MODEL``, when set (returned even when missing, so the error
   names the file the user asked for);
2. ``models/zeroflow.onnx`` under the current directory;
3. ``models/zeroflow.onnx`` of the source checkout this package runs from.

When nothing exists, the checkout path is returned and the caller's
"file not found" message names it.
"""
from __future__ import annotations

import os
from pathlib import Path

MODEL_ENV = "FLOWKIT_MODEL"
MODEL_NAME = Path("models") / "zeroflow.onnx"
CHECKOUT_MODEL = Path(__file__).resolve().parents[1] / MODEL_NAME


def default_model() -> Path:
    """The model to use when none is named (see the module docstring for the order)."""
    env = os.environ.get(MODEL_ENV)
    if env:
        return Path(env)
    here = Path.cwd() / MODEL_NAME
    return here if here.exists() else CHECKOUT_MODEL
