"""Where a build may write: output paths checked before any work, replaced only when ours.

``--force`` replaces only a tile store this tool wrote — a folder whose ``zarr.json`` holds
uvilar's metadata and which holds nothing but a store's entries — and never an input of
the build, a file, or a folder with anything else in it. Replacement is atomic: the new
store is built beside the old one and swapped in with one ``renameat2(RENAME_EXCHANGE)``
(Linux; two renames elsewhere), then the old one is deleted.

This module is the compatibility surface of :mod:`uvilar.outputs` for tile stores: it says what a
store of ours is (what ``--force`` may replace); the lock (:mod:`uvilar.maps.lock`), the path checks
and the swap come from :mod:`uvilar.outputs` and :mod:`uvilar.io`.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable
from pathlib import Path

from uvilar.errors import UvilarError
from uvilar.maps.lock import LOCK_NAME
from uvilar.maps.metadata import StoreMetadata, read_metadata
from uvilar.outputs import file_above, is_within

# what a store folder holds: group metadata and the arrays of format 1 and 2
STORE_ENTRIES = frozenset({"zarr.json", "coverage", "coverage_2x", "coverage_4x", "overview"})


def check_out_parent(out: Path, flag: str = "--out") -> None:
    """Create the folder ``out`` goes in, or raise a one-line error naming the fix: a parent
    that is a regular file, cannot be created, or is not writable."""
    parent = out.parent
    blocker = file_above(out)
    if blocker is not None:
        raise UvilarError(f"{flag} {out} lies under {blocker}, which is a file, not a folder; choose another {flag}")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UvilarError(f"cannot create output folder {parent}: {e.strerror}; choose another {flag}") from None
    if not os.access(parent, os.W_OK):
        raise UvilarError(f"output folder {parent} is not writable; choose another {flag}")


def is_uvilar_store(path: Path) -> bool:
    """True if ``path`` is a folder with uvilar tile-store metadata (complete or not)."""
    try:
        doc = json.loads((path / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    attrs = doc.get("attributes") if isinstance(doc, dict) else None
    meta = attrs.get("uvilar") if isinstance(attrs, dict) else None
    return isinstance(meta, dict) and "format_version" in meta


def foreign_entries(path: Path) -> list[str]:
    """The names in store folder ``path`` that no tile store writes (a user's files)."""
    return sorted(p.name for p in path.iterdir() if p.name not in STORE_ENTRIES)


def check_not_input(out: Path, inputs: Iterable[Path], flag: str = "--out") -> None:
    """Raise if ``out`` is an input of the build or a folder holding one."""
    real_out = out.resolve()
    for src in inputs:
        real_src = Path(src).resolve()
        if is_within(real_src, real_out):
            what = "is" if real_src == real_out else f"holds {real_src.name}, which is"
            raise UvilarError(
                f"{flag} {out} {what} an input of this build; choose another {flag} (a build never replaces its input)"
            )


def check_outside_inputs(out: Path, inputs: Iterable[Path], flag: str = "--out") -> None:
    """Raise if ``out`` is an input (a store, an extract) or lies inside one: an output never lands
    on what it was made from (a picture written into a store would make it a store uvilar did not
    write)."""
    real_out = out.resolve()
    for src in inputs:
        real_src = Path(src).resolve()
        if is_within(real_out, real_src):
            where = "is" if real_out == real_src else "is inside"
            raise UvilarError(f"{flag} {out} {where} the input {src}; write it outside the store and the inputs")


def check_replaceable(out: Path, inputs: Iterable[Path], flag: str = "--out") -> None:
    """Raise unless ``out`` may be written or replaced by a build: not an input of it (nor a
    folder holding one), and, if it exists, an empty folder or a store of ours with nothing
    of anyone else's inside."""
    check_not_input(out, inputs, flag)
    if not out.exists() and not out.is_symlink():
        return
    if out.is_symlink() or not out.is_dir():
        what = "a symbolic link" if out.is_symlink() else "a file"
        raise UvilarError(
            f"{flag} {out} is {what}, not a tile store; --force replaces only stores uvilar "
            f"built: choose another {flag}"
        )
    if not any(out.iterdir()):
        return
    if not is_uvilar_store(out):
        sample = ", ".join(sorted(p.name for p in out.iterdir())[:3])
        raise UvilarError(
            f"{flag} {out} is a folder that is not a uvilar tile store (it holds {sample}); "
            f"--force replaces only stores uvilar built: choose another {flag}"
        )
    extra = foreign_entries(out)
    if extra:
        raise UvilarError(
            f"{flag} {out} is a tile store that also holds {', '.join(extra[:3])}, which no "
            f"build wrote; move those out of it or choose another {flag}"
        )


def reusable_store(out: Path, key: str, force: bool, inputs: list[Path]) -> StoreMetadata | None:
    """The metadata of the store at ``out`` if it is the one this build would make (and not
    ``force``); None if there is nothing at ``out`` or, with ``force``, it may be replaced (a
    store uvilar wrote); else an error that says why."""
    if not out.is_symlink() and (not out.exists() or (out.is_dir() and not any(out.iterdir()))):
        return None
    try:
        existing = read_metadata(out)
    except UvilarError:
        existing = None
    if existing is not None and existing.options.get("build_key") == key and not force:
        return existing
    check_replaceable(out, inputs)
    if not force:
        why = "was built from other input or options" if existing else "is an incomplete uvilar store"
        raise UvilarError(f"{out} already exists and {why}; pass --force to rebuild it or choose another --out")
    return None


# what a build folder holds besides a store's entries
_PARTIAL_ENTRIES = STORE_ENTRIES | {LOCK_NAME, "build.json", "_spill", "_done"}


def check_build_folder(partial: Path) -> None:
    """Raise unless ``partial`` is absent or holds only what a build writes there."""
    if partial.exists() and not partial.is_dir():
        raise UvilarError(f"build folder {partial} is a file, not a folder; move it away (or choose another --out)")
    if not partial.is_dir():
        return
    extra = sorted(
        p.name
        for p in partial.iterdir()
        if p.name not in _PARTIAL_ENTRIES and not p.name.lstrip(".").startswith(LOCK_NAME + ".")
    )
    if extra:
        raise UvilarError(
            f"build folder {partial} holds {', '.join(extra[:3])}, which no build wrote; "
            "move it away (or choose another --out)"
        )


def clear_build_folder(partial: Path) -> None:
    """Empty a build folder of an old or other build, keeping this build's lock."""
    for p in partial.iterdir():
        if p.name == LOCK_NAME:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
