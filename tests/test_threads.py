"""The two-thread overlap inside predict: same results, errors reach the caller."""
from __future__ import annotations

import threading

import pytest

from flowkit.runtime import threads

pytestmark = pytest.mark.runtime


def test_both_returns_in_order_and_runs_the_first_on_a_helper_thread():
    main = threading.get_ident()
    first, second = threads.both(threading.get_ident, threading.get_ident, True)
    assert second == main and first != main
    assert threads.both(threading.get_ident, threading.get_ident, False) == (main, main)


@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("which", ["first", "second"])
def test_both_passes_an_error_on(parallel, which):
    def fail():
        raise RuntimeError(which)

    ok = lambda: 1
    first, second = (fail, ok) if which == "first" else (ok, fail)
    with pytest.raises(RuntimeError, match=which):
        threads.both(first, second, parallel)


def test_two_threads_follows_num_threads_and_the_cpus_this_process_may_use(monkeypatch):
    monkeypatch.setattr(threads, "available_cpus", lambda: 2)
    assert threads.two_threads(None) and threads.two_threads(2) and threads.two_threads(8)
    assert not threads.two_threads(1)
    monkeypatch.setattr(threads, "available_cpus", lambda: 1)
    assert not threads.two_threads(None) and not threads.two_threads(4)


def test_available_cpus_counts_the_affinity_mask(monkeypatch):
    if hasattr(threads.os, "sched_getaffinity"):
        monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: {0})
        assert threads.available_cpus() == 1
    monkeypatch.delattr(threads.os, "sched_getaffinity", raising=False)
    monkeypatch.setattr(threads.os, "cpu_count", lambda: None)
    assert threads.available_cpus() == 1


def test_both_runs_serially_when_no_thread_may_start(monkeypatch):
    # At interpreter shutdown ThreadPoolExecutor refuses new work; both() then runs in the caller.
    class Refusing:
        def __init__(self, **kwargs):
            pass

        def submit(self, fn):
            raise RuntimeError("cannot schedule new futures after interpreter shutdown")

    monkeypatch.setattr(threads, "ThreadPoolExecutor", Refusing)
    main = threading.get_ident()
    assert threads.both(threading.get_ident, threading.get_ident, True) == (main, main)
