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


def test_two_threads_follows_num_threads(monkeypatch):
    monkeypatch.setattr(threads.os, "cpu_count", lambda: 2)
    assert threads.two_threads(None) and threads.two_threads(2) and threads.two_threads(8)
    assert not threads.two_threads(1)
    monkeypatch.setattr(threads.os, "cpu_count", lambda: 1)
    assert not threads.two_threads(None) and not threads.two_threads(4)
    monkeypatch.setattr(threads.os, "cpu_count", lambda: None)
    assert not threads.two_threads(None)
