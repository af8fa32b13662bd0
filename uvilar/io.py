"""File-system helpers every stage shares: atomic writes of files and folders, file digests.

* :func:`atomic_file` / :func:`write_text_atomic` / :func:`write_bytes_atomic` — a file is
  written under a temporary name beside it (``.NAME.tmp``, same folder, so same file system)
  and renamed onto its name (:func:`os.replace`, atomic on POSIX): a reader sees the old file
  or the new one, never half of one, and an interrupted write leaves no temporary file behind.
* :func:`move_into_place` — a finished folder takes the place of ``out``; an existing ``out``
  is swapped out in one step (Linux ``renameat2``) or renamed away first, and deleted last.
* :func:`file_sha256` — the hex sha256 of a file's bytes, read in chunks.
"""

from __future__ import annotations

import ctypes
import errno
import hashlib
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def temporary_name(path: str | Path) -> Path:
    """The temporary file :func:`atomic_file` writes ``path`` under: ``.NAME.tmp`` beside it."""
    p = Path(path)
    return p.with_name(f".{p.name}.tmp")


@contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write into; when the block ends without an error it is
    renamed onto ``path``, otherwise removed. Missing parent folders are made. A writer that picks
    its format by the file suffix (``savefig``) must be told the format: the suffix is ``.tmp``."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(out)
    try:
        yield tmp
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_file`); returns the path."""
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_file`); returns the path."""
    with atomic_file(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2); False where the call is unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):  # not on this kernel / file system
        return False
    raise OSError(err, os.strerror(err), str(a))


def move_into_place(staged: str | Path, out: str | Path) -> None:
    """Move the finished folder ``staged`` to ``out`` (both in one folder), replacing an existing
    ``out`` that the caller has checked may be replaced: swapped out in one step where the kernel
    can (``renameat2``), else renamed away first — and renamed back if the move fails — and deleted
    only after the new folder is in place."""
    staged, out = Path(staged), Path(out)
    if not os.path.lexists(out):
        os.replace(staged, out)
        return
    if out.is_dir() and not out.is_symlink() and not any(out.iterdir()):
        out.rmdir()
        os.replace(staged, out)
        return
    if _exchange(staged, out):
        shutil.rmtree(staged, ignore_errors=True)  # now the old folder
        return
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    _remove(old)  # a crashed earlier swap's leftover
    os.replace(out, old)
    try:
        os.replace(staged, out)
    except BaseException:
        os.replace(old, out)
        raise
    _remove(old, ignore_errors=True)


def _remove(path: Path, ignore_errors: bool = False) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=ignore_errors)
    elif os.path.lexists(path):
        try:
            path.unlink()
        except OSError:
            if not ignore_errors:
                raise


def file_sha256(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """The hex sha256 of the file at ``path``, read ``chunk_bytes`` at a time."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk_bytes):
            h.update(block)
    return h.hexdigest()
