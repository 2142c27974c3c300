"""Two pieces of one ``predict`` at the same time, on two cores.

numpy releases the GIL inside its array loops, sorts and gathers, and onnxruntime and
pykdtree release it for their whole run, so a second Python thread gets real work done
meanwhile. ``predict`` uses that twice: the two clouds are voxelized at the same time, and
the nearest-neighbour tree over ``pc_t1`` is built while the network runs.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask, as ``taskset`` or a container's cpuset
    sets it), not the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def two_threads(num_threads: int | None) -> bool:
    """Whether to overlap work: ``num_threads`` (an estimator's; None is one per core) is 2 or
    more, and this process may run on more than one CPU."""
    cpus = available_cpus()
    return min(num_threads or cpus, cpus) >= 2


def both(first, second, parallel: bool):
    """``(first(), second())``; with ``parallel``, ``first`` runs on a helper thread meanwhile.

    The helper lives for one call only, so nothing is shared between calls or survives a
    fork. An exception in either comes back to the caller. Once the interpreter is shutting
    down no new thread may start, and both run here, one after the other.
    """
    if parallel:
        try:
            helper = ThreadPoolExecutor(max_workers=1, thread_name_prefix="flowkit-helper")
            pending = helper.submit(first)
        except RuntimeError:  # "cannot schedule new futures after interpreter shutdown"
            parallel = False
    if not parallel:
        return first(), second()
    with helper:
        out = second()
        return pending.result(), out
