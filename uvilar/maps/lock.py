"""The owner record that locks a build folder (``OUT.partial/``) against a second writer.

A build holds ``OUT.partial/lock.json`` — its pid, host, start time and command — from
before it reads or clears anything in the folder until the finished store is moved into
place. The file is created with ``O_EXCL``, so of two builds started at once exactly one
gets it; the other fails at once with a line naming the owner.

A lock is stale, and may be taken over (with a warning line saying so), when its owner
cannot still be running: on this host, its pid is gone or belongs to a process started
after the lock (the pid was reused); on another host (a shared file system), it is older
than ``STALE_AFTER_HOURS``. A takeover renames the stale record away first — a rename
succeeds for one taker only — and then creates its own.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import sys
import time
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from uvilar.errors import UvilarError

_log = logging.getLogger(__name__)

LOCK_NAME = "lock.json"
STALE_AFTER_HOURS = 24.0


@dataclass(frozen=True)
class Owner:
    """Who holds a lock: enough for a person (and the stale rule) to tell if it still runs."""

    pid: int
    host: str
    started: str  # ISO 8601, UTC
    started_unix: float
    command: str

    @classmethod
    def me(cls) -> Owner:
        now = time.time()
        return cls(
            os.getpid(),
            socket.gethostname(),
            datetime.fromtimestamp(now, UTC).isoformat(timespec="seconds"),
            now,
            " ".join(["uvilar", *sys.argv[1:]]) if sys.argv else "uvilar",
        )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Owner:
        return cls(
            int(d["pid"]),
            str(d["host"]),
            str(d.get("started", "")),
            float(d.get("started_unix", 0.0)),
            str(d.get("command", "")),
        )

    def describe(self) -> str:
        return f"pid {self.pid} on {self.host}, started {self.started}"


class LockedError(UvilarError):
    """Another live build holds the lock."""


def _process_start_unix(pid: int) -> float | None:
    """When process ``pid`` started (Unix time), from /proc (Linux); None where unknown."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        ticks = int(fields[19])  # starttime: clock ticks since boot (field 22 of stat)
        boot = next(
            float(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines() if line.startswith("btime ")
        )
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it exists
        return True
    return True


def stale_reason(owner: Owner, now: float | None = None) -> str | None:
    """Why the lock of ``owner`` is stale (a phrase), or None if its owner may still run."""
    now = time.time() if now is None else now
    if owner.host == socket.gethostname():
        if owner.pid == os.getpid():
            return None
        if not _alive(owner.pid):
            return f"its process {owner.pid} is no longer running"
        started = _process_start_unix(owner.pid)
        # /proc's start time is rounded to clock ticks and btime to seconds: allow 2 s
        if started is not None and owner.started_unix and started > owner.started_unix + 2.0:
            return f"pid {owner.pid} now belongs to a process started after the lock"
        return None
    age_h = (now - owner.started_unix) / 3600.0
    if owner.started_unix and age_h > STALE_AFTER_HOURS:
        return f"it was taken on another host {age_h:.0f} h ago (more than {STALE_AFTER_HOURS:g} h)"
    return None


def read_owner(lock_file: Path) -> Owner | None:
    """The owner recorded in ``lock_file``; None if there is none or it cannot be read."""
    try:
        return Owner.from_dict(json.loads(lock_file.read_text()))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _create(lock_file: Path, owner: Owner) -> bool:
    """Create ``lock_file`` holding ``owner``, unless it exists. The record is written beside it
    and hard-linked into place (a link fails if the name exists), so no reader ever sees a lock
    without its owner; ``O_EXCL`` where the file system has no hard links."""
    tmp = lock_file.with_name(f".{lock_file.name}.{owner.pid}.tmp")
    tmp.write_text(json.dumps(asdict(owner)))
    try:
        os.link(tmp, lock_file)
        return True
    except FileExistsError:
        return False
    except OSError:  # no hard links here (some network or FUSE file systems)
        try:
            fd = os.open(lock_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as f:
            json.dump(asdict(owner), f)
        return True
    finally:
        tmp.unlink(missing_ok=True)


def acquire(folder: Path, what: str, warn: Any = None) -> Owner:
    """Lock ``folder`` (created if missing) for this process; returns the owner record.

    ``what`` names the output for messages (``--out s.zarr``). A live owner is a
    :class:`LockedError`; a stale one is taken over, and ``warn(line)`` (default: a warning of this
    module's logger) says so.
    """
    warn = warn or (lambda line: _log.warning("%s", line.removeprefix("warning: ")))
    folder.mkdir(parents=True, exist_ok=True)
    lock_file = folder / LOCK_NAME
    me = Owner.me()
    for _ in range(3):
        if _create(lock_file, me):
            return me
        owner = read_owner(lock_file)
        if owner is None:
            # being written this instant, or left unreadable by a crash: look again once
            time.sleep(0.2)
            owner = read_owner(lock_file)
            if owner is None and lock_file.exists():
                raise LockedError(
                    f"{what} is locked by {lock_file}, which cannot be read; if no build of it "
                    f"is running, delete {lock_file} and rerun"
                )
            if owner is None:
                continue
        if owner.pid == me.pid and owner.host == me.host:
            raise LockedError(f"{what} is already being built by this process; build each --out once at a time")
        reason = stale_reason(owner)
        if reason is None:
            raise LockedError(
                f"another build of {what} is running ({owner.describe()}); wait for it to "
                f"finish, or stop it and rerun (its lock: {lock_file})"
            )
        moved = folder / f"{LOCK_NAME}.stale-{me.pid}"
        try:
            os.rename(lock_file, moved)
        except FileNotFoundError:
            continue  # another process took it over first: try again
        if read_owner(moved) != owner:  # the file changed under us: it is someone's fresh lock
            os.rename(moved, lock_file)
            raise LockedError(f"another build of {what} just started; wait for it to finish")
        moved.unlink()
        warn(f"warning: taking over the lock of {what} from {owner.describe()}: {reason}")
    if _create(lock_file, me):
        return me
    raise LockedError(f"another build of {what} is running; wait for it to finish")


def release(folder: Path, owner: Owner) -> None:
    """Remove the lock of ``folder`` if ``owner`` still holds it (never someone else's)."""
    lock_file = folder / LOCK_NAME
    if read_owner(lock_file) == owner:
        lock_file.unlink(missing_ok=True)
