"""Argoverse 2 category names, in the order the real labels index them."""
from __future__ import annotations

# The 30 AV2 Sensor categories, alphabetical: label index i means CLASS_NAMES[i],
# -1 means background (ground, buildings, poles, vegetation). One list, kept in flowkit.eval.metrics.
from flowkit.eval.metrics import AV2_CATEGORIES as CLASS_NAMES  # noqa: E402

BACKGROUND = -1


def class_index(name: str) -> int:
    """Index of an AV2 category name in :data:`CLASS_NAMES`."""
    try:
        return CLASS_NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown class name {name!r}; expected one of the 30 AV2 categories") from None
