"""The nuScenes part of `uvilar maps build`: ``--nuscenes DATAROOT --map NAME|all``.

``cli/maps.py`` adds these options to its build parser (:func:`add_arguments`) and hands
the command over (:func:`cmd_build_nuscenes`) when ``--nuscenes`` is given.
"""

from __future__ import annotations

import argparse

from uvilar.errors import UsageError
from uvilar.maps.nuscenes.frame import MAP_NAMES

MAP_CHOICES = (*MAP_NAMES, "all")


def add_arguments(build: argparse.ArgumentParser) -> None:
    g = build.add_argument_group("nuScenes HD maps (map expansion v1.3, read with nuscenes-devkit)")
    g.add_argument("--nuscenes", metavar="DATAROOT",
                   help="build from DATAROOT/maps/expansion/<map>.json instead of an OSM SOURCE")
    g.add_argument("--map", dest="nuscenes_map", metavar="NAME",
                   help=f"nuScenes map: {', '.join(MAP_CHOICES)} (all: one store per map, "
                        "--out is then a folder)")


def cmd_build_nuscenes(args: argparse.Namespace) -> int:
    from cli.maps import _report_build
    from uvilar.maps.build import MAX_GRID_PIXELS
    from uvilar.maps.nuscenes.stores import build_nuscenes
    from uvilar.maps.nuscenes.taxonomy import HDTaxonomy

    if args.source:
        raise UsageError(f"give an OSM SOURCE or --nuscenes DATAROOT, not both (got {args.source!r})")
    if not args.nuscenes_map:
        raise UsageError(f"--nuscenes needs --map NAME; valid: {', '.join(MAP_CHOICES)}")
    if args.nuscenes_map not in MAP_CHOICES:
        raise UsageError(f"--map {args.nuscenes_map!r} is not a nuScenes map; valid: {', '.join(MAP_CHOICES)}")
    for flag, value in (("--crs", args.crs), ("--bbox", args.bbox)):
        if value:
            raise UsageError(f"{flag} applies to OSM sources; nuScenes stores use the map's own frame")
    taxonomy = HDTaxonomy.from_file(args.taxonomy) if args.taxonomy else None
    results = build_nuscenes(args.nuscenes, args.nuscenes_map, args.out, taxonomy=taxonomy,
                             resolution_m=args.resolution, workers=args.workers, scheduler=args.scheduler,
                             force=args.force, quiet=args.quiet,
                             max_pixels=args.max_pixels or MAX_GRID_PIXELS)
    for result in results:
        _report_build(result, args.quiet)
    return 0
