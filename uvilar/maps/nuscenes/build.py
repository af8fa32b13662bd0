"""Build the tile stores of one nuScenes map or of all four, through the shared build.

Each map has its own frame, so ``'all'`` makes four stores (``OUT/<map>.zarr``). Every
expansion file is checked before the first build starts; maps are then loaded and built
one at a time (a full expansion JSON is 30–130 MB in memory).
"""

from __future__ import annotations

from pathlib import Path

from uvilar.maps.build import MAX_GRID_PIXELS, BuildResult, build_store
from uvilar.maps.nuscenes.devkit import check_files, devkit, resolve_map_names
from uvilar.maps.nuscenes.source import NuScenesMapSource, NuScenesSourceConfig
from uvilar.maps.nuscenes.taxonomy import HDTaxonomy


def store_paths(map_name: str, out: str | Path | None) -> dict[str, Path]:
    """Map name → store path: ``out`` itself for one map (default ``./<map>.zarr``), or
    ``out/<map>.zarr`` for ``'all'`` (default: the current folder)."""
    names = resolve_map_names(map_name)
    if map_name == "all":
        folder = Path(out) if out is not None else Path(".")
        return {n: folder / f"{n}.zarr" for n in names}
    return {names[0]: Path(out) if out is not None else Path(f"{names[0]}.zarr")}


def build_nuscenes(
    dataroot: str | Path,
    map_name: str,
    out: str | Path | None = None,
    *,
    taxonomy: HDTaxonomy | None = None,
    config: NuScenesSourceConfig | None = None,
    resolution_m: float = 0.25,
    workers: int | None = 1,
    scheduler: str | None = None,
    force: bool = False,
    quiet: bool = False,
    max_pixels: int = MAX_GRID_PIXELS,
) -> list[BuildResult]:
    """Build (or reuse) the store of ``map_name`` (or of every map with ``'all'``)."""
    paths = store_paths(map_name, out)
    devkit("nuscenes.map_expansion.map_api")  # a missing extra is said before any file is looked at
    check_files(dataroot, list(paths))
    results = []
    for name, path in paths.items():
        source = NuScenesMapSource(dataroot, name, taxonomy, config)
        results.append(
            build_store(
                source,
                path,
                resolution_m=resolution_m,
                workers=workers,
                scheduler=scheduler,
                force=force,
                quiet=quiet,
                max_pixels=max_pixels,
            )
        )
    return results
