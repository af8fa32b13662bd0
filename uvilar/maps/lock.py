"""The lock of a map build folder (``OUT.partial/lock.json``): the compatibility surface of
:class:`uvilar.outputs.OutputLock` for :mod:`uvilar.maps.build`.

A build holds ``OUT.partial/lock.json`` — its owner record (pid, host, boot time, start time,
command) and a ``flock`` on it — from before it reads or clears anything in the folder until the
finished store is moved into place; of two builds started at once exactly one gets it, the other
fails at once with a line naming the owner. The record moves with the folder when the finished
store is renamed out of it (:func:`release` takes the folder it is in now).

Staleness (a dead build's lock is taken over with a warning line) follows the one rule of
:func:`uvilar.outputs.stale_reason`. New code uses :mod:`uvilar.outputs` directly; the names here
stay for the callers that have them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from uvilar.outputs import STALE_OTHER_HOST_HOURS, LockedError, OutputLock, Owner, read_owner, stale_reason

__all__ = ["LOCK_NAME", "STALE_AFTER_HOURS", "LockedError", "Owner", "acquire", "read_owner", "release", "stale_reason"]

LOCK_NAME = "lock.json"
STALE_AFTER_HOURS = STALE_OTHER_HOST_HOURS

_HELD: dict[Owner, OutputLock] = {}  # the build locks this process holds, by their owner record


def acquire(folder: Path, what: str, warn: Callable[[str], None] | None = None) -> Owner:
    """Lock ``folder`` (created if missing) for this process; returns the owner record.

    ``what`` names the output for messages (``--out s.zarr``). A live owner is a
    :class:`LockedError`; a stale one is taken over, and ``warn(line)`` (default: a warning of
    :mod:`uvilar.outputs`' logger) says so.
    """
    folder.mkdir(parents=True, exist_ok=True)
    held = OutputLock(
        folder / LOCK_NAME,
        subject=what,
        busy=f"another build of {what} is running",
        fix="wait for it to finish, or stop it and rerun",
        by="build",
        again=f"{what} is already being built by this process; build each --out once at a time",
        warn=warn,
    )
    owner = held.acquire()
    _HELD[owner] = held
    return owner


def release(folder: Path, owner: Owner) -> None:
    """Remove the lock of ``folder`` if ``owner`` still holds it (never someone else's); ``folder``
    may be the build folder renamed since it was locked."""
    held = _HELD.pop(owner, None)
    if held is not None:
        held.release(at=folder / LOCK_NAME)
        return
    lock_file = folder / LOCK_NAME
    if read_owner(lock_file) == owner:  # a record of this process without its lock object
        lock_file.unlink(missing_ok=True)
