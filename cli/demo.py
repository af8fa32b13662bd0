"""`uvilar demo`: the demo report (argument parsing only; the work is in uvilar.report)."""

from __future__ import annotations

import argparse
from pathlib import Path

from uvilar.errors import UsageError


def named_dirs(flag: str, items: list[str]) -> dict[str, str | Path]:
    """``NAME=DIR`` items of a repeatable option → {name: dir}, in the order given."""
    out: dict[str, str | Path] = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep:
            raise UsageError(f"{flag} {item!r} must be NAME=DIR")
        out[name] = path
    return out


def cmd_demo(args: argparse.Namespace) -> int:
    from uvilar.report import write_report

    preds = named_dirs("--pred", args.pred)
    tracks = named_dirs("--track", args.track)
    print(
        write_report(
            args.out, args.set, preds, title=args.title, notes=args.note, tracks=tracks, metrics_notes=args.metrics_note
        )
    )
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    d = sub.add_parser(
        "demo",
        help="write the demo report: evaluated models side by side, with figures",
        description="Write REPORT/report.md (metric tables, one column per model; the σ–error "
        "correlation; the map, frames and a drive as figures) from a sample set and "
        "`uvilar evaluate` outputs. scripts/demo.sh runs it at the end.",
    )
    d.add_argument("--set", required=True, type=Path, help="the sample set the models were evaluated on")
    d.add_argument(
        "--pred",
        action="append",
        required=True,
        metavar="NAME=PRED",
        help="model name = PRED dir (`uvilar evaluate` output), repeatable",
    )
    d.add_argument("--out", required=True, type=Path, help="report folder REPORT")
    d.add_argument("--title", default="U-ViLAR demo")
    d.add_argument("--note", action="append", default=[], help="a line of text under the title, repeatable")
    d.add_argument(
        "--metrics-note",
        action="append",
        default=[],
        help="a line under the metric table (what the comparison means, its budget), repeatable",
    )
    d.add_argument(
        "--track",
        action="append",
        default=[],
        metavar="NAME=TRACK",
        help="a tracking run (`uvilar track --out TRACK`) for the tracking section, repeatable",
    )
    d.set_defaults(func=cmd_demo)
