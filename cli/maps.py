"""`uvilar maps build | sources | info | render`."""

from __future__ import annotations

import argparse
import json
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from uvilar.errors import UsageError
from uvilar.system import usable_cpus

from . import maps_nuscenes

if TYPE_CHECKING:
    from uvilar.maps.build import BuildResult

# flags whose values are comma-separated numbers, e.g. a western bbox -3.71,40.4,-3.69,40.42
_NUMBER_LIST_FLAGS = ("--bbox", "--center", "--center-lonlat")


class _MapsParser(argparse.ArgumentParser):
    """The parser of `maps build | info | render`: a value such as ``-3.71,40.4,-3.69,40.42``
    (a western or southern coordinate first) is a value, not an unknown option."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        # argparse takes '-digits' for a value only if it is one number; ours may be a list
        self._negative_number_matcher = re.compile(r"^-\.?\d[\d.,eE+-]*$")

    def error(self, message: str) -> NoReturn:
        if "expected one argument" in message and any(f in message for f in _NUMBER_LIST_FLAGS):
            message += (
                "; a value that starts with '-' can also be attached with '=', e.g. --bbox=-3.71,40.4,-3.69,40.42"
            )
        super().error(message)


def _floats(text: str, n: int, flag: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{flag} {text!r}: expected {n} comma-separated numbers") from None
    if len(values) != n:
        raise UsageError(f"{flag} {text!r}: expected {n} comma-separated numbers, got {len(values)}")
    if not all(math.isfinite(v) for v in values):
        raise UsageError(f"{flag} {text!r}: every value must be a finite number (no nan or inf)")
    return values


def _positive(flag: str, unit: str) -> Callable[[str], float]:
    """An argparse type: a finite number > 0 (NaN and inf are refused, naming the flag)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} {text!r} is not a number; give {unit} > 0") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"{flag} {text!r} must be a finite number of {unit} > 0")
        return value

    return parse


def _count(flag: str) -> Callable[[str], int]:
    """An argparse type: a whole number ≥ 1, also written as 1e12."""

    def parse(text: str) -> int:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} {text!r} is not a number; give a whole number ≥ 1") from None
        if not (math.isfinite(value) and value >= 1 and value == int(value)):
            raise argparse.ArgumentTypeError(f"{flag} {text!r} must be a whole number ≥ 1")
        return int(value)

    return parse


def _help(parser: argparse.ArgumentParser) -> int:
    """``uvilar maps`` alone: the group's help, exit status 2."""
    parser.print_help()
    return 2


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    maps = sub.add_parser("maps", help="build, inspect and render map tile stores")
    msub = maps.add_subparsers(dest="maps_command", metavar="COMMAND", parser_class=_MapsParser)

    b = msub.add_parser(
        "build",
        help="rasterize a map source (OSM, GeoJSON, a plugin's) into a zarr tile store",
        description="Rasterize map vectors into a multi-channel zarr tile store.",
    )
    b.add_argument(
        "source",
        nargs="?",
        metavar="INPUT",
        help="the map input: an OSM extract (.osm.pbf, .osm, .osm.gz, .osm.bz2), a .geojson file, or what "
        "--source NAME reads",
    )
    b.add_argument(
        "--source",
        dest="source_name",
        metavar="NAME",
        help="the map source that reads INPUT (default: by its file type); `uvilar maps sources` lists them",
    )
    b.add_argument(
        "--source-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an option of the source, repeatable (e.g. class-attribute=kind for geojson)",
    )
    b.add_argument(
        "--around",
        metavar="POSES",
        help="build only the blocks within --radius-m of these poses: a sample set folder, a KITTI raw folder "
        "(its OXTS packets), an Argoverse 2 log or folder of logs (their pose tables), or a CSV with lon,lat "
        "(or x,y in the store CRS) columns",
    )
    b.add_argument(
        "--radius-m",
        type=_positive("--radius-m", "metres"),
        metavar="R",
        help="with --around: the distance from the poses that must be mapped (crop half-diagonal + prior offset)",
    )
    b.add_argument("--out", "-o", help="store path (default: ./<source name>.zarr)")
    b.add_argument(
        "--resolution",
        type=_positive("--resolution", "metres per pixel"),
        default=0.25,
        metavar="M",
        help="metres per pixel (0.25)",
    )
    b.add_argument("--crs", help="projected metric CRS (default: local transverse Mercator)")
    b.add_argument("--bbox", metavar="W,S,E,N", help="restrict to a lon/lat box (degrees)")
    b.add_argument("--taxonomy", metavar="FILE", help="class taxonomy JSON (default: osm-navigation)")
    b.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help=f"worker processes (default: the {usable_cpus()} CPUs this process may use)",
    )
    b.add_argument("--scheduler", metavar="ADDRESS", help="Dask distributed scheduler, e.g. tcp://host:8786")
    b.add_argument(
        "--max-pixels",
        type=_count("--max-pixels"),
        default=None,
        metavar="N",
        help="refuse a grid (width × height) larger than this, before any work "
        "(default 1e11: 79 km × 79 km at 0.25 m/px)",
    )
    b.add_argument(
        "--force",
        action="store_true",
        help="rebuild even if a matching store exists (replaces only a store uvilar built)",
    )
    b.add_argument("--quiet", "-q", action="store_true", help="no progress bars")
    maps_nuscenes.add_arguments(b)  # --nuscenes DATAROOT --map NAME|all
    b.set_defaults(func=cmd_build)

    so = msub.add_parser("sources", help="the installed map sources (maps build --source NAME)")
    so.add_argument("--json", action="store_true", help="machine-readable output")
    so.set_defaults(func=cmd_sources)

    i = msub.add_parser("info", help="metadata, extent and per-class coverage of a store")
    i.add_argument("store")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=cmd_info)

    r = msub.add_parser("render", help="colour picture of a store with a legend (north up)")
    r.add_argument("store")
    r.add_argument("--out", "-o", required=True, help="output .png")
    r.add_argument("--center", metavar="X,Y", help="window centre in the store CRS (metres)")
    r.add_argument("--center-lonlat", metavar="LON,LAT", help="window centre in WGS84 degrees")
    r.add_argument(
        "--size",
        type=_positive("--size", "metres"),
        metavar="M",
        help="window side in metres (default 200 with a centre)",
    )
    r.add_argument(
        "--max-px", type=int, default=2000, help="largest side of the picture in pixels (2000; at most 8192)"
    )
    r.set_defaults(func=cmd_render)
    maps.set_defaults(func=lambda _args: _help(maps))


def cmd_build(args: argparse.Namespace) -> int:
    from uvilar.maps.build import build_store, corridor_around
    from uvilar.maps.sources import open_source, parse_options

    if (args.around is None) != (args.radius_m is None):
        raise UsageError("--around and --radius-m go together: --around POSES --radius-m R")
    if args.nuscenes:
        if args.source_name or args.source_option or args.around:
            raise UsageError(
                "--nuscenes DATAROOT --map NAME takes no --source, --source-option or --around; for those use "
                "--source nuscenes DATAROOT --source-option map=NAME"
            )
        for result in maps_nuscenes.build_from_args(args):
            _report_build(result, args.quiet)
        return 0
    if not args.source:
        raise UsageError(
            "maps build needs an INPUT (an OSM extract, a .geojson file, or what --source NAME reads) or "
            "--nuscenes DATAROOT --map NAME"
        )
    from uvilar.maps.build import MAX_GRID_PIXELS

    src_path = Path(args.source)
    bbox = _floats(args.bbox, 4, "--bbox") if args.bbox else None
    options = parse_options(args.source_option)
    source = open_source(
        src_path,
        args.source_name,
        taxonomy=Path(args.taxonomy) if args.taxonomy else None,
        crs=args.crs,
        bbox_lonlat=bbox,  # type: ignore[arg-type]
        options=options,
    )
    around = corridor_around(args.around, args.radius_m, source.crs, args.resolution) if args.around else None
    default_name = options.get("map") if args.source_name == "nuscenes" else None
    out = Path(args.out) if args.out else Path((default_name or src_path.name.split(".")[0]) + ".zarr")
    result = build_store(
        source,
        out,
        resolution_m=args.resolution,
        workers=args.workers,
        scheduler=args.scheduler,
        force=args.force,
        quiet=args.quiet,
        max_pixels=args.max_pixels or MAX_GRID_PIXELS,
        around=around,
    )
    _report_build(result, args.quiet)
    return 0


def cmd_sources(args: argparse.Namespace) -> int:
    """``maps sources``: name, summary, file endings and extra of every installed source; load failures shown."""
    from uvilar.io import short
    from uvilar.maps.sources import LoadFailure, available

    rows: list[dict[str, object]] = []
    for name, plugin in available().items():
        if isinstance(plugin, LoadFailure):
            rows.append({"name": name, "target": plugin.target, "error": plugin.error})
        else:
            rows.append(
                {"name": name, "summary": plugin.summary, "suffixes": list(plugin.suffixes), "extra": plugin.extra}
            )
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    if not rows:
        print("no map sources installed; reinstall uvilar (pip install -e .)")
    for r in rows:
        if "error" in r:
            print(f"{r['name']:10} does not load ({short(r['target'])}): {short(r['error'])}")
            continue
        suffixes = " ".join(r["suffixes"]) or "(never by file type: --source)"  # type: ignore[arg-type]
        extra = f"; needs pip install 'uvilar[{r['extra']}]'" if r["extra"] else ""
        print(f"{r['name']:10} {r['summary']}")
        print(f"{'':10} files: {suffixes}{extra}")
    return 0


def _report_build(result: BuildResult, quiet: bool) -> None:
    g = result.metadata.grid
    verb = "reused existing" if result.reused else f"built in {result.seconds:.1f} s:"
    features = result.metadata.stats.get("features")
    covered = result.metadata.stats.get("coverage_blocks")
    corridor = f", corridor of {len(covered)} blocks" if isinstance(covered, list) else ""
    print(
        f"{verb} {result.path} ({g.width_px}×{g.height_px} px at {g.resolution_m} m/px, "
        f"{len(result.metadata.classes)} classes, {features} features{corridor})"
    )


def cmd_info(args: argparse.Namespace) -> int:
    from uvilar.maps.info import format_info, store_info
    from uvilar.maps.store import open_store

    info = store_info(open_store(args.store))
    print(json.dumps(info, indent=2, default=str) if args.json else format_info(info))
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from uvilar.maps.preview import render_png
    from uvilar.maps.store import open_store

    store = open_store(args.store)
    center = None
    if args.center and args.center_lonlat:
        raise UsageError("give --center or --center-lonlat, not both")
    if args.center:
        center = _floats(args.center, 2, "--center")
    elif args.center_lonlat:
        from uvilar.maps.projection import lonlat_to_crs

        lon, lat = _floats(args.center_lonlat, 2, "--center-lonlat")
        if not (-180 <= lon <= 180 and -90 <= lat <= 90):
            raise UsageError(
                f"--center-lonlat {args.center_lonlat!r} is not LON,LAT in degrees "
                "(-180 … 180, -90 … 90); give longitude first"
            )
        center = lonlat_to_crs(lon, lat, store.crs)
        if not all(math.isfinite(v) for v in center):
            raise UsageError(
                f"--center-lonlat {args.center_lonlat!r} cannot be placed in the store's CRS; "
                "give a point on the map, or --center X,Y in metres"
            )
    out = render_png(
        store, args.out, center_m=(center[0], center[1]) if center else None, size_m=args.size, max_px=args.max_px
    )
    print(f"wrote {out}")
    return 0
