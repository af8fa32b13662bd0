"""The nuScenes part of `uvilar maps build`: ``--nuscenes DATAROOT --map NAME|all``.

``cli/maps.py`` adds these options to its build parser (:func:`add_arguments`) and hands
the command over (:func:`build_from_args`) when ``--nuscenes`` is given; it reports the
results. This module imports nothing from ``cli.maps``.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from uvilar.errors import UsageError
from uvilar.maps.nuscenes.crs import MAP_NAMES

if TYPE_CHECKING:
    from uvilar.maps.build import BuildResult

MAP_CHOICES = (*MAP_NAMES, "all")


def add_arguments(build: argparse.ArgumentParser) -> None:
    g = build.add_argument_group("nuScenes HD maps (map expansion v1.3, read with nuscenes-devkit)")
    g.add_argument(
        "--nuscenes", metavar="DATAROOT", help="build from DATAROOT/maps/expansion/<map>.json instead of an OSM SOURCE"
    )
    g.add_argument(
        "--map",
        dest="nuscenes_map",
        metavar="NAME",
        help=f"nuScenes map: {', '.join(MAP_CHOICES)} (all: one store per map, --out is then a folder)",
    )


def build_from_args(args: argparse.Namespace) -> list[BuildResult]:
    """``maps build --nuscenes DATAROOT --map NAME|all`` checked and run: one result per store."""
    from uvilar.maps.build import MAX_GRID_PIXELS
    from uvilar.maps.nuscenes.build import build_nuscenes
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
    return build_nuscenes(
        args.nuscenes,
        args.nuscenes_map,
        args.out,
        taxonomy=taxonomy,
        resolution_m=args.resolution,
        workers=args.workers,
        scheduler=args.scheduler,
        force=args.force,
        quiet=args.quiet,
        max_pixels=args.max_pixels or MAX_GRID_PIXELS,
    )
