"""Seeded generator of a small city as GeoJSON (RFC 7946 and a legacy projected ``crs`` variant).

A street grid as road polygons (``kind=road``, ``surface`` and ``lanes`` properties), zebra
crossings at some junctions (``kind=crossing``), building footprints with a courtyard hole or as a
MultiPolygon (``kind=building``, ``levels`` a number, ``public`` a boolean), lane dividers as
LineStrings (``kind=divider``), lamp posts as Points (``kind=pole``) and one GeometryCollection; a
few features carry properties that match nothing (null, a list, an object). Coordinates are WGS84
around ``centre_lonlat`` laid out in a local tangent plane (``pyproj.Geod``); the ``utm`` variant
holds the same features in ETRS89 / UTM 32N (EPSG:25832) with a legacy ``crs`` member, as older
GDAL exports write it. ``taxonomy.json`` maps ``kind`` to the store's classes.

Usage: ``python tests/data/generate_geojson.py [OUT_DIR]`` (default: tests/data/geojson/)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import Geod, Transformer

GEOD = Geod(ellps="WGS84")
CENTRE = (8.4037, 49.0069)  # Karlsruhe
UTM = "EPSG:25832"

TAXONOMY: dict[str, Any] = {
    "name": "geojson-city",
    "version": 1,
    "description": "the GeoJSON fixture's classes: each class's rules match the 'kind' property",
    "classes": [
        {"name": "road", "kind": "area", "color": "#6e6e6e", "rules": [{"geometry": "area", "tags": {"kind": "road"}}]},
        {
            "name": "crossing",
            "kind": "area",
            "color": "#f0f0f0",
            "rules": [{"geometry": "area", "tags": {"kind": "crossing"}}],
        },
        {
            "name": "building",
            "kind": "area",
            "color": "#b04030",
            "rules": [{"geometry": "area", "tags": {"kind": "building"}}],
        },
        {
            "name": "divider",
            "kind": "line",
            "color": "#ffd700",
            "rules": [{"geometry": "line", "tags": {"kind": "divider"}, "width_m": 2.0}],
        },
        {
            "name": "pole",
            "kind": "point",
            "color": "#202020",
            "rules": [{"geometry": "point", "tags": {"kind": "pole"}, "width_m": 3.0}],
        },
    ],
}


def _lonlat(east_m: float, north_m: float) -> list[float]:
    lon, lat, _ = GEOD.fwd(CENTRE[0], CENTRE[1], 90.0, east_m)
    lon, lat, _ = GEOD.fwd(lon, lat, 0.0, north_m)
    return [round(float(lon), 9), round(float(lat), 9)]


def _ring(points: list[tuple[float, float]]) -> list[list[float]]:
    ring = [_lonlat(x, y) for x, y in points]
    return [*ring, ring[0]]


def _rect(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]  # counter-clockwise (RFC 7946 outer rings)


def _feature(geometry: dict[str, Any], **props: Any) -> dict[str, Any]:
    return {"type": "Feature", "geometry": geometry, "properties": props}


def features(seed: int = 0, half_size_m: float = 300.0, block_m: float = 100.0) -> list[dict[str, Any]]:
    """The city's features (WGS84)."""
    rng = np.random.default_rng(seed)
    out: list[dict[str, Any]] = []
    streets = np.arange(-half_size_m, half_size_m + 1, block_m)
    road_w = 10.0
    for i, s in enumerate(streets):  # east-west and north-south streets
        for horizontal in (True, False):
            box = (
                (-half_size_m, s - road_w / 2, half_size_m, s + road_w / 2)
                if horizontal
                else (s - road_w / 2, -half_size_m, s + road_w / 2, half_size_m)
            )
            out.append(
                _feature(
                    {"type": "Polygon", "coordinates": [_ring(_rect(*box))]},
                    kind="road",
                    surface="asphalt",
                    lanes=int(rng.integers(1, 4)),
                    name=f"street {i}{'h' if horizontal else 'v'}",
                )
            )
            line = [(-half_size_m, s), (half_size_m, s)] if horizontal else [(s, -half_size_m), (s, half_size_m)]
            out.append(
                _feature(
                    {"type": "LineString", "coordinates": [_lonlat(x, y) for x, y in line]},
                    kind="divider",
                    dashed=bool(rng.integers(0, 2)),
                )
            )
    for x in streets[1:-1]:
        for y in streets[1:-1]:
            if rng.random() < 0.5:
                cx = x + road_w / 2 + 3.0
                out.append(
                    _feature(
                        {
                            "type": "Polygon",
                            "coordinates": [_ring(_rect(cx, y - road_w / 2, cx + 4.0, y + road_w / 2))],
                        },
                        kind="crossing",
                    )
                )
            out.append(_feature({"type": "Point", "coordinates": _lonlat(x + 8.0, y + 8.0)}, kind="pole", height_m=6.5))
    for bx in streets[:-1]:
        for by in streets[:-1]:
            x0, y0 = bx + road_w / 2 + 8.0, by + road_w / 2 + 8.0
            x1, y1 = bx + block_m - road_w / 2 - 8.0, by + block_m - road_w / 2 - 8.0
            shape_kind = rng.integers(0, 3)
            if shape_kind == 0:  # a courtyard building: a polygon with a hole
                hole = _rect(x0 + 20, y0 + 20, x1 - 20, y1 - 20)[::-1]  # clockwise
                geom = {"type": "Polygon", "coordinates": [_ring(_rect(x0, y0, x1, y1)), _ring(hole)]}
            elif shape_kind == 1:  # two buildings in one MultiPolygon
                xm = (x0 + x1) / 2
                geom = {
                    "type": "MultiPolygon",
                    "coordinates": [[_ring(_rect(x0, y0, xm - 4, y1))], [_ring(_rect(xm + 4, y0, x1, y1))]],
                }
            else:
                geom = {"type": "Polygon", "coordinates": [_ring(_rect(x0, y0, x1, y1))]}
            out.append(_feature(geom, kind="building", levels=int(rng.integers(1, 8)), public=bool(rng.random() < 0.2)))
    # a pole and a building in one GeometryCollection; properties that match no rule
    out.append(
        _feature(
            {
                "type": "GeometryCollection",
                "geometries": [
                    {"type": "Point", "coordinates": _lonlat(-half_size_m + 30, -half_size_m + 30)},
                    {
                        "type": "LineString",
                        "coordinates": [_lonlat(-half_size_m + 20, 0), _lonlat(-half_size_m + 40, 0)],
                    },
                ],
            },
            kind="pole",
        )
    )
    out.append(_feature({"type": "Point", "coordinates": _lonlat(1, 1)}, kind=None, tags=["a"], meta={"x": 1}))
    out.append(_feature(None, kind="road"))  # a feature without geometry (allowed by RFC 7946)
    return out


def _to_utm(geometry: Any, fwd: Transformer) -> Any:
    if isinstance(geometry, dict):
        if geometry.get("type") == "GeometryCollection":
            return {**geometry, "geometries": [_to_utm(g, fwd) for g in geometry["geometries"]]}
        return {**geometry, "coordinates": _to_utm(geometry["coordinates"], fwd)}
    if isinstance(geometry, list) and geometry and isinstance(geometry[0], float):
        x, y = fwd.transform(geometry[0], geometry[1])
        return [round(float(x), 4), round(float(y), 4)]
    return [_to_utm(g, fwd) for g in geometry]


def generate(out_dir: str | Path, seed: int = 0) -> dict[str, Path]:
    """Write ``city.geojson`` (WGS84), ``city-utm.geojson`` (EPSG:25832, legacy ``crs`` member) and
    ``taxonomy.json`` into ``out_dir``; return their paths by name."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    feats = features(seed)
    paths = {"city": out / "city.geojson", "utm": out / "city-utm.geojson", "taxonomy": out / "taxonomy.json"}
    paths["city"].write_text(json.dumps({"type": "FeatureCollection", "features": feats}, indent=0) + "\n")
    fwd = Transformer.from_crs("EPSG:4326", UTM, always_xy=True)
    utm = [{**f, "geometry": None if f["geometry"] is None else _to_utm(f["geometry"], fwd)} for f in feats]
    legacy = {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::25832"}}
    paths["utm"].write_text(json.dumps({"type": "FeatureCollection", "crs": legacy, "features": utm}, indent=0) + "\n")
    paths["taxonomy"].write_text(json.dumps(TAXONOMY, indent=1) + "\n")
    return paths


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent / "geojson"
    for name, path in generate(target).items():
        print(f"{name}: {path}")
