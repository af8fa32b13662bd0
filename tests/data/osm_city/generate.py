"""Seeded generator of a small city as an OpenStreetMap XML extract (the real `.osm` format).

A street grid (``highway=residential``, every ``block_m`` metres, with ``width`` / ``lanes`` tags
on some), one ``highway=primary`` way through the given route points (a drive's positions),
building footprints in the blocks (``building=yes``), a park (``leisure=park``) and trees
(``natural=tree`` nodes). Coordinates are WGS84 around ``centre_lonlat``, laid out in a local
tangent plane (``pyproj.Geod``), so the extract is read by pyosmium like a Geofabrik download
and builds with ``uvilar maps build``.

Usage: ``python tests/data/osm_city/generate.py OUT.osm LON LAT``
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from pyproj import Geod

GEOD = Geod(ellps="WGS84")


def _lonlat(centre: tuple[float, float], east_m: float, north_m: float) -> tuple[float, float]:
    lon, lat, _ = GEOD.fwd(centre[0], centre[1], 90.0, east_m)
    lon, lat, _ = GEOD.fwd(lon, lat, 0.0, north_m)
    return float(lon), float(lat)


def generate(
    out: str | Path,
    centre_lonlat: tuple[float, float],
    half_size_m: float = 400.0,
    block_m: float = 80.0,
    route_lonlat: Sequence[tuple[float, float]] = (),
    seed: int = 0,
) -> Path:
    """Write the extract to ``out`` (``.osm``) and return its path."""
    rng = np.random.default_rng(seed)
    nodes: list[str] = []
    ways: list[str] = []
    next_id = iter(range(1, 10**9))

    def node(lon: float, lat: float, tags: dict[str, str] | None = None) -> int:
        i = next(next_id)
        body = "".join(f'<tag k="{k}" v="{v}"/>' for k, v in (tags or {}).items())
        nodes.append(
            f'<node id="{i}" version="1" lat="{lat:.9f}" lon="{lon:.9f}">{body}</node>'
            if body
            else f'<node id="{i}" version="1" lat="{lat:.9f}" lon="{lon:.9f}"/>'
        )
        return i

    def way(refs: Sequence[int], tags: dict[str, str]) -> None:
        i = next(next_id)
        nd = "".join(f'<nd ref="{r}"/>' for r in refs)
        tg = "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items())
        ways.append(f'<way id="{i}" version="1">{nd}{tg}</way>')

    h = half_size_m
    lines = np.arange(-h, h + 1e-6, block_m)
    for k, c in enumerate(lines):
        tags = {"highway": "residential", "name": f"Street {k}"}
        if k % 3 == 1:
            tags["width"] = "9"
        elif k % 3 == 2:
            tags["lanes"] = "2"
        way([node(*_lonlat(centre_lonlat, c, n)) for n in (-h, 0.0, h)], tags)  # north–south
        way([node(*_lonlat(centre_lonlat, e, c)) for e in (-h, 0.0, h)], dict(tags, name=f"Avenue {k}"))
    if len(route_lonlat) >= 2:
        way([node(lon, lat) for lon, lat in route_lonlat], {"highway": "primary", "lanes": "2"})
    for bx in lines[:-1]:
        for by in lines[:-1]:
            if rng.random() < 0.2:
                continue
            w, d = rng.uniform(15, 30, size=2)
            x0, y0 = bx + 12 + rng.uniform(0, block_m - 24 - w), by + 12 + rng.uniform(0, block_m - 24 - d)
            ring = [
                node(*_lonlat(centre_lonlat, x, y)) for x, y in ((x0, y0), (x0 + w, y0), (x0 + w, y0 + d), (x0, y0 + d))
            ]
            way([*ring, ring[0]], {"building": "yes"})
    park = [
        node(*_lonlat(centre_lonlat, x, y))
        for x, y in ((12, 12), (block_m - 12, 12), (block_m - 12, block_m - 12), (12, block_m - 12))
    ]
    way([*park, park[0]], {"leisure": "park"})
    for _ in range(40):
        node(*_lonlat(centre_lonlat, *rng.uniform(-h, h, size=2)), {"natural": "tree"})
    lo = _lonlat(centre_lonlat, -h - 50, -h - 50)
    hi = _lonlat(centre_lonlat, h + 50, h + 50)
    text = (
        "<?xml version='1.0' encoding='UTF-8'?>\n<osm version=\"0.6\" generator=\"uvilar tests\">\n"
        f'<bounds minlat="{lo[1]:.9f}" minlon="{lo[0]:.9f}" maxlat="{hi[1]:.9f}" maxlon="{hi[0]:.9f}"/>\n'
        + "\n".join(nodes)
        + "\n"
        + "\n".join(ways)
        + "\n</osm>\n"
    )
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


if __name__ == "__main__":
    print(generate(sys.argv[1], (float(sys.argv[2]), float(sys.argv[3]))))
