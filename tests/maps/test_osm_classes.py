"""Classes land where the real OSM data puts them (Berlin Siegessäule extract, OSM XML)."""

from __future__ import annotations

import gzip
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pyproj
import pytest
import shapely

from uvilar.maps.build import build_store
from uvilar.maps.osm import OsmSource
from uvilar.maps.store import TileStore, open_store

BERLIN = "berlin-siegessaeule.osm.gz"


@pytest.fixture(scope="module")
def berlin(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> TileStore:
    out = tmp_path_factory.mktemp("berlin") / "berlin.zarr"
    build_store(OsmSource(data_dir / "osm" / BERLIN), out, quiet=True)
    return open_store(out)


@pytest.fixture(scope="module")
def osm_xml(data_dir: Path) -> tuple[dict[int, tuple[float, float]], dict[int, list[int]]]:
    """Node locations and way node lists parsed independently of pyosmium."""
    nodes: dict[int, tuple[float, float]] = {}
    ways: dict[int, list[int]] = {}
    with gzip.open(data_dir / "osm" / BERLIN) as f:
        for _, el in ET.iterparse(f):
            if el.tag == "node":
                nodes[int(el.get("id", 0))] = (float(el.get("lon", 0)), float(el.get("lat", 0)))
            elif el.tag == "way":
                ways[int(el.get("id", 0))] = [int(nd.get("ref", 0)) for nd in el.iter("nd")]
    return nodes, ways


def _pixel(store: TileStore, lon: float, lat: float) -> tuple[int, int]:
    t = pyproj.Transformer.from_crs("EPSG:4326", store.crs, always_xy=True)
    x, y = t.transform(lon, lat)
    u, v = store.grid.world_to_pixel(x, y)
    return int(np.floor(v)), int(np.floor(u))


def _value(store: TileStore, cls: str, row: int, col: int) -> int:
    return int(store.read(row, col, 1, 1)[store.class_index(cls), 0, 0])


def _way_polygon_px(store: TileStore, osm_xml: tuple, way_id: int) -> shapely.Polygon:
    nodes, ways = osm_xml
    t = pyproj.Transformer.from_crs("EPSG:4326", store.crs, always_xy=True)
    lon, lat = np.array([nodes[n] for n in ways[way_id]]).T
    u, v = store.grid.world_to_pixel(*t.transform(lon, lat))
    return shapely.Polygon(np.stack([u, v], axis=1))


def test_tree_node_is_a_disc(berlin: TileStore, osm_xml: tuple) -> None:
    nodes, _ = osm_xml
    row, col = _pixel(berlin, *nodes[21487172])  # natural=tree
    assert _value(berlin, "tree", row, col) == 255
    # 3 m crown: 2.5 m (10 px) away is outside
    assert _value(berlin, "tree", row + 10, col) == 0
    assert _value(berlin, "tree", row, col - 10) == 0


def test_crossing_node(berlin: TileStore, osm_xml: tuple) -> None:
    nodes, _ = osm_xml
    row, col = _pixel(berlin, *nodes[197687096])  # highway=crossing
    assert _value(berlin, "crossing", row, col) == 255


def test_building_footprint_area_and_outline(berlin: TileStore, osm_xml: tuple) -> None:
    poly = _way_polygon_px(berlin, osm_xml, 56226088)  # the Siegessäule's base building
    minx, miny, maxx, maxy = (int(v) for v in poly.bounds)
    win = berlin.read(miny - 5, minx - 5, maxy - miny + 10, maxx - minx + 10)
    footprint = win[berlin.class_index("building")].astype(np.float64) / 255.0
    expected_px = poly.area
    assert footprint.sum() == pytest.approx(expected_px, rel=0.03)
    inside = poly.representative_point()
    assert _value(berlin, "building", int(inside.y), int(inside.x)) == 255
    # the outline channel runs along the polygon's edge, not through its interior
    outline = win[berlin.class_index("building_outline")] > 128
    rows, cols = np.nonzero(outline)
    pts = shapely.points(cols + minx - 5 + 0.5, rows + miny - 5 + 0.5)
    assert np.max(shapely.distance(poly.exterior, pts)) < 2.0


def test_wide_road_from_lanes(berlin: TileStore, osm_xml: tuple) -> None:
    # way 4413638 (Großer Stern, lanes=6) is drawn 6 × 3.25 = 19.5 m wide: 8.5 m either
    # side of its axis is road all along it (exact widths: test_osm_build.py)
    nodes, ways = osm_xml
    t = pyproj.Transformer.from_crs("EPSG:4326", berlin.crs, always_xy=True)
    lon, lat = np.array([nodes[n] for n in ways[4413638]]).T
    line = shapely.LineString(np.stack(t.transform(lon, lat), axis=1))
    road = berlin.class_index("road")
    for s in np.linspace(0.1, 0.9, 9):
        p = line.interpolate(s * line.length)
        q = line.interpolate(s * line.length + 0.5)
        d = np.array([q.x - p.x, q.y - p.y])
        n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        for off in (0.0, 8.5, -8.5):
            u, v = berlin.grid.world_to_pixel(p.x + off * n[0], p.y + off * n[1])
            assert berlin.read(int(v), int(u), 1, 1)[road, 0, 0] == 255


def test_every_class_of_the_extract_is_drawn(berlin: TileStore) -> None:
    px = berlin.metadata.stats["pixels_per_class"]
    for name in (
        "road",
        "road_centreline",
        "footway",
        "cycleway",
        "crossing",
        "building",
        "building_outline",
        "parking",
        "water",
        "vegetation",
        "barrier",
        "tree",
        "street_furniture",
    ):
        assert px[name] > 0, name


def test_compiled_tag_matcher_gives_what_the_rules_give(data_dir: Path) -> None:
    """Every tag set of the extract (and variations of widths and lanes) gets the same classes and
    widths from the compiled, memoized matcher as from matching rule by rule, twice over."""
    from uvilar.maps.taxonomy import default_osm_taxonomy

    tax = default_osm_taxonomy()
    tag_sets: list[dict[str, str]] = []
    with gzip.open(data_dir / "osm" / BERLIN) as f:
        for _, el in ET.iterparse(f):
            tags = {t.get("k", ""): t.get("v", "") for t in el.findall("tag")}
            if tags:
                tag_sets.append(tags)
    tag_sets += [
        {"highway": "residential", "width": "7.5 m"},
        {"highway": "primary", "lanes": "3"},
        {"highway": "service", "lanes": "x", "name": "y"},
        {"building": "no"},
        {"area": "yes"},
    ]
    for geometry in ("line", "area", "point"):
        matcher = tax.matcher(geometry)
        for _ in range(2):  # the second pass answers from the memo
            for tags in tag_sets:
                expected = tuple(
                    (r.class_index, r.outline_m if geometry == "area" else r.line_width_m(tags))
                    for r in tax.match(geometry, tags)
                )
                assert matcher(tags) == expected, tags
