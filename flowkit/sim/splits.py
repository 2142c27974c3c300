"""Named train / val / test splits with seed ranges that never overlap."""
from __future__ import annotations

from flowkit.sim.sequence import make_sequence

# Each split owns a block of one million seeds; blocks are disjoint by construction.
SPLITS = {"train": 0, "val": 1_000_000, "test": 2_000_000}
_BLOCK = 1_000_000


def split_seeds(split: str, count: int, start: int = 0) -> list[int]:
    """``count`` seeds of a split (the same seeds every time)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
    count, start = int(count), int(start)
    if count < 0 or start < 0 or start + count > _BLOCK:
        raise ValueError(f"need 0 <= start and start + count <= {_BLOCK}, got start={start}, count={count}")
    base = SPLITS[split]
    return list(range(base + start, base + start + count))


def make_split(split: str, count: int, frames: int = 10, start: int = 0, **options):
    """Yield ``(seed, frames)`` for ``count`` sequences of a split."""
    for seed in split_seeds(split, count, start):
        yield seed, make_sequence(seed, frames=frames, **options)
