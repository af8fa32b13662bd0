"""The build lock: one owner at a time, a live owner refuses, a dead or stale one is taken over."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from uvilar.maps import lock
from uvilar.maps.lock import LockedError, Owner


def _write(folder: Path, pid: int, host: str | None = None, started_unix: float | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    now = time.time() if started_unix is None else started_unix
    (folder / lock.LOCK_NAME).write_text(
        json.dumps(
            {
                "pid": pid,
                "host": host or socket.gethostname(),
                "started": "then",
                "started_unix": now,
                "command": "uvilar maps build x",
            }
        )
    )


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_acquire_records_the_owner_and_release_removes_it(tmp_path: Path) -> None:
    folder = tmp_path / "s.zarr.partial"
    owner = lock.acquire(folder, "--out s.zarr")
    record = json.loads((folder / lock.LOCK_NAME).read_text())
    assert record["pid"] == os.getpid() and record["host"] == socket.gethostname()
    assert record["started"] and record["started_unix"] == pytest.approx(time.time(), abs=60)
    assert [p.name for p in folder.iterdir()] == [lock.LOCK_NAME]  # no temporary file left
    with pytest.raises(LockedError, match="already being built by this process"):
        lock.acquire(folder, "--out s.zarr")
    lock.release(folder, owner)
    assert not (folder / lock.LOCK_NAME).exists()


def test_a_live_owner_refuses(tmp_path: Path) -> None:
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        time.sleep(0.05)
        _write(tmp_path, alive.pid)
        with pytest.raises(LockedError, match=rf"another build of --out s.zarr is running \(pid {alive.pid} on"):
            lock.acquire(tmp_path, "--out s.zarr")
    finally:
        alive.kill()
        alive.wait()


def test_release_never_removes_someone_elses_lock(tmp_path: Path) -> None:
    _write(tmp_path, 1)
    lock.release(tmp_path, Owner.me())
    assert (tmp_path / lock.LOCK_NAME).exists()


def test_a_dead_owner_is_taken_over_with_a_line(tmp_path: Path) -> None:
    dead = _dead_pid()
    _write(tmp_path, dead)
    lines: list[str] = []
    owner = lock.acquire(tmp_path, "--out s.zarr", warn=lines.append)
    assert owner.pid == os.getpid()
    assert len(lines) == 1 and f"from pid {dead}" in lines[0] and "no longer running" in lines[0]
    assert lines[0].startswith("warning: taking over the lock of --out s.zarr")
    assert json.loads((tmp_path / lock.LOCK_NAME).read_text())["pid"] == os.getpid()
    assert sorted(p.name for p in tmp_path.iterdir()) == [lock.LOCK_NAME]


def test_a_reused_pid_is_stale(tmp_path: Path) -> None:
    """The recorded pid runs, but that process started after the lock was taken."""
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        time.sleep(0.05)
        owner = Owner(alive.pid, socket.gethostname(), "then", time.time() - 3600, "uvilar")
        assert "started after the lock" in (lock.stale_reason(owner) or "")
    finally:
        alive.kill()
        alive.wait()


def test_another_hosts_lock_is_stale_only_when_old(tmp_path: Path) -> None:
    fresh = Owner(1, "elsewhere", "now", time.time() - 60, "uvilar")
    old = Owner(1, "elsewhere", "then", time.time() - (lock.STALE_AFTER_HOURS + 1) * 3600, "uvilar")
    assert lock.stale_reason(fresh) is None
    assert "another host" in (lock.stale_reason(old) or "")
    _write(tmp_path, 1, host="elsewhere")
    with pytest.raises(LockedError, match="on elsewhere"):
        lock.acquire(tmp_path, "--out s.zarr")


def test_an_unreadable_lock_refuses_and_names_the_file(tmp_path: Path) -> None:
    (tmp_path / lock.LOCK_NAME).write_text("{not json")
    with pytest.raises(LockedError, match=rf"cannot be read; if no build of it is running, delete .*{lock.LOCK_NAME}"):
        lock.acquire(tmp_path, "--out s.zarr")
