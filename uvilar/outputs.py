"""What every uvilar command writes through: one lock per output, one staleness rule, one safe replacement.

Locks
=====
:class:`OutputLock` guards one output (a map build folder, a sample set, a run, a prediction folder)
against a second writer. Its lock file holds an *owner record* (:class:`Owner`: pid, host, boot time,
start time, command) and, while the owner runs, an exclusive ``flock`` on that file:

* Taking it: the record is written and fsynced under a temporary name, flock-locked, and hard-linked
  onto the lock's name (a link fails if the name exists: of two writers started at once exactly one
  gets it, and no reader ever sees a lock without its owner); ``O_EXCL`` where the file system has no
  hard links. Non-blocking by default: a held lock is one :class:`LockedError` line naming the holder
  from its record and the fix; ``wait_s`` polls for that long first.
* Releasing it: the holder removes the file (only if it is still its own) and closes it, which
  releases the flock.

Why ``flock`` *and* a record, and not :mod:`filelock` (not a declared dependency; its Unix lock is the
same ``flock`` without a record, its soft lock an ``O_EXCL`` file without a staleness rule):

* On one machine the flock is the truth: the kernel releases it when its process dies, however it
  dies (SIGKILL, OOM killer), so a live holder is never mistaken for a dead one and a dead one needs
  no guessing from a pid (which the system may have given to another process since).
* On a shared (NFS-like) file system a flock may not reach other clients (``nolock`` mounts, some
  FUSE file systems, NFSv3 without lockd) or may fail outright (``ENOLCK``): there the record decides,
  and it is why the record names the host and when it booted (the boot time stands in for a boot
  id: it needs no file read; a reboot within :data:`BOOT_SLACK_S` of the last is caught by the pid's
  start time instead).

The one staleness rule (:func:`stale_reason`), applied only when nobody holds the flock: a record is
stale, and the lock taken over with a warning line, when its owner cannot still be running:

* on this host (same name): its host has restarted since (another boot time), or its pid is not
  running, or that pid belongs to a process started after the lock (the pid was reused);
* on another host: it is older than :data:`STALE_OTHER_HOST_HOURS` (its pid means nothing here);
* a record that cannot be read (empty, not JSON, not a regular file) is a crash's leftover once it
  is older than :data:`UNREADABLE_STALE_S` (a writer writes its record before the lock has a name),
  and refused with the file to delete until then.

A takeover renames the stale file away first (a rename succeeds for one taker only), checks that
it moved the file it judged, and deletes it.

Replacement
===========
:func:`staged_dir` / :func:`replace_dir` write a folder beside its destination under a hidden name
(``.NAME.HOST.PID-….partial``), fsync every file and folder in it, check again that the destination
may be replaced (each kind of output says what is its own: :mod:`uvilar.maps.outputs`,
:mod:`uvilar.datasets.output`, :mod:`uvilar.engine.outputs`), and swap it in
(:func:`uvilar.io.move_into_place`): a reader sees the old output or the whole new one, an error or
Ctrl-C leaves the old one as it was, and a killed writer leaves only a hidden staging folder, never
a half-written folder under the output's name; the next writer on its host removes it. Single files
go through :func:`uvilar.io.atomic_file` (fsynced, renamed into place).
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import re
import secrets
import shutil
import socket
import stat
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any

from uvilar.errors import UvilarError
from uvilar.io import move_into_place, short, sync_tree

_log = logging.getLogger(__name__)

STALE_OTHER_HOST_HOURS = 24.0  # a lock taken on another host is stale after this long
UNREADABLE_STALE_S = 30.0  # a lock file without a readable owner this old is a crash's leftover
_RECORD_MAX_BYTES = 64 << 10
_START_SLACK_S = 2.0
# two readings of one boot's time differ by the clock's slew since (NTP: well under a minute a day)
BOOT_SLACK_S = 120.0  # /proc's start time is rounded to clock ticks and btime to seconds
_POLL_S = 0.1

try:  # POSIX; elsewhere the record alone decides
    import fcntl as _fcntl
except ImportError:  # pragma: no cover - not POSIX
    _fcntl = None  # type: ignore[assignment]


class LockedError(UvilarError):
    """Another live writer holds the lock of an output (one line: the holder and the fix)."""


def booted_unix() -> float:
    """When this machine booted (Unix time, whole seconds): the wall clock less the time since boot
    (``CLOCK_BOOTTIME``, a system call: no file is read); 0.0 where unknown."""
    clock = getattr(time, "CLOCK_BOOTTIME", None)
    if clock is None:  # pragma: no cover - not Linux
        return 0.0
    return float(round(time.time() - time.clock_gettime(clock)))


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` runs on this host (someone else's counts: it exists)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OverflowError:
        return False
    return True


def process_start_unix(pid: int) -> float | None:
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


@dataclass(frozen=True)
class Owner:
    """Who holds a lock: enough for a person, and for :func:`stale_reason`, to tell if it still runs."""

    pid: int
    host: str
    started: str  # ISO 8601, UTC
    started_unix: float
    command: str
    booted_unix: float = 0.0  # when its host booted: another boot means its process is gone

    @classmethod
    def me(cls) -> Owner:
        """The record of this process, now."""
        now = time.time()
        return cls(
            os.getpid(),
            socket.gethostname(),
            datetime.fromtimestamp(now, UTC).isoformat(timespec="seconds"),
            now,
            short(" ".join(["uvilar", *sys.argv[1:]]) if sys.argv else "uvilar"),
            booted_unix(),
        )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Owner:
        """A record read back (``pid`` and ``host`` required; older records lack the rest)."""
        return cls(
            int(d["pid"]),
            str(d["host"]),
            str(d.get("started", "")),
            float(d.get("started_unix", 0.0)),
            str(d.get("command", "")),
            float(d.get("booted_unix", 0.0)),
        )

    def to_dict(self) -> dict[str, Any]:
        """The record as written into a lock file."""
        return asdict(self)

    def describe(self) -> str:
        """``pid N on HOST, started WHEN`` for messages."""
        return f"pid {self.pid} on {short(self.host, 80)}, started {short(self.started, 40)}"

    def is_this_process(self) -> bool:
        """Whether the record names this very process: its pid and host, written after it started (an
        earlier process with the same pid, e.g. pid 1 of a restarted container, is another owner)."""
        if self.pid != os.getpid() or self.host != socket.gethostname():
            return False
        started = process_start_unix(self.pid)
        return started is None or not self.started_unix or started <= self.started_unix + _START_SLACK_S


def stale_reason(owner: Owner | None, now: float | None = None, record_mtime: float | None = None) -> str | None:
    """Why a lock whose flock nobody holds is stale (a phrase), or None if its owner may still run.

    ``owner``: the record, None when it cannot be read; then ``record_mtime`` (the lock file's
    modification time) decides. The rule is the module docstring's.
    """
    now = time.time() if now is None else now
    if owner is None:
        if record_mtime is None:
            return None
        age_s = now - record_mtime
        return f"its record cannot be read and is {age_s:.0f} s old" if age_s > UNREADABLE_STALE_S else None
    if owner.host == socket.gethostname():
        if owner.is_this_process():
            return None
        here = booted_unix()
        if owner.booted_unix and here and abs(owner.booted_unix - here) > BOOT_SLACK_S:
            return "its host has restarted since"
        if not pid_alive(owner.pid):
            return f"its process {owner.pid} is no longer running"
        started = process_start_unix(owner.pid)
        if started is not None and owner.started_unix and started > owner.started_unix + _START_SLACK_S:
            return f"pid {owner.pid} now belongs to a process started after the lock"
        return None
    age_h = (now - owner.started_unix) / 3600.0
    if owner.started_unix and age_h > STALE_OTHER_HOST_HOURS:
        return f"it was taken on another host {age_h:.0f} h ago (more than {STALE_OTHER_HOST_HOURS:g} h)"
    return None


def _parse_record(data: bytes) -> Owner | None:
    try:
        d = json.loads(data.decode("utf-8"))
        return Owner.from_dict(d) if isinstance(d, dict) else None
    except (ValueError, KeyError, TypeError, RecursionError, OverflowError):
        return None


def _open_existing(path: Path) -> int | None:
    """``path`` opened read-only without blocking (a FIFO in its place never blocks); None if gone."""
    try:
        return os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        return None


def read_owner(path: str | Path) -> Owner | None:
    """The owner recorded in the lock file ``path``; None if there is none or it cannot be read
    (not a regular file, too large, not a record)."""
    fd = _open_existing(Path(path))
    if fd is None:
        return None
    try:
        return _record_of(fd)
    except OSError:
        return None
    finally:
        os.close(fd)


def _record_of(fd: int) -> Owner | None:
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_size > _RECORD_MAX_BYTES:
        return None
    return _parse_record(os.pread(fd, _RECORD_MAX_BYTES, 0))


def _try_flock(fd: int) -> bool | None:
    """Take the exclusive flock of ``fd`` without waiting: True if taken, False if another open file
    holds it, None where this file system has no working flock (the record alone decides there)."""
    if _fcntl is None:  # pragma: no cover - not POSIX
        return None
    try:
        _fcntl.flock(fd, _fcntl.LOCK_EX | _fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as e:
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return False
        return None  # ENOLCK, EOPNOTSUPP, EINVAL, EBADF (some network and FUSE file systems)
    return True


def _new_sibling(path: Path, kind: str) -> tuple[Path, int]:
    """A new, empty file beside ``path`` (``.NAME.HOST.PID.RANDOM.KIND``) and its open descriptor.

    Created with ``O_EXCL`` under a name no other writer uses: on a shared file system two hosts'
    writers may have the same pid, and a name made of the pid alone would let one truncate, link or
    delete the other's record."""
    host = "".join(c if c.isalnum() or c in "-_" else "_" for c in socket.gethostname()[:24]) or "host"
    flags = os.O_RDWR | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    while True:
        name = path.with_name(f".{path.name}.{host}.{os.getpid()}.{secrets.token_hex(4)}.{kind}")
        try:
            return name, os.open(name, flags, 0o644)
        except FileExistsError:
            continue


_HELD: dict[Path, int] = {}  # re-entrant locks this process holds → depth


class OutputLock:
    """The lock of one output (module docstring); a context manager, or :meth:`acquire` / :meth:`release`.

    ``path``: the lock file. Messages: a held lock is ``"{busy} ({holder}); {fix} (its lock: PATH)"``;
    ``subject`` names the output and ``by`` what writes it in the line for an unreadable lock;
    ``again`` is the line when this very process holds it already (default: the held line).
    ``reentrant``: a second acquire in the process that holds it passes through. ``wait_s``: how long
    to wait for a held lock before the error (0: fail at once). ``warn(line)`` says that a stale
    lock is taken over (default: a warning of this module's logger). ``flag``: the option that
    names the output, for the fix of a folder that cannot be written.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        subject: str,
        busy: str | None = None,
        fix: str = "wait for it to finish, or choose another --out",
        by: str = "uvilar command",
        again: str | None = None,
        reentrant: bool = False,
        wait_s: float = 0.0,
        warn: Callable[[str], None] | None = None,
        flag: str = "--out",
    ) -> None:
        self.path = Path(os.path.abspath(path))
        self.subject = subject
        self.busy = busy or f"{subject} is in use by another {by}"
        self.fix, self.by, self.again = fix, by, again
        self.reentrant, self.wait_s, self.flag = reentrant, wait_s, flag
        self.warn = warn or (lambda line: _log.warning("%s", line.removeprefix("warning: ")))
        self.owner: Owner | None = None
        self._fd: int | None = None
        self._passthrough = False

    # --- taking it ------------------------------------------------------------------------

    def acquire(self) -> Owner:
        """Take the lock (module docstring); returns this process's owner record."""
        if self.reentrant and self.path in _HELD:
            _HELD[self.path] += 1
            self._passthrough = True
            self.owner = Owner.me()
            return self.owner
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UvilarError(
                f"cannot create the folder {short(self.path.parent)} for {self.subject} ({e.strerror}); "
                f"choose another {self.flag}"
            ) from None
        deadline = time.monotonic() + max(0.0, self.wait_s)
        me = Owner.me()
        while True:
            try:
                created = self._create(me)
            except OSError as e:
                raise UvilarError(
                    f"cannot write the lock {short(self.path)} of {self.subject} ({e.strerror}); "
                    f"choose another {self.flag}"
                ) from None
            if created:
                break
            error = self._judge_existing(me)
            if error is None:
                continue  # the file went or was stale and moved away: create again
            if time.monotonic() >= deadline:
                raise error
            time.sleep(min(_POLL_S, max(0.0, deadline - time.monotonic())))
        self.owner = me
        if self.reentrant:
            _HELD[self.path] = 1
        return me

    def _create(self, me: Owner) -> bool:
        """Create the lock file holding ``me``, flock-locked, unless the name exists."""
        data = json.dumps(me.to_dict()).encode()
        linked = no_links = False
        tmp, fd = _new_sibling(self.path, "tmp")
        try:
            os.write(fd, data)
            os.fsync(fd)
            _try_flock(fd)  # ours alone: nobody else knows this file yet
            try:
                os.link(tmp, self.path)
                linked = True
            except FileExistsError:
                pass
            except OSError:  # no hard links here (some network or FUSE file systems)
                no_links = True
        finally:
            if not linked:
                os.close(fd)
            tmp.unlink(missing_ok=True)
        if linked:
            self._fd = fd
            return True
        return self._create_exclusive(data) if no_links else False

    def _create_exclusive(self, data: bytes) -> bool:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
        except FileExistsError:
            return False
        _try_flock(fd)
        os.write(fd, data)
        os.fsync(fd)
        self._fd = fd
        return True

    def _judge_existing(self, me: Owner) -> LockedError | None:
        """The lock file exists: the error to give if its owner may run, else None after moving a stale
        one away (or when the file has gone meanwhile)."""
        fd = _open_existing(self.path)
        if fd is None:
            return None
        try:
            st = os.fstat(fd)
            if stat.S_ISDIR(st.st_mode):
                raise UvilarError(
                    f"the lock {short(self.path)} of {self.subject} is a folder, not a lock file; "
                    "move it away and rerun"
                )
            owner = _record_of(fd)
            if owner is None and st.st_size == 0 and time.time() - st.st_mtime < 1.0:
                time.sleep(0.2)  # a writer without hard links, between creating its file and writing it
                owner = _record_of(fd)
            flock = _try_flock(fd) if stat.S_ISREG(st.st_mode) else None
            if flock:
                with contextlib.suppress(OSError):
                    _fcntl.flock(fd, _fcntl.LOCK_UN)
                try:  # a holder removes its file while holding the flock: ours may be a removed file
                    if os.lstat(self.path).st_ino != st.st_ino:
                        return None
                except FileNotFoundError:
                    return None
        finally:
            os.close(fd)
        if owner is not None and owner.is_this_process():
            return LockedError(self.again or self._held_line(owner))
        if flock is False:
            return LockedError(self._held_line(owner))
        reason = stale_reason(owner, record_mtime=st.st_mtime)
        if reason is None:
            if owner is None:
                return LockedError(
                    f"{self.subject} is locked by {short(self.path)}, which cannot be read; if no {self.by} of it "
                    f"is running, delete {short(self.path)} and rerun"
                )
            return LockedError(self._held_line(owner))
        return self._take_over(st.st_ino, owner, reason, me)

    def _held_line(self, owner: Owner | None) -> str:
        holder = owner.describe() if owner is not None else "its owner record is not written yet"
        return f"{self.busy} ({holder}); {self.fix} (its lock: {short(self.path)})"

    def _take_over(self, ino: int, owner: Owner | None, reason: str, me: Owner) -> LockedError | None:
        moved, fd = _new_sibling(self.path, "stale")
        os.close(fd)
        try:
            os.rename(self.path, moved)  # onto our own empty placeholder: no one else's file is replaced
        except FileNotFoundError:
            moved.unlink(missing_ok=True)
            return None  # another process took it over first: look again
        if os.lstat(moved).st_ino != ino:  # the name changed hands meanwhile: that is someone's fresh lock
            with contextlib.suppress(OSError):
                os.link(moved, self.path)
            moved.unlink(missing_ok=True)
            return LockedError(f"another writer of {self.subject} just started; {self.fix}")
        moved.unlink(missing_ok=True)
        who = owner.describe() if owner is not None else short(self.path)
        self.warn(f"warning: taking over the lock of {self.subject} from {who}: {reason}")
        return None

    # --- giving it back -------------------------------------------------------------------

    def release(self, at: str | Path | None = None) -> None:
        """Give the lock back: its file is removed (found at ``at`` when the folder that holds it was
        renamed meanwhile) if it is still this lock's, then closed, which releases the flock."""
        if self._passthrough:
            _HELD[self.path] -= 1
            self._passthrough = False
            return
        if self._fd is None:
            return
        path = Path(at) if at is not None else self.path
        try:
            if os.lstat(path).st_ino == os.fstat(self._fd).st_ino:
                path.unlink()  # while still holding the flock: a waiter re-checks the name
        except FileNotFoundError:
            pass
        finally:
            os.close(self._fd)
            self._fd = None
            _HELD.pop(self.path, None)

    @property
    def reentered(self) -> bool:
        """Whether this acquire passed through a re-entrant lock this process already held."""
        return self._passthrough

    def __enter__(self) -> OutputLock:
        self.acquire()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()


# --- replacing an output ------------------------------------------------------------------


@contextmanager
def staged_dir(
    out: str | Path, check: Callable[[Path], None] | None = None, staging: str | Path | None = None
) -> Iterator[Path]:
    """A hidden folder beside ``out`` to write the new output into; when the block ends without an
    error its files are fsynced, ``check(out)`` runs again (something may have appeared meanwhile)
    and it takes ``out``'s place (:func:`uvilar.io.move_into_place`). On an error or Ctrl-C it is
    removed and ``out`` stays as it was. ``staging``: its path (default ``.NAME.HOST.PID-XXXX.partial``,
    and the ones a killed writer on this host left are removed first); it must be in ``out``'s folder."""
    dest = Path(out)
    dest.parent.mkdir(parents=True, exist_ok=True)
    if staging is None:
        _clear_dead_staging(dest)
        tmp = Path(
            tempfile.mkdtemp(prefix=f"{_staging_prefix(dest)}{os.getpid()}-", suffix=".partial", dir=dest.parent)
        )
    else:
        tmp = Path(staging)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
    try:
        yield tmp
        sync_tree(tmp)
        if check is not None:
            check(dest)
        move_into_place(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _staging_prefix(dest: Path) -> str:
    """``.NAME.HOST.``: a staging folder names its writer's host and pid (``.NAME.HOST.PID-XXXX.partial``)."""
    host = "".join(c if c.isalnum() or c in "-_" else "_" for c in socket.gethostname()) or "host"
    return f".{dest.name}.{host}."


def _clear_dead_staging(dest: Path) -> None:
    """Remove the staging folders of ``dest`` that a killed writer on this host left (its pid is gone);
    another host's, or a live writer's, are never touched."""
    pattern = re.compile(rf"^{re.escape(_staging_prefix(dest))}(\d+)-[^/]*\.partial$")
    with contextlib.suppress(OSError):
        for p in dest.parent.iterdir():
            m = pattern.match(p.name)
            if m is None or not left_by_dead_writer(int(m.group(1)), p):
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)


def left_by_dead_writer(pid: int, path: Path) -> bool:
    """Whether ``path`` (a staging folder or file whose name carries its writer's ``pid``, on this host)
    was left by a writer that is gone: ``pid`` does not run, or it is this process's own pid but
    ``path`` was last changed before this process started (an earlier process with the same pid,
    e.g. pid 1 of a restarted container)."""
    if pid != os.getpid():
        return not pid_alive(pid)
    started = process_start_unix(pid)
    try:
        changed = os.lstat(path).st_mtime
    except OSError:
        return False
    return started is not None and changed < started - _START_SLACK_S


def replace_dir(out: str | Path, fill: Callable[[Path], None], check: Callable[[Path], None] | None = None) -> Path:
    """Write the folder ``out`` safely: ``fill(tmp)`` writes it into a staged sibling (:func:`staged_dir`),
    ``check(out)`` refuses what may not be replaced; returns ``out``."""
    with staged_dir(out, check) as tmp:
        fill(tmp)
    return Path(out)


def file_above(path: str | Path) -> Path | None:
    """The nearest existing path above ``path`` when it is not a folder (nothing could be created
    under it: ``file.txt/out``, or a dangling link); None when the nearest existing one is a folder."""
    for above in Path(path).parents:
        if above.exists() or above.is_symlink():
            return None if above.is_dir() else above
    return None


def is_within(inner: str | Path, outer: str | Path) -> bool:
    """Whether ``inner`` is ``outer`` or lies inside it (as written: resolve first where links matter)."""
    a, b = Path(inner), Path(outer)
    return a == b or b in a.parents
