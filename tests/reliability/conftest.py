"""The bad-input matrix: each case runs through the real CLI and must end in one line that names
the problem and the fix, a non-zero exit, no output that looks complete, and no input touched.

Helpers for the case files (``test_*_cases.py``):

* :func:`cli` runs ``uvilar ARGS`` in this process (``uvilar.cli.main.main``), capturing stdout/stderr and
  argparse's ``SystemExit``; an exception that escapes ``main`` fails the case (a traceback);
* :func:`cli_subprocess` runs it as ``python -m uvilar.cli.main`` (pipes, signals, interpreter exit);
* :func:`digest` / :func:`assert_untouched`: checksums of every file under a folder, before/after;
* :func:`assert_one_line_error`: exit status, one ``uvilar: error:`` line, the words that name the fix;
* :func:`files_opened`: the paths this process opens while the block runs (an audit hook), for
  "no file read outside the roots".
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from uvilar.io import file_sha256

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO / ".." / "shared" / "data"


@dataclass
class Result:
    rc: int
    out: str
    err: str


def cli(*args: str | Path) -> Result:
    """``uvilar ARGS`` in-process (argparse's exit becomes the status)."""
    from uvilar.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in args])
        except SystemExit as e:  # argparse: bad usage
            rc = int(e.code) if isinstance(e.code, int) else 2
    return Result(rc, out.getvalue(), err.getvalue())


def cli_subprocess(
    *args: str | Path,
    cwd: Path | None = None,
    stdin: str | None = None,
    env: dict[str, str] | None = None,
    timeout: float = 120.0,
) -> Result:
    """``python -m uvilar.cli.main ARGS`` in a child process, from ``cwd``."""
    full_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    done = subprocess.run(
        [sys.executable, "-m", "uvilar.cli.main", *map(str, args)],
        cwd=cwd,
        env=full_env,
        input=stdin,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return Result(done.returncode, done.stdout, done.stderr)


def digest(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` (relative path → hex); a missing root is {}."""
    root = Path(root)
    if root.is_file():
        return {root.name: file_sha256(root)}
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): file_sha256(p) for p in sorted(root.rglob("*")) if p.is_file()}


def assert_untouched(before: dict[str, str], root: Path) -> None:
    after = digest(root)
    assert after == before, f"input under {root} changed: {sorted(set(before) ^ set(after))[:5]} …"


def assert_one_line_error(r: Result, *needles: str, rc: int | None = None) -> None:
    """A non-zero exit (``rc`` if given), no traceback, exactly one error line on stderr
    (``uvilar: error: …``, or argparse's ``uvilar CMD: error: …`` after its usage), containing every
    needle (case-insensitive)."""
    assert r.rc != 0, f"exit status 0 for a bad input; stderr: {r.err!r}"
    if rc is not None:
        assert r.rc == rc, (r.rc, r.err)
    assert "Traceback" not in r.err, r.err
    lines = [
        ln
        for ln in r.err.replace("\r", "\n").splitlines()
        if ln.strip()
        and not ln.lstrip().startswith(
            ("read features", "rasterize", "prepare", "simulate", "train", "infer", "track", "warning")
        )
    ]
    # ours: "uvilar: error: …"; argparse's: "uvilar maps build: error: …" after its usage lines
    errors = [ln for ln in lines if ln.startswith("uvilar") and ": error:" in ln]
    assert len(errors) == 1, f"expected one 'uvilar…: error:' line in {r.err!r}"
    text = errors[-1].lower()
    for n in needles:
        assert n.lower() in text, f"{n!r} not in {errors[-1]!r}"


def cli_closed_stdout(*args: str | Path, env: dict[str, str] | None = None, timeout: float = 120.0) -> Result:
    """``python -m uvilar.cli.main ARGS`` writing into a pipe whose reader has gone (``uvilar … | head``
    after head exits): the read end is closed before the child starts writing. ``out`` is empty."""
    full_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    with subprocess.Popen(
        [sys.executable, "-m", "uvilar.cli.main", *map(str, args)],
        env=full_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    ) as child:
        assert child.stdout is not None and child.stderr is not None
        child.stdout.close()
        err = child.stderr.read()
        rc = child.wait(timeout=timeout)
    return Result(rc, "", err)


_OPENED: list[list[str]] = []  # the recorders of the open files() blocks now running


def _audit(event: str, args: tuple[Any, ...]) -> None:
    if _OPENED and event == "open" and isinstance(args[0], (str, bytes, os.PathLike)):
        path = os.fsdecode(args[0])
        for rec in _OPENED:
            rec.append(os.path.abspath(path))


_HOOKED: list[bool] = []


@contextlib.contextmanager
def files_opened() -> Iterator[list[str]]:
    """The absolute paths Python code opens (``open``, ``os.open``, ``io.open``) while the block runs."""
    if not _HOOKED:
        sys.addaudithook(_audit)  # once per process: audit hooks cannot be removed
        _HOOKED.append(True)
    rec: list[str] = []
    _OPENED.append(rec)
    try:
        yield rec
    finally:
        _OPENED.remove(rec)


def assert_nothing_read_outside(opened: list[str], *roots: str | Path) -> None:
    """Every path in ``opened`` lies inside one of ``roots``, the interpreter's own files (the Python
    installation, the virtual environment, the repository's code) or the system's shared data."""
    allowed = [os.path.abspath(r) for r in roots] + [
        sys.prefix,
        sys.base_prefix,
        str(REPO),
        "/dev/null",
        "/proc/self",
        "/usr/share",
        "/etc/localtime",
    ]
    outside = sorted({p for p in opened if not any(p == a or p.startswith(a.rstrip("/") + "/") for a in allowed)})
    assert not outside, f"files read outside the roots: {outside[:5]}"
