"""`uvilar` entry point: builds the parser from the command groups and dispatches.

Each group module exposes ``register(subparsers)`` and sets ``func(args) -> int`` on
its parsers. Exit codes: 0 success, 1 failure (a :class:`UvilarError`), 2 bad usage.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from uvilar import __version__
from uvilar.errors import UsageError, UvilarError

# command groups, in the order `uvilar --help` lists them
GROUPS = ("cli.maps", "cli.datasets", "cli.model", "cli.track")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uvilar",
        description="Map-based visual localization: map tile stores, datasets and the U-ViLAR model.",
    )
    parser.add_argument("--version", action="version", version=f"uvilar {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in GROUPS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args))
    except UsageError as e:
        print(f"uvilar: error: {e}", file=sys.stderr)
        return 2
    except UvilarError as e:
        print(f"uvilar: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("uvilar: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
