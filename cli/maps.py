"""`uvilar maps build | info | render`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cli import maps_nuscenes
from uvilar.errors import UsageError
from uvilar.system import usable_cpus


def _floats(text: str, n: int, flag: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{flag} {text!r}: expected {n} comma-separated numbers") from None
    if len(values) != n:
        raise UsageError(f"{flag} {text!r}: expected {n} comma-separated numbers, got {len(values)}")
    return values


def register(sub: argparse._SubParsersAction) -> None:
    maps = sub.add_parser("maps", help="build, inspect and render map tile stores")
    msub = maps.add_subparsers(dest="maps_command", metavar="COMMAND")

    b = msub.add_parser("build", help="rasterize an OSM extract into a zarr tile store",
                        description="Rasterize map vectors into a multi-channel zarr tile store.")
    b.add_argument("source", nargs="?", help="OSM extract (.osm.pbf, .osm, .osm.gz, .osm.bz2)")
    b.add_argument("--out", "-o", help="store path (default: ./<source name>.zarr)")
    b.add_argument("--resolution", type=float, default=0.25, metavar="M", help="metres per pixel (0.25)")
    b.add_argument("--crs", help="projected metric CRS (default: local transverse Mercator)")
    b.add_argument("--bbox", metavar="W,S,E,N", help="restrict to a lon/lat box (degrees)")
    b.add_argument("--taxonomy", metavar="FILE", help="class taxonomy JSON (default: osm-navigation)")
    b.add_argument("--workers", type=int, default=None, metavar="N",
                   help=f"worker processes (default: the {usable_cpus()} CPUs this process may use)")
    b.add_argument("--scheduler", metavar="ADDRESS", help="Dask distributed scheduler, e.g. tcp://host:8786")
    b.add_argument("--force", action="store_true", help="rebuild even if a matching store exists")
    b.add_argument("--quiet", "-q", action="store_true", help="no progress bars")
    maps_nuscenes.add_arguments(b)  # --nuscenes DATAROOT --map NAME|all
    b.set_defaults(func=cmd_build)

    i = msub.add_parser("info", help="metadata, extent and per-class coverage of a store")
    i.add_argument("store")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=cmd_info)

    r = msub.add_parser("render", help="colour picture of a store with a legend (north up)")
    r.add_argument("store")
    r.add_argument("--out", "-o", required=True, help="output .png")
    r.add_argument("--center", metavar="X,Y", help="window centre in the store CRS (metres)")
    r.add_argument("--center-lonlat", metavar="LON,LAT", help="window centre in WGS84 degrees")
    r.add_argument("--size", type=float, metavar="M", help="window side in metres (default 200 with a centre)")
    r.add_argument("--max-px", type=int, default=2000, help="largest side of the picture in pixels")
    r.set_defaults(func=cmd_render)
    maps.set_defaults(func=lambda _args: (maps.print_help(), 2)[1])


def cmd_build(args: argparse.Namespace) -> int:
    from uvilar.maps.build import build_store
    from uvilar.maps.osm import OsmSource
    from uvilar.maps.taxonomy import Taxonomy

    if args.nuscenes:
        return maps_nuscenes.cmd_build_nuscenes(args)
    if not args.source:
        raise UsageError("maps build needs a SOURCE (an OSM extract) or --nuscenes DATAROOT --map NAME")
    src_path = Path(args.source)
    bbox = _floats(args.bbox, 4, "--bbox") if args.bbox else None
    taxonomy = Taxonomy.from_file(args.taxonomy) if args.taxonomy else None
    source = OsmSource(src_path, taxonomy=taxonomy, crs=args.crs, bbox_lonlat=bbox)  # type: ignore[arg-type]
    out = Path(args.out) if args.out else Path(src_path.name.split(".")[0] + ".zarr")
    result = build_store(source, out, resolution_m=args.resolution, workers=args.workers,
                         scheduler=args.scheduler, force=args.force, quiet=args.quiet)
    _report_build(result, args.quiet)
    return 0


def _report_build(result: object, quiet: bool) -> None:
    from uvilar.maps.build import BuildResult

    assert isinstance(result, BuildResult)
    g = result.metadata.grid
    verb = "reused existing" if result.reused else f"built in {result.seconds:.1f} s:"
    print(f"{verb} {result.path} ({g.width_px}×{g.height_px} px at {g.resolution_m} m/px, "
          f"{len(result.metadata.classes)} classes)")


def cmd_info(args: argparse.Namespace) -> int:
    from uvilar.maps.info import format_info, store_info
    from uvilar.maps.store import open_store

    info = store_info(open_store(args.store))
    print(json.dumps(info, indent=2, default=str) if args.json else format_info(info))
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from uvilar.maps.render import render_png
    from uvilar.maps.store import open_store

    store = open_store(args.store)
    center = None
    if args.center and args.center_lonlat:
        raise UsageError("give --center or --center-lonlat, not both")
    if args.center:
        center = _floats(args.center, 2, "--center")
    elif args.center_lonlat:
        import pyproj

        lon, lat = _floats(args.center_lonlat, 2, "--center-lonlat")
        t = pyproj.Transformer.from_crs("EPSG:4326", store.crs, always_xy=True)
        center = t.transform(lon, lat)
    out = render_png(store, args.out, center_m=(center[0], center[1]) if center else None,
                     size_m=args.size, max_px=args.max_px)
    print(f"wrote {out}")
    return 0
