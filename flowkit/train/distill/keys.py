"""The hashes behind the pipeline's cache and resume keys (samples, reports, training data).

Existing work directories resume only while these give the same strings: change none of them.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from flowkit.train.pseudolabel import DONE


def digest(obj) -> str:
    """SHA-256 of ``obj`` as sorted JSON (anything else as its ``str``)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def file_digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def stored_key(label_dir: Path) -> str:
    """The key of a finished sequence in the pseudo-label store (its config and input hash)."""
    return json.loads((Path(label_dir) / DONE).read_text())["key"]
