"""File-system helpers every stage shares: atomic writes of files and folders, file digests.

* :func:`atomic_file` / :func:`write_text_atomic` / :func:`write_bytes_atomic` /
  :func:`write_json_atomic` — a file is written under a temporary name beside it (``.NAME.tmp``,
  same folder, so same file system) and renamed onto its name (:func:`os.replace`, atomic on POSIX)
  after its bytes are fsynced (and the folder after the rename), so a power cut leaves the old file
  or the whole new one, never an empty one: a reader sees the old file or the new one, never half
  of one, and an interrupted write leaves no temporary file behind. Every file uvilar writes outside
  a staged folder goes through them (locks and output folders: :mod:`uvilar.outputs`).
* :func:`move_into_place` — a finished folder takes the place of ``out``; an existing ``out``
  is swapped out in one step (Linux ``renameat2``) or renamed away first, and deleted last; the
  folder that holds them is fsynced after the rename. :func:`sync_tree` fsyncs a staged folder's
  files and folders before it is moved in (:func:`uvilar.outputs.staged_dir` does both).
* :func:`file_sha256` — the hex sha256 of a file's bytes, read in chunks.
* :func:`open_input` / :func:`read_input_bytes` / :func:`read_input_text` — a file given to uvilar
  as an input (a set's image, table, manifest, a run file, a checkpoint) is opened only when it
  is a regular file (a FIFO, a device or a folder is refused at once, without blocking on it) no
  larger than the bound of its kind (:data:`MAX_BYTES`).
* :func:`read_image` / :func:`write_image` — images read and written through bytes
  (``np.fromfile``-like + ``cv2.imdecode``, ``cv2.imencode`` + a file write): a path with any
  bytes works, none is handed to OpenCV.
* :func:`short` — a value as at most a few hundred characters, for error messages.
"""

from __future__ import annotations

import ctypes
import errno
import hashlib
import os
import reprlib
import shutil
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from uvilar.errors import UvilarError

if TYPE_CHECKING:
    from numpy.typing import NDArray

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
        _fsync(tmp)  # the bytes on disk before the name points at them: a power cut never leaves an empty file
        os.replace(tmp, out)
        _fsync(out.parent)  # and the rename itself
    finally:
        tmp.unlink(missing_ok=True)


def _fsync(path: Path) -> None:
    """Flush a file's (or a folder's entries') data to the disk; a file system that cannot is left as it is."""
    try:
        fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if path.is_dir() else 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # e.g. a folder on a file system without directory fsync
        pass
    finally:
        os.close(fd)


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


def write_json_atomic(path: str | Path, value: Any, indent: int | None = 1, allow_nan: bool = True) -> Path:
    """Write ``value`` as JSON (with ``indent``, a final newline) to ``path`` atomically; returns the path."""
    import json

    return write_text_atomic(path, json.dumps(value, indent=indent, allow_nan=allow_nan) + "\n")


def sync_tree(path: str | Path) -> None:
    """fsync every regular file and folder under ``path`` (and ``path``), deepest first, so that a
    staged folder is on disk before it is renamed into place; symbolic links are not followed."""
    root = Path(path)
    for folder, _, files in os.walk(root, topdown=False):
        for name in files:
            p = Path(folder, name)
            if p.is_file() and not p.is_symlink():
                _fsync(p)
        _fsync(Path(folder))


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
        _fsync(out.parent)
        return
    if out.is_dir() and not out.is_symlink() and not any(out.iterdir()):
        out.rmdir()
        os.replace(staged, out)
        _fsync(out.parent)
        return
    if _exchange(staged, out):
        _fsync(out.parent)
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
    _fsync(out.parent)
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


# the largest input file of each kind uvilar reads (bytes): far above any real one, far below what
# would exhaust memory or time (a shared file cannot make uvilar read without end)
MAX_BYTES: dict[str, int] = {
    "image": 256 << 20,
    "json": 64 << 20,  # a manifest, meta.json, a JSON table
    "jsonl": 4 << 30,  # samples.jsonl, predictions.jsonl
    "table": 1 << 30,  # a custom CSV / JSON / JSONL table
    "yaml": 4 << 20,  # a run file
    "text": 64 << 20,  # a calibration, timestamps or split file, a lock
    "checkpoint": 16 << 30,
}
MESSAGE_VALUE_CHARS = 200


def _bounded_repr() -> reprlib.Repr:
    r = reprlib.Repr()
    r.maxlevel, r.maxdict, r.maxlist, r.maxtuple, r.maxset = 3, 6, 6, 6, 6
    r.maxstring = r.maxother = r.maxlong = MESSAGE_VALUE_CHARS
    return r


_REPR = _bounded_repr()


def short(value: Any, limit: int = MESSAGE_VALUE_CHARS) -> str:
    """Text of ``value`` for an error message: at most ``limit`` characters, on one line. Strings, paths
    and exceptions as their text; other values as a bounded ``repr`` (a few items, a few levels: a
    nested or self-sharing value is never walked whole)."""
    raw = str(value) if isinstance(value, (str, os.PathLike, BaseException)) else _REPR.repr(value)
    text = " ".join(raw[: 4 * limit].split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def brief(value: Any, limit: int = MESSAGE_VALUE_CHARS) -> str:
    """:func:`short` of ``repr(value)`` (strings quoted) for a message that shows a bad value."""
    return short(value if not isinstance(value, str) else _REPR.repr(value), limit)


def _human(n: int) -> str:
    return f"{n} bytes" if n < 1 << 20 else f"{n / 2**20:.0f} MiB"


def _kind_of(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "folder"),
        (stat.S_ISFIFO, "FIFO (named pipe)"),
        (stat.S_ISCHR, "character device"),
        (stat.S_ISBLK, "block device"),
        (stat.S_ISSOCK, "socket"),
    ):
        if test(mode):
            return name
    return "special file"


def open_input(path: str | Path, kind: str, what: str = "input") -> IO[bytes]:
    """``path`` opened for reading in binary, when it is a regular file of at most ``MAX_BYTES[kind]``
    bytes; else a one-line :class:`UvilarError` naming ``what``, the path and the fix. A FIFO is
    refused without waiting for a writer (the file is opened non-blocking, then checked)."""
    limit = MAX_BYTES[kind]
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except IsADirectoryError:
        raise UvilarError(f"{what} {short(path)} is a folder, not a file; pass a regular file") from None
    except FileNotFoundError:
        raise UvilarError(f"{what} {short(path)} does not exist; check the path") from None
    except OSError as e:
        raise UvilarError(f"cannot read {what} {short(path)} ({e.strerror}); check the path") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise UvilarError(
                f"{what} {short(path)} is a {_kind_of(st.st_mode)}, not a regular file; "
                "uvilar reads inputs only from regular files"
            )
        if st.st_size > limit:
            raise UvilarError(
                f"{what} {short(path)} is {_human(st.st_size)}, more than the {_human(limit)} a {kind} "
                "file may have; check that it is the right file"
            )
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_input_bytes(path: str | Path, kind: str, what: str = "input") -> bytes:
    """The bytes of an input file (:func:`open_input`); at most ``MAX_BYTES[kind]`` are read even if
    the file grows while it is read."""
    limit = MAX_BYTES[kind]
    with open_input(path, kind, what) as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise UvilarError(
            f"{what} {short(path)} grew past the {_human(limit)} a {kind} file may have "
            "while it was read; check that it is the right file"
        )
    return data


def read_input_text(path: str | Path, kind: str, what: str = "input") -> str:
    """The UTF-8 text of an input file (:func:`read_input_bytes`); a :class:`UvilarError` if it is not UTF-8."""
    data = read_input_bytes(path, kind, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise UvilarError(f"{what} {short(path)} is not UTF-8 text (byte {e.start}); save it as UTF-8") from None


def read_image(path: str | Path, flags: int | None = None, what: str = "image") -> NDArray[Any] | None:
    """The image at ``path`` decoded by OpenCV (BGR, ``cv2.IMREAD_COLOR`` unless ``flags``), None when
    its bytes are not an image OpenCV decodes; a :class:`UvilarError` when the path is not a regular
    file of at most ``MAX_BYTES["image"]``. The bytes are read here, so any path works."""
    import cv2
    import numpy as np

    data = read_input_bytes(path, "image", what)
    if not data:
        return None
    try:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR if flags is None else flags)
    except cv2.error:
        return None
    return None if img is None or img.size == 0 else np.asarray(img)


def write_image(path: str | Path, image: NDArray[Any], ext: str | None = None, params: list[int] | None = None) -> Path:
    """Encode ``image`` (BGR) by the suffix of ``path`` (or ``ext``, e.g. ``".png"``) and write it atomically
    (:func:`write_bytes_atomic`); any path works, none is handed to OpenCV."""
    import cv2

    suffix = ext or Path(path).suffix or ".png"
    ok, buf = cv2.imencode(suffix, image, params or [])
    if not ok:
        raise UvilarError(f"cannot encode an image as {suffix} for {short(path)}; use a .png or .jpg path")
    return write_bytes_atomic(path, buf.tobytes())


MAX_JSON_DEPTH = 64  # nesting of any JSON uvilar reads (sets, predictions, meta): real files use < 10


def json_depth_exceeds(value: Any, limit: int = MAX_JSON_DEPTH) -> bool:
    """Whether parsed JSON / YAML ``value`` nests lists and mappings deeper than ``limit`` (iterative)."""
    stack: list[tuple[Any, int]] = [(value, 1)]
    seen: set[int] = set()
    while stack:
        v, depth = stack.pop()
        if isinstance(v, (dict, list, tuple)):
            if depth > limit:
                return True
            if id(v) in seen:  # YAML aliases share objects: each is walked once
                continue
            seen.add(id(v))
            stack.extend((c, depth + 1) for c in (v.values() if isinstance(v, dict) else v))
    return False


def parse_json(text: str | bytes, where: str, fix: str = "fix the file") -> Any:
    """``json.loads(text)`` with nesting bounded (:data:`MAX_JSON_DEPTH`); a one-line :class:`UvilarError`
    naming ``where`` and ``fix`` for bad syntax or too deep a nesting."""
    import json

    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise UvilarError(
            f"{where} is not valid JSON ({short(e.msg)} at line {e.lineno} column {e.colno}); {fix}"
        ) from None
    except RecursionError:
        value = None
        deep = True
    else:
        deep = json_depth_exceeds(value)
    if deep:
        raise UvilarError(f"{where} nests deeper than {MAX_JSON_DEPTH} levels; {fix}")
    return value
