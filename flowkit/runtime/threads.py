"""Two pieces of one ``predict`` at the same time, on two cores.

numpy releases the GIL inside its array loops, sorts and gathers, and onnxruntime and
pykdtree release it for their whole run, so a second Python thread gets real work done
meanwhile. ``predict`` uses that twice: the two clouds are voxelized at the same time, and
the nearest-neighbour tree over ``pc_t1`` is built while the network runs.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor


def two_threads(num_threads: int | None) -> bool:
    """Whether to overlap work: ``num_threads`` (an estimator's; None is one per core) is 2 or
    more, and the machine has more than one core."""
    return min(num_threads or os.cpu_count() or 1, os.cpu_count() or 1) >= 2


def both(first, second, parallel: bool):
    """``(first(), second())``; with ``parallel``, ``first`` runs on a helper thread meanwhile.

    The helper lives for one call only, so nothing is shared between calls or survives a
    fork. An exception in either comes back to the caller.
    """
    if not parallel:
        return first(), second()
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="flowkit-helper") as helper:
        pending = helper.submit(first)
        out = second()
        return pending.result(), out
