"""`uvilar` entry point: builds the parser from the command groups and dispatches.

Each group module exposes ``register(subparsers)`` and sets ``func(args) -> int`` on
its parsers. Exit codes: 0 success, 1 failure (a :class:`UvilarError`), 2 bad usage,
130 interrupted (Ctrl-C), 141 the reader of stdout went away (``uvilar … | head``).

Every error ends in one line, ``uvilar: error: …``: a :class:`UvilarError` says what was wrong and
what to do; an operating-system error (a path under a regular file, no permission, a full disk)
names the path; any other exception is a programming error, reported as
``uvilar: error: internal error: TYPE: MESSAGE (rerun with --debug for the traceback)``.
``uvilar --debug …`` (or ``UVILAR_DEBUG=1``) shows the traceback of every error.

A value that starts with '-' is taken as the option's value (``--bbox -3.71,40.4,…``, as if
written ``--bbox=-3.71,…``), where argparse alone would say "expected one argument".
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import re
import signal
import sys
import threading
import traceback
from collections.abc import Sequence
from typing import Any

from uvilar import __version__
from uvilar.errors import UsageError, UvilarError

# command groups, in the order `uvilar --help` lists them
GROUPS = ("maps", "datasets", "model", "export", "calibrate", "track", "demo", "release")
DEBUG_ENV = "UVILAR_DEBUG"
EXIT_BROKEN_PIPE = 128 + 13  # as a shell reports a process ended by SIGPIPE

DEBUG_HELP = f"show the traceback of an error (also: {DEBUG_ENV}=1)"


def _leaf_parsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """Every (sub)command parser below ``parser``."""
    found = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):  # aliases share a parser
                found.append(sub)
                found.extend(_leaf_parsers(sub))
    return found


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uvilar",
        description="Map-based visual localization: map tile stores, datasets and the U-ViLAR model.",
    )
    parser.add_argument("--version", action="version", version=f"uvilar {__version__}")
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        dest="log_verbose",
        help="more messages: -v informational, -vv debugging",
    )
    parser.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        dest="log_quiet",
        help="errors only: no warnings, no progress bars (as each command's own -q)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in GROUPS:
        importlib.import_module(f".{name}", __package__).register(sub)
    for p in _leaf_parsers(parser):  # `uvilar train … --debug` works as well
        if "--debug" not in p._option_string_actions:
            p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=DEBUG_HELP)
    return parser


_NEGATIVE = re.compile(r"^-[\d.]")  # "-3.71,40.4,…", "-1,1,1": a value, never an option name


def join_negative_values(parser: argparse.ArgumentParser, argv: Sequence[str]) -> list[str]:
    """``--bbox -3.71,40.4,-3.70,40.5`` → ``--bbox=-3.71,…``: argparse takes a value that starts with
    '-' and is not a plain number for an option, and says "expected one argument"; a value that
    follows an option which takes one is joined to it."""
    takes_value = {
        opt
        for p in [parser, *_leaf_parsers(parser)]
        for a in p._actions
        if a.nargs is None
        for opt in a.option_strings
        if opt.startswith("--")
    }
    out: list[str] = []
    for token in argv:
        if out and _NEGATIVE.match(token) and out[-1] in takes_value:
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def debug_wanted(args: argparse.Namespace | None = None) -> bool:
    return bool(getattr(args, "debug", False)) or os.environ.get(DEBUG_ENV, "").strip().lower() in (
        "1",
        "true",
        "yes",
        "on",
    )


def os_error_line(e: OSError) -> str:
    """One line for an operating-system error: what failed on which path, and the fix."""
    from uvilar.io import short

    path = short(e.filename) if e.filename is not None else ""  # a path of any length, as a few hundred characters
    what = e.strerror or str(e)
    fixes = {
        errno.ENOTDIR: "a folder above it is a regular file; choose a path whose parent folders are folders",
        errno.EEXIST: "it exists as a file where a folder is needed; choose another path",
        errno.EISDIR: "it is a folder where a file is needed; choose another path",
        errno.EACCES: "you may not write or read there; choose another path or fix its permissions",
        errno.EPERM: "you may not write or read there; choose another path or fix its permissions",
        errno.ENOSPC: "the disk is full; free space or choose another --out",
        errno.EROFS: "the file system is read-only; choose another path",
        errno.ENOENT: "it does not exist; check the path",
        errno.ENAMETOOLONG: "the name is too long; choose a shorter path",
    }
    fix = fixes.get(e.errno or -1, "check the path and the disk")
    return f"{what}: {path}; {fix}" if path else f"{what}; {fix}"


def _quiet_stdout() -> None:
    """After a broken pipe: send what is left of stdout to /dev/null (no error at exit)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # not a real file (tests capture stdout)
        pass


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Log records on whatever ``sys.stderr`` is when they are emitted (tests swap it)."""

    @property
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, _value: Any) -> None:
        pass


class _Prefixed(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"uvilar: {record.levelname.lower()}: {record.getMessage()}"


def setup_logging(verbose: int = 0, quiet: bool = False) -> None:
    """The library's loggers (``uvilar.*``, each ``logging.getLogger(__name__)``) to stderr as
    ``uvilar: warning: …``; ``-v`` adds info, ``-vv`` debug, ``-q`` leaves errors only."""
    log = logging.getLogger("uvilar")
    if not any(isinstance(h, _StderrHandler) for h in log.handlers):
        handler = _StderrHandler()
        handler.setFormatter(_Prefixed())
        log.addHandler(handler)
    log.setLevel(
        logging.ERROR if quiet else logging.DEBUG if verbose >= 2 else logging.INFO if verbose == 1 else logging.WARNING
    )


def _fail(message: str, code: int, debug: bool) -> int:
    if debug:
        traceback.print_exc()
    print(f"uvilar: error: {message}", file=sys.stderr)
    return code


def interrupt_on_sigint() -> None:
    """Ctrl-C / ``kill -INT`` interrupt the command (which saves what it has, e.g. ``last.pt``) even when
    it was started as a background job of a script, which the shell starts with SIGINT ignored."""
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: Sequence[str] | None = None) -> int:
    args: argparse.Namespace | None = None
    interrupt_on_sigint()
    try:
        parser = build_parser()
        args = parser.parse_args(join_negative_values(parser, sys.argv[1:] if argv is None else argv))
        setup_logging(args.log_verbose, args.log_quiet)
        if args.log_quiet and hasattr(args, "quiet"):
            args.quiet = True  # `uvilar -q COMMAND` as `uvilar COMMAND -q`: no progress bars either
        func = getattr(args, "func", None)
        if func is None:
            parser.print_help()
            return 2
        try:
            rc = int(func(args))
        finally:
            sys.stdout.flush()  # a closed pipe is reported here, not at interpreter exit
        return rc
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_BROKEN_PIPE
    except SystemExit:  # argparse's --help / --version / usage error: its output may meet a closed pipe too
        try:
            sys.stdout.flush()
        except BrokenPipeError:
            _quiet_stdout()
            return EXIT_BROKEN_PIPE
        raise
    except UsageError as e:
        return _fail(str(e), 2, debug_wanted(args))
    except UvilarError as e:
        return _fail(str(e), 1, debug_wanted(args))
    except KeyboardInterrupt:
        print("uvilar: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except OSError as e:
        return _fail(os_error_line(e), 1, debug_wanted(args))
    except MemoryError:
        return _fail(
            "out of memory; choose smaller inputs (a smaller --batch-size, a smaller area) or a machine "
            "with more memory",
            1,
            debug_wanted(args),
        )
    except Exception as e:
        if debug_wanted(args):
            raise
        message = " ".join(str(e).split())
        if len(message) > 300:
            message = message[:300] + "…"
        print(
            f"uvilar: error: internal error: {type(e).__name__}: {message} (rerun with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
