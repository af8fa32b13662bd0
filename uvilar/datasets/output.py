"""Where a sample set is written: ``--out`` checked before any work starts, and the atomic swap.

``--overwrite`` replaces only what this tool wrote: a folder whose ``manifest.json`` has the
sample-set format (:data:`FORMAT`). It never deletes a foreign folder,
a regular file, or a folder that holds an input of the same command (the table and its
images, a store, the data root): such an ``--out`` is refused with one line that says so.

Replacement is atomic for readers: the new set is written to a hidden sibling and swapped in by
:func:`uvilar.io.move_into_place` (in one step where the kernel can; else the old one is renamed
away, the new one renamed into place — the old one put back if that fails), the old one deleted
last.

One writer at a time: :func:`output_lock` holds ``.OUT.lock`` beside the set (its owner's pid,
host and start time) while a command prepares or simulates it; a second writer of the same
``--out`` fails at once. A lock whose owner is gone (same host, pid not running) is stale and
taken over; one from another host is reported with the file to remove. The writer that takes
the lock clears what a killed one left (its staging folders; the set it had renamed away, put
back if the kill came before the new one was in place).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

from uvilar.errors import UvilarError
from uvilar.io import read_input_text

FORMAT = "uvilar-sample-set"
MANIFEST = "manifest.json"


def is_sample_set(path: str | Path) -> bool:
    """True when ``path`` is a folder whose ``manifest.json`` says it is a uvilar sample set."""
    mf = Path(path) / MANIFEST
    if Path(path).is_symlink() or not mf.is_file():
        return False
    try:
        manifest = json.loads(mf.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(manifest, dict) and manifest.get("format") == FORMAT


def check_parent(path: str | Path, flag: str) -> Path:
    """``path`` as an absolute path; a UvilarError when a folder above it is a regular file
    (it could never be created there)."""
    out = Path(os.path.abspath(path))
    for above in out.parents:
        if above.exists():
            if not above.is_dir():
                raise UvilarError(
                    f"{flag} {path} is under {above}, which is a regular file, not a folder; "
                    f"choose a {flag} path in a folder"
                )
            break
    return out


def _within(inner: Path, outer: Path) -> bool:
    return inner == outer or outer in inner.parents


def check_file_output(path: str | Path, flag: str, inputs: Iterable[tuple[str, str | Path]]) -> Path:
    """``path`` (a file a command writes: ``--plot``, ``--out`` of a figure) as an absolute path; a
    UvilarError when it is, or lies inside, one of ``inputs`` ((what, path): the sample set, its data
    root, a store, an image), so an output never overwrites what it was made from. Checked as
    written and with symbolic links followed."""
    out = check_parent(path, flag)
    if out.is_dir():
        raise UvilarError(f"{flag} {path} is a folder; pass the path of a file to write")
    candidates = {out, Path(os.path.realpath(out))}
    for what, given in inputs:
        where = {Path(os.path.abspath(given)), Path(os.path.realpath(given))}
        if any(_within(c, w) for c in candidates for w in where):
            raise UvilarError(
                f"{flag} {path} lies inside {what} {given}, an input of this command; choose a {flag} path outside it"
            )
    return out


def check_set_output(
    out: str | Path, *, overwrite: bool, inputs: Iterable[str | Path] = (), stores: Iterable[str | Path] = ()
) -> Path:
    """Refuse an ``--out`` that cannot take a new sample set (module docstring); returns it absolute.

    ``inputs``: every path the command reads (files or folders); with ``overwrite``, an existing
    ``out`` that equals or contains one of them is refused, as replacing it would delete it.
    ``stores``: tile stores read; a set is never written inside one (it would change the store).
    """
    given = out
    out = check_parent(out, "--out")
    for store in stores:
        where = Path(os.path.abspath(store))
        if out != where and _within(out, where):
            raise UvilarError(f"--out {given} is inside the tile store {store}; choose an --out outside the store")
    if not out.exists() and not out.is_symlink():
        return out
    if out.is_symlink():
        raise UvilarError(
            f"--out {given} is a symbolic link; pass the folder it points to ({os.path.realpath(out)}) or another --out"
        )
    if not out.is_dir():
        raise UvilarError(
            f"--out {given} is a regular file, not a sample set; choose another --out "
            "(--overwrite never deletes files it did not write)"
        )
    if overwrite:
        real_out = Path(os.path.realpath(out))
        for item in inputs:
            for candidate in {Path(os.path.abspath(item)), Path(os.path.realpath(item))}:
                if _within(candidate, out) or _within(candidate, real_out):
                    raise UvilarError(
                        f"--out {given} holds an input of this command ({item}); --overwrite would "
                        "delete it: choose an --out outside the inputs"
                    )
    if not is_sample_set(out):
        raise UvilarError(
            f"--out {given} exists and is not a sample set (no {MANIFEST} of format {FORMAT!r}); "
            "choose another --out: --overwrite replaces only a sample set uvilar wrote"
        )
    if not overwrite:
        raise UvilarError(f"sample set {given} already exists; pass --overwrite to replace it")
    return out


_HELD: set[Path] = set()  # the outputs this process holds the lock of (the lock is re-entrant)
UNREADABLE_LOCK_STALE_S = 30.0  # a lock file without a readable owner this old is a crash's leftover


def _lock_owner(lock: Path) -> dict[str, object] | None:
    try:  # a FIFO or a huge file in the lock's place is no owner (and is not waited on)
        owner = json.loads(read_input_text(lock, "text", "lock file"))
    except (UvilarError, json.JSONDecodeError, RecursionError):
        return None
    return owner if isinstance(owner, dict) else None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _stale(lock: Path, owner: dict[str, object] | None) -> bool:
    if owner is None:
        try:
            return time.time() - lock.stat().st_mtime > UNREADABLE_LOCK_STALE_S
        except FileNotFoundError:
            return True
    if owner.get("host") != socket.gethostname():
        return False
    try:
        return not _pid_alive(int(str(owner.get("pid"))))
    except ValueError:
        return False


def _recover_leftovers(out: Path) -> None:
    """Under the lock: what a killed writer of ``out`` left beside it (its pid is gone). Staging
    folders are deleted; a set it had renamed away to replace it is put back when ``out`` is
    missing (the kill fell between the two renames), else deleted."""
    pattern = re.compile(rf"^\.{re.escape(out.name)}\.(tmp|images|set|old)-(\d+)$")
    for p in sorted(out.parent.iterdir()) if out.parent.is_dir() else []:
        m = pattern.match(p.name)
        if m is None or int(m.group(2)) == os.getpid() or _pid_alive(int(m.group(2))) or not p.is_dir():
            continue
        if m.group(1) == "old" and not out.exists() and is_sample_set(p):
            p.rename(out)
        else:
            shutil.rmtree(p, ignore_errors=True)


@contextmanager
def output_lock(out: Path) -> Iterator[None]:
    """Hold the write lock of the sample set ``out`` (module docstring); a UvilarError naming the
    owner when another live process holds it."""
    out = Path(os.path.abspath(out))
    if out in _HELD:
        yield
        return
    lock = out.parent / f".{out.name}.lock"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UvilarError(
            f"cannot create the folder {out.parent} for --out ({e.strerror}); choose another --out"
        ) from e
    owner_record = json.dumps(
        {"pid": os.getpid(), "host": socket.gethostname(), "started": datetime.now(UTC).isoformat(timespec="seconds")}
    )
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _lock_owner(lock)
            if _stale(lock, owner):
                lock.unlink(missing_ok=True)
                continue
            who = (
                "another process"
                if owner is None
                else f"pid {owner.get('pid')} on {owner.get('host')} since {owner.get('started')}"
            )
            raise UvilarError(
                f"sample set {out} is being written by another uvilar ({who}); wait for it to "
                f"finish, or remove {lock} if that process is gone"
            ) from None
        except OSError as e:
            raise UvilarError(f"cannot write beside --out {out} ({e.strerror}: {lock}); choose another --out") from e
        with os.fdopen(fd, "w") as f:
            f.write(owner_record)
        break
    else:
        raise UvilarError(f"could not take the lock {lock} of sample set {out}; remove it and run again")
    _HELD.add(out)
    try:
        _recover_leftovers(out)
        yield
    finally:
        _HELD.discard(out)
        lock.unlink(missing_ok=True)
