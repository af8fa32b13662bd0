"""uvilar.outputs: one writer per output (real processes), a killed holder needs no cleanup, the holder
named in the error, and a replaced output that is the old one or the whole new one, fsynced."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest

from uvilar import outputs
from uvilar.errors import UvilarError
from uvilar.io import write_text_atomic
from uvilar.outputs import LockedError, OutputLock, Owner, replace_dir, stale_reason

REPO = Path(__file__).resolve().parents[1]

# a process that takes the lock at argv[1], says so on stdout, and holds it until stdin closes
HOLDER = textwrap.dedent(
    """
    import sys
    from uvilar.errors import UvilarError
    from uvilar.outputs import OutputLock
    busy = "another writer of --out x is running"
    lock = OutputLock(sys.argv[1], subject="--out x", busy=busy, wait_s=float(sys.argv[2]))
    try:
        lock.acquire()
    except UvilarError as e:
        sys.exit(f"uvilar: {e}")
    print("held", flush=True)
    sys.stdin.read()
    lock.release()
    print("released", flush=True)
    """
)


def _holder(lock: Path, wait_s: float = 0.0) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(lock), str(wait_s)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    return proc


def _wait_held(proc: subprocess.Popen[str]) -> None:
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line == "held\n", proc.stderr.read() if proc.stderr else line


def _lock(path: Path, **kw: Any) -> OutputLock:
    return OutputLock(path, subject="--out x", busy="another writer of --out x is running", **kw)


def test_of_two_processes_one_holds_and_the_other_is_told_who(tmp_path: Path) -> None:
    lock = tmp_path / ".x.lock"
    first = _holder(lock)
    try:
        _wait_held(first)
        second = _holder(lock)
        _, err = second.communicate(timeout=60)
        assert second.returncode == 1
        assert err.count("\n") == 1 and err.startswith("uvilar: ")  # one line
        message = err
        assert "another writer of --out x is running" in message
        assert f"pid {first.pid} on {socket.gethostname()}, started " in message
        assert "wait for it to finish" in message and str(lock) in message
    finally:
        out, err = first.communicate(input="", timeout=60)
    assert first.returncode == 0, err
    assert out.endswith("released\n")
    assert not lock.exists()  # released: nothing left beside the output
    with _lock(lock):  # and free again
        assert lock.exists()


def test_the_error_is_one_line_naming_the_owner_record(tmp_path: Path) -> None:
    lock = tmp_path / ".x.lock"
    holder = _holder(lock)
    try:
        _wait_held(holder)
        record = json.loads(lock.read_text())
        assert record["pid"] == holder.pid and record["host"] == socket.gethostname()
        assert record["booted_unix"] == pytest.approx(outputs.booted_unix(), abs=2)
        assert record["command"].startswith("uvilar")
        assert record["started_unix"] == pytest.approx(time.time(), abs=120) and record["started"]
        with pytest.raises(LockedError) as e:
            _lock(lock).acquire()
        assert "\n" not in str(e.value)
        assert f"({Owner.from_dict(record).describe()})" in str(e.value)
    finally:
        holder.communicate(input="", timeout=60)


def test_a_holder_killed_with_sigkill_needs_no_cleanup(tmp_path: Path) -> None:
    lock = tmp_path / ".x.lock"
    holder = _holder(lock)
    _wait_held(holder)
    holder.send_signal(signal.SIGKILL)
    holder.communicate(timeout=60)
    assert lock.exists()  # its record stays, with nobody holding its flock
    lines: list[str] = []
    with _lock(lock, warn=lines.append) as held:
        assert held.owner is not None and json.loads(lock.read_text())["pid"] == os.getpid()
    assert len(lines) == 1 and f"from pid {holder.pid}" in lines[0] and "no longer running" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no stale or temporary file left


def test_the_flock_outranks_the_record(tmp_path: Path) -> None:
    """A live holder whose record looks dead (rewritten in place) still holds the lock: the kernel's
    flock says so, not the pid in the file."""
    lock = tmp_path / ".x.lock"
    holder = _holder(lock)
    try:
        _wait_held(holder)
        dead = subprocess.Popen([sys.executable, "-c", "pass"])
        dead.wait()
        record = json.loads(lock.read_text()) | {"pid": dead.pid}
        with open(lock, "r+") as f:  # the same file (inode), so the same flock
            f.truncate(0)
            f.write(json.dumps(record))
        assert stale_reason(Owner.from_dict(record)) is not None  # the record alone would say stale
        with pytest.raises(LockedError, match=f"pid {dead.pid}"):
            _lock(lock).acquire()
        assert json.loads(lock.read_text())["pid"] == dead.pid  # not taken over
    finally:
        holder.communicate(input="", timeout=60)


def test_wait_takes_the_lock_once_the_holder_releases(tmp_path: Path) -> None:
    lock = tmp_path / ".x.lock"
    mine = _lock(lock)
    mine.acquire()
    waiter = _holder(lock, wait_s=60)
    time.sleep(0.5)
    assert waiter.poll() is None  # still waiting, not failed
    mine.release()
    _wait_held(waiter)
    waiter.communicate(input="", timeout=60)
    assert waiter.returncode == 0


def test_another_hosts_lock_is_stale_only_when_old_and_an_unreadable_one_only_when_old(tmp_path: Path) -> None:
    lock = tmp_path / ".x.lock"
    fresh = Owner(1, "elsewhere", "now", time.time() - 60, "uvilar")
    lock.write_text(json.dumps(fresh.to_dict()))
    with pytest.raises(LockedError, match="pid 1 on elsewhere"):
        _lock(lock).acquire()
    old = Owner(1, "elsewhere", "then", time.time() - (outputs.STALE_OTHER_HOST_HOURS + 1) * 3600, "uvilar")
    lock.write_text(json.dumps(old.to_dict()))
    lines: list[str] = []
    with _lock(lock, warn=lines.append):
        pass
    assert "another host" in lines[0]
    lock.write_text("{half a rec")
    with pytest.raises(LockedError, match="cannot be read; if no uvilar command of it is running, delete"):
        _lock(lock).acquire()
    past = time.time() - outputs.UNREADABLE_STALE_S - 5
    os.utime(lock, (past, past))
    with _lock(lock, warn=lines.append):
        pass
    assert "cannot be read" in lines[1] and not lock.exists()


def test_a_record_from_before_a_reboot_is_stale() -> None:
    """Its pid runs again (here: our parent, started before the record), but on another boot."""
    me = Owner.me()
    if not me.booted_unix:
        pytest.skip("no boot time on this system")
    earlier_boot = me.booted_unix - 3 * outputs.BOOT_SLACK_S
    assert stale_reason(Owner(os.getppid(), me.host, "then", time.time(), "uvilar", earlier_boot)) == (
        "its host has restarted since"
    )
    assert stale_reason(Owner(os.getppid(), me.host, "then", time.time(), "uvilar", me.booted_unix)) is None


def test_an_interrupted_replace_leaves_the_old_output_and_nothing_beside(tmp_path: Path) -> None:
    out = tmp_path / "pred"
    out.mkdir()
    (out / "meta.json").write_text("old")

    def fill(tmp: Path) -> None:
        (tmp / "meta.json").write_text("new")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        replace_dir(out, fill)
    assert (out / "meta.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pred"]

    def refuse(dest: Path) -> None:
        raise outputs.UvilarError(f"{dest} is not ours; choose another --out")

    with pytest.raises(outputs.UvilarError, match="not ours"):
        replace_dir(out, lambda tmp: (tmp / "meta.json").write_text("new"), check=refuse)
    assert (out / "meta.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pred"]
    replace_dir(out, lambda tmp: (tmp / "meta.json").write_text("new"))
    assert (out / "meta.json").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pred"]


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from uvilar.outputs import replace_dir
    def fill(tmp):
        (tmp / "part-1").write_text("new")
        print("filling", flush=True)
        time.sleep(60)
        (tmp / "meta.json").write_text("new")
    replace_dir(sys.argv[1], fill)
    """
)


def test_a_writer_killed_mid_replace_leaves_the_old_output_and_only_a_hidden_staging_folder(tmp_path: Path) -> None:
    out = tmp_path / "pred"
    out.mkdir()
    (out / "meta.json").write_text("old")
    writer = subprocess.Popen(
        [sys.executable, "-c", KILLED_WRITER, str(out)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert writer.stdout is not None and writer.stdout.readline() == "filling\n"
    writer.send_signal(signal.SIGKILL)
    writer.communicate(timeout=60)
    assert sorted(p.name for p in out.iterdir()) == ["meta.json"] and (out / "meta.json").read_text() == "old"
    left = [p.name for p in tmp_path.iterdir() if p.name != "pred"]
    assert left and all(n.startswith(".pred.") and n.endswith(".partial") for n in left)  # hidden, named partial
    replace_dir(out, lambda tmp: (tmp / "meta.json").write_text("new"))  # the next writer clears it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pred"] and (out / "meta.json").read_text() == "new"


def test_writes_and_replacements_are_fsynced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """os.fsync is wrapped only to count our calls (the real one still runs)."""
    synced: list[int] = []
    real = os.fsync

    def counting(fd: int) -> None:
        synced.append(fd)
        real(fd)

    monkeypatch.setattr(os, "fsync", counting)
    write_text_atomic(tmp_path / "a.json", "{}")
    assert len(synced) >= 2  # the file before the rename, its folder after

    def fill(tmp: Path) -> None:
        (tmp / "sub").mkdir()
        (tmp / "x").write_text("1")
        (tmp / "sub" / "y").write_text("2")

    synced.clear()
    replace_dir(tmp_path / "out", fill)
    assert len(synced) >= 5  # two files, two folders of the staged tree, the folder that holds it
    synced.clear()
    with _lock(tmp_path / ".out.lock"):
        assert len(synced) >= 1  # the owner record before it takes the lock's name


def test_a_writer_with_the_same_pid_on_another_host_keeps_its_temporary_record(tmp_path: Path) -> None:
    """On a shared file system two hosts' writers may have the same pid: the record one of them is
    writing under a temporary name beside the lock is never truncated, taken or deleted by the other."""
    lock = tmp_path / ".x.lock"
    theirs = json.dumps(Owner(os.getpid(), "elsewhere", "now", time.time(), "uvilar").to_dict())
    pending = [tmp_path / f".{lock.name}.{os.getpid()}.tmp", tmp_path / f".{lock.name}.stale-{os.getpid()}"]
    for p in pending:
        p.write_text(theirs)
    with _lock(lock):
        assert json.loads(lock.read_text())["host"] == socket.gethostname()
    old = Owner(1, "elsewhere", "then", time.time() - (outputs.STALE_OTHER_HOST_HOURS + 1) * 3600, "uvilar")
    lock.write_text(json.dumps(old.to_dict()))
    with _lock(lock, warn=lambda line: None):  # a takeover of the stale lock
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    for p in pending:
        assert p.read_text() == theirs  # the other host's files, untouched
    assert not lock.exists()


def test_a_dead_writers_lock_that_names_our_pid_is_taken_over(tmp_path: Path) -> None:
    """In a container every run may get the same pid (pid 1 of a restarted pod): a killed run's record
    then names this pid and host, but was written before this process started; it is stale, not ours."""
    started = outputs.process_start_unix(os.getpid())
    if started is None:
        pytest.skip("no process start times on this system")
    me = Owner.me()
    lock = tmp_path / ".x.lock"
    earlier = Owner(os.getpid(), me.host, "then", started - 60, "uvilar", me.booted_unix)
    lock.write_text(json.dumps(earlier.to_dict()))
    assert not earlier.is_this_process() and stale_reason(earlier) is not None
    lines: list[str] = []
    with _lock(lock, warn=lines.append):
        assert json.loads(lock.read_text())["started_unix"] > started
    assert len(lines) == 1 and "started after the lock" in lines[0]
    assert me.is_this_process() and stale_reason(me) is None  # our own record stays ours


def test_a_staging_folder_left_by_an_earlier_process_with_our_pid_is_cleared(tmp_path: Path) -> None:
    """pid 1 of a restarted container: a killed run's staging folder carries this process's pid, but
    predates it; the next replace removes it (one this process could still be writing is kept)."""
    started = outputs.process_start_unix(os.getpid())
    if started is None:
        pytest.skip("no process start times on this system")
    out = tmp_path / "pred"
    prefix = outputs._staging_prefix(out)
    earlier, current = tmp_path / f"{prefix}{os.getpid()}-a.partial", tmp_path / f"{prefix}{os.getpid()}-b.partial"
    for p in (earlier, current):
        p.mkdir()
        (p / "meta.json").write_text("half")
    os.utime(earlier, (started - 60, started - 60))
    replace_dir(out, lambda tmp: (tmp / "meta.json").write_text("new"))
    assert not earlier.exists() and current.exists()


def test_a_sample_set_renamed_away_by_an_earlier_process_with_our_pid_is_put_back(tmp_path: Path) -> None:
    """Killed between the two renames of a replace, pid 1 of a container left the old set hidden and
    none under its name: the next writer of that set, also pid 1, puts it back."""
    from uvilar.datasets.output import FORMAT, MANIFEST, output_lock

    started = outputs.process_start_unix(os.getpid())
    if started is None:
        pytest.skip("no process start times on this system")
    out = tmp_path / "set"
    old = tmp_path / f".set.old-{os.getpid()}"
    old.mkdir()
    (old / MANIFEST).write_text(json.dumps({"format": FORMAT}))
    os.utime(old, (started - 60, started - 60))
    with output_lock(out):
        assert (out / MANIFEST).is_file() and not old.exists()


def test_a_run_folder_with_a_killed_writers_lock_leftover_is_still_a_run(tmp_path: Path) -> None:
    """A writer killed while it wrote its lock record leaves ``.lock.HOST.PID.RANDOM.tmp`` in the run
    folder: the next `uvilar train --out` into that run still accepts it."""
    from uvilar.engine.outputs import check_run_dir

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("seed: 0\n")
    (run / ".lock.vm.4242.0a1b2c3d.tmp").write_text("{}")
    check_run_dir(run)
    (run / "notes.txt").write_text("mine")
    with pytest.raises(UvilarError, match="not a uvilar run"):
        check_run_dir(run)
