"""Worker pools (uvilar.workers): every worker started at once, none left behind by a failed block."""

from __future__ import annotations

import os
import signal
import time
from concurrent.futures.process import BrokenProcessPool

import pytest

from uvilar.workers import process_pool


def _kill_self() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_every_worker_is_started_before_the_first_task() -> None:
    with process_pool(2, "died") as pool:
        assert len(pool._processes) == 2  # no spawn left for a submit to race a dying worker
        assert sorted(pool.map(abs, [-1, -2, -3])) == [1, 2, 3]


def test_a_dead_worker_breaks_the_pool_and_none_is_left_running() -> None:
    t = time.monotonic()
    with pytest.raises(BrokenProcessPool):
        with process_pool(2, "died") as pool:
            pids = list(pool._processes)
            pool.submit(_kill_self).result(timeout=60)
    assert time.monotonic() - t < 60
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(p) for p in pids)


def test_an_error_in_the_block_kills_the_workers() -> None:
    with pytest.raises(KeyError):
        with process_pool(2, "died") as pool:
            pids = list(pool._processes)
            raise KeyError("the caller's own error")
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(p) for p in pids)
