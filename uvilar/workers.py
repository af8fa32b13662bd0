"""Worker-process pools that end cleanly when a worker dies: the map build's and the simulator's.

:func:`process_pool` starts a spawned :class:`~concurrent.futures.ProcessPoolExecutor` whose workers end
with their parent (:func:`die_with_parent`) and are all started before the executor's manager thread
exists. Left to itself, CPython's executor spawns one worker per ``submit`` until it has them all; a
spawn that races a worker's death (killed, out of memory) breaks inside the executor — the build hung in
the executor's shutdown, waiting for a worker that never got its SIGTERM, or failed with "bad value(s) in
fds_to_keep" — instead of raising :class:`~concurrent.futures.process.BrokenProcessPool`. On the way out
of a failed block the pool's workers are killed before the pool shuts down, so that a broken pool cannot
hang the command either.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from multiprocessing import get_context

PARENT_POLL_S = 0.5  # how often a worker checks that the process that started it is alive


def die_with_parent(parent_pid: int) -> None:
    """A worker's initializer: end this process when its parent ends, however it ends (SIGTERM, SIGINT,
    SIGKILL, a crash), so that no worker (and no resource tracker kept alive by one) outlives its command.
    Linux delivers SIGKILL at once (``PR_SET_PDEATHSIG``); everywhere a daemon thread also watches the
    parent id (an orphan is re-parented)."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent ended before the line above
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="uvilar-parent-watch", daemon=True).start()


def kill_workers(pool: ProcessPoolExecutor) -> None:
    """Kill every worker process of ``pool`` that is still alive (a failed command's way out)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for proc in procs:
        if proc.is_alive():
            proc.kill()
    for proc in procs:  # reaped here: a pool that never ran a task has no manager thread to do it
        proc.join(timeout=10)


@contextmanager
def process_pool(workers: int, died: str) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` spawned processes, all started at once (see the module docstring). A worker
    dying while they start raises ``UvilarError(died)``; on any exception out of the block the workers are
    killed before the pool shuts down."""
    from uvilar.errors import UvilarError

    pool = ProcessPoolExecutor(
        workers, mp_context=get_context("spawn"), initializer=die_with_parent, initargs=(os.getpid(),)
    )
    try:
        try:
            launch = getattr(pool, "_launch_processes", None)  # CPython ≥ 3.9; elsewhere submits spawn them
            if callable(launch):
                launch()
        except (BrokenProcessPool, ValueError, OSError):
            raise UvilarError(died) from None
        yield pool
    except BaseException:
        kill_workers(pool)
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
