"""Summaries of tile stores for `uvilar maps info`."""

from __future__ import annotations

import os
from typing import Any

from uvilar.errors import UvilarError
from uvilar.maps.store import TileStore


def disk_bytes(path: os.PathLike[str] | str) -> tuple[int, int]:
    """(bytes, files) under a folder."""
    total = files = 0
    for root, _, names in os.walk(path):
        for n in names:
            total += os.path.getsize(os.path.join(root, n))
            files += 1
    return total, files


def store_info(store: TileStore) -> dict[str, Any]:
    """The summary of a store; a store missing shard files its metadata lists is an error."""
    missing = store.missing_files()
    if missing:
        raise UvilarError(
            f"tile store {store.path} is missing {len(missing)} shard file(s) that its metadata lists as "
            f"written (e.g. {missing[0]}); rebuild it with `uvilar maps build --force` (or restore the "
            "files from a good copy)"
        )
    m = store.metadata
    g = m.grid
    min_x, min_y, max_x, max_y = g.bounds_m
    size, files = disk_bytes(store.path) if store.local else (None, None)
    area = m.stats.get("area_m2_per_class", {})
    grid_area = (max_x - min_x) * (max_y - min_y)
    return {
        "path": str(store.path) if store.local else store.uri,
        "format_version": m.format_version,
        "crs": m.crs,
        "resolution_m": g.resolution_m,
        "size_px": [g.width_px, g.height_px],
        "extent_m": {"min_x": min_x, "min_y": min_y, "max_x": max_x, "max_y": max_y},
        "area_km2": grid_area / 1e6,
        "rows": m.rows,
        "levels": [
            {
                "factor": lv.factor,
                "array": lv.array,
                "resolution_m": lv.grid.resolution_m,
                "size_px": [lv.grid.width_px, lv.grid.height_px],
                "reader": store.reader(lv.factor),
            }
            for lv in (store.levels[f] for f in store.level_factors)
        ],
        "classes": [
            {
                "name": c.name,
                "kind": c.kind,
                "area_m2": area.get(c.name),
                "share": (area.get(c.name, 0.0) / grid_area) if grid_area else 0.0,
            }
            for c in m.classes
        ],
        "source": m.source,
        "builder_version": m.builder_version,
        "build_time": m.build_time,
        "shards_written": m.stats.get("shards_written"),
        "blocks_total": m.stats.get("blocks_total"),
        "features": m.stats.get("features"),
        # a corridor build (maps build --around): the blocks built, of the grid's; None: the whole grid
        "corridor_blocks": None if store.coverage is None else len(store.coverage),
        "disk_bytes": size,
        "files": files,
    }


def _size(nbytes: int | None, files: int | None) -> str:
    return "remote store" if nbytes is None else f"{nbytes / 2**20:.1f} MiB in {files} files"


def format_info(info: dict[str, Any]) -> str:
    e = info["extent_m"]
    src = info["source"]
    lines = [
        f"store        {info['path']}  (format v{info['format_version']}, built {info['build_time']} "
        f"by uvilar {info['builder_version']})",
        f"source       {src.get('kind', '?')}: {src.get('path', '?')}  sha256 {str(src.get('sha256', ''))[:12]}",
        f"crs          {info['crs']}",
        f"grid         {info['size_px'][0]} × {info['size_px'][1]} px at {info['resolution_m']} m/px, "
        f"rows {info['rows'].replace('_', ' ')}",
        "levels       "
        + "; ".join(
            f"{lv['resolution_m']:g} m/px ({lv['factor']}×, {lv['array']}, {lv['reader']} reader)"
            for lv in info["levels"]
        ),
        f"extent (m)   x {e['min_x']:.2f} … {e['max_x']:.2f}, y {e['min_y']:.2f} … {e['max_y']:.2f} "
        f"({info['area_km2']:.2f} km²)",
        f"on disk      {_size(info['disk_bytes'], info['files'])}; "
        f"{info['shards_written']} of {info['blocks_total']} shards written; {info['features']} features",
        "classes      name                 kind    area (m²)      share",
    ]
    if info.get("corridor_blocks") is not None:
        lines.insert(
            -1,
            f"corridor     built only around the drives: {info['corridor_blocks']} of {info['blocks_total']} blocks; "
            "crops outside them are refused (a full build: maps build without --around)",
        )
    for c in info["classes"]:
        a = c["area_m2"]
        lines.append(
            f"             {c['name']:<20} {c['kind']:<7} {a if a is not None else float('nan'):>12.1f}"
            f"   {100 * c['share']:6.3f} %"
        )
    if src.get("attribution"):
        lines.append(f"attribution  {src['attribution']}")
    return "\n".join(lines)
