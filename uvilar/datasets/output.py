"""Where a sample set is written: ``--out`` checked before any work starts, and the atomic swap.

``--overwrite`` replaces only what this tool wrote: a folder whose ``manifest.json`` has the
sample-set format (:data:`FORMAT`). It never deletes a foreign folder,
a regular file, or a folder that holds an input of the same command (the table and its
images, a store, the data root): such an ``--out`` is refused with one line that says so.

Replacement is atomic for readers: the new set is written to a hidden sibling and swapped in by
:func:`uvilar.io.move_into_place` (in one step where the kernel can; else the old one is renamed
away, the new one renamed into place — the old one put back if that fails), the old one deleted
last.

One writer at a time: :func:`output_lock` holds ``.OUT.lock`` beside the set (an owner record and
its flock, :class:`uvilar.outputs.OutputLock`) while a command prepares or simulates it; a second
writer of the same ``--out`` fails at once. A lock whose owner is gone is stale and taken over by the
one rule of :func:`uvilar.outputs.stale_reason`; one from another host is reported with the file to
remove. The writer that takes the lock clears what a killed one left (its staging folders; the set
it had renamed away, put back if the kill came before the new one was in place).

This module is the compatibility surface of :mod:`uvilar.outputs` for sample sets: its names and
signatures stay for their callers; the lock and the staleness rule live there.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from uvilar.errors import UvilarError
from uvilar.outputs import UNREADABLE_STALE_S, OutputLock, file_above, is_within, left_by_dead_writer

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
    above = file_above(out)
    if above is not None:
        raise UvilarError(
            f"{flag} {path} is under {above}, which is a regular file, not a folder; choose a {flag} path in a folder"
        )
    return out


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
        if any(is_within(c, w) for c in candidates for w in where):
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
        if out != where and is_within(out, where):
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
                if is_within(candidate, out) or is_within(candidate, real_out):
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


UNREADABLE_LOCK_STALE_S = UNREADABLE_STALE_S  # a lock file without a readable owner this old is a crash's leftover


def _recover_leftovers(out: Path) -> None:
    """Under the lock: what a killed writer of ``out`` left beside it (its pid is gone). Staging
    folders are deleted; a set it had renamed away to replace it is put back when ``out`` is
    missing (the kill fell between the two renames), else deleted."""
    pattern = re.compile(rf"^\.{re.escape(out.name)}\.(tmp|images|set|old)-(\d+)$")
    for p in sorted(out.parent.iterdir()) if out.parent.is_dir() else []:
        m = pattern.match(p.name)
        if m is None or not left_by_dead_writer(int(m.group(2)), p) or not p.is_dir():
            continue
        if m.group(1) == "old" and not out.exists() and is_sample_set(p):
            p.rename(out)
        else:
            shutil.rmtree(p, ignore_errors=True)


@contextmanager
def output_lock(out: Path) -> Iterator[None]:
    """Hold the write lock of the sample set ``out`` (module docstring; :class:`uvilar.outputs.OutputLock`,
    re-entrant in the process that holds it); a UvilarError naming the owner when another live process
    holds it."""
    out = Path(os.path.abspath(out))
    lock = out.parent / f".{out.name}.lock"
    held = OutputLock(
        lock,
        subject=f"sample set {out}",
        busy=f"sample set {out} is being written by another uvilar",
        fix=f"wait for it to finish, or remove {lock} if that process is gone",
        by="uvilar writing it",
        reentrant=True,
    )
    with held:
        if not held.reentered:
            _recover_leftovers(out)
        yield
