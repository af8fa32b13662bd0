"""NuScenesMapSource: every class's features against the devkit's own records and geometry."""

from __future__ import annotations

import json
import logging
from collections import defaultdict
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import shapely
from nuscenes.map_expansion.map_api import NuScenesMap
from shapely.geometry import LineString, Polygon

from uvilar.errors import UvilarError
from uvilar.maps.features import Feature
from uvilar.maps.nuscenes import (
    NuScenesMapSource,
    NuScenesSourceConfig,
    default_hd_taxonomy,
    map_crs,
)

from .conftest import MAP


def _by_class(source: NuScenesMapSource) -> dict[str, list[Feature]]:
    out: dict[str, list[Feature]] = defaultdict(list)
    for f in source.features():
        out[source.taxonomy.class_names[f.class_index]].append(f)
    return out


@pytest.fixture(scope="module")
def features(hd_source: NuScenesMapSource) -> dict[str, list[Feature]]:
    return _by_class(hd_source)


def test_the_real_devkit_loads_every_layer_of_the_generated_map(hd_root: Path) -> None:
    nmap = NuScenesMap(str(hd_root), MAP)
    for layer in [*nmap.non_geometric_layers, "lane_connector"]:
        assert len(getattr(nmap, layer)) > 0, layer
    assert any(p["holes"] for p in nmap.polygon)  # walkway rings and the drivable network
    # 4-lane streets: lanes with divider nodes on their left and on their right
    assert any(lane["left_lane_divider_segment_nodes"] for lane in nmap.lane)
    assert any(lane["right_lane_divider_segment_nodes"] for lane in nmap.lane)
    # connectivity goes both ways and every lane has an arcline path
    for token, conn in nmap.connectivity.items():
        for out in conn["outgoing"]:
            assert token in nmap.connectivity[out]["incoming"]
        assert nmap.get_arcline_path(token)
    assert nmap.get_map_mask(None, 0.0, ["drivable_area"], (100, 100)).any()


def test_source_exposes_frame_classes_and_provenance(hd_source: NuScenesMapSource) -> None:
    assert hd_source.crs == map_crs(MAP)
    names = [c.name for c in hd_source.classes]
    assert names == default_hd_taxonomy().class_names
    for required in (
        "drivable_area",
        "road_segment",
        "lane",
        "lane_centreline",
        "lane_divider",
        "road_divider",
        "road_boundary",
        "ped_crossing",
        "walkway",
        "stop_line",
        "carpark_area",
    ):
        assert required in names
    kinds = {c.name: c.kind for c in hd_source.classes}
    assert kinds["lane"] == "area" and kinds["lane_divider"] == "line"
    assert all(c.rules["width_m"] > 0 for c in hd_source.classes if c.kind == "line")
    d = hd_source.describe()
    assert d["kind"] == "nuscenes" and d["map_name"] == MAP and d["expansion_version"] == "1.3"
    assert len(d["sha256"]) == 64 and d["reader"].startswith("nuscenes-devkit")
    x0, y0, x1, y1 = hd_source.bounds()
    xy = np.array([(n["x"], n["y"]) for n in hd_source.map.node])
    assert x0 < xy[:, 0].min() and x1 > xy[:, 0].max() and y0 < xy[:, 1].min() and y1 > xy[:, 1].max()


@pytest.mark.parametrize(
    "name,layer",
    [
        ("drivable_area", "drivable_area"),
        ("road_segment", "road_segment"),
        ("lane", "lane"),
        ("ped_crossing", "ped_crossing"),
        ("walkway", "walkway"),
        ("stop_line", "stop_line"),
        ("carpark_area", "carpark_area"),
    ],
)
def test_polygon_classes_are_the_devkits_polygons_with_holes(
    hd_source: NuScenesMapSource, features: dict[str, list[Feature]], name: str, layer: str
) -> None:
    nmap = hd_source.map
    if layer == "drivable_area":
        tokens = [t for r in nmap.drivable_area for t in r["polygon_tokens"]]
    else:
        tokens = [r["polygon_token"] for r in getattr(nmap, layer)]
    got = features[name]
    assert len(got) == len(tokens)
    for f, token in zip(got, tokens, strict=True):
        expected = nmap.extract_polygon(token)
        assert f.width_m == 0.0 and f.geometry.equals_exact(expected, 1e-9)
    if layer in ("drivable_area", "walkway"):
        assert sum(len(f.geometry.interiors) for f in got) > 0


@pytest.mark.parametrize("name", ["lane_divider", "road_divider"])
def test_line_classes_are_the_devkits_lines_with_width(
    hd_source: NuScenesMapSource, features: dict[str, list[Feature]], name: str
) -> None:
    records = getattr(hd_source.map, name)
    got = features[name]
    assert len(got) == len(records)
    width = next(c for c in hd_source.taxonomy.hd_classes if c.name == name).width_m
    for f, r in zip(got, records, strict=True):
        assert f.width_m == width
        assert f.geometry.equals_exact(hd_source.map.extract_line(r["line_token"]), 1e-9)


def test_centrelines_follow_discretize_lanes_inside_the_lanes(
    hd_source: NuScenesMapSource, features: dict[str, list[Feature]]
) -> None:
    nmap = hd_source.map
    tokens = [r["token"] for r in nmap.lane + nmap.lane_connector]
    got = features["lane_centreline"]
    assert len(got) == len(tokens)
    ref = nmap.discretize_lanes(tokens, 0.25)
    surfaces = shapely.unary_union([nmap.extract_polygon(r["polygon_token"]) for r in nmap.lane + nmap.lane_connector])
    for f in got:
        token = f.source_id.split("/", 1)[1]
        expected = LineString(np.asarray(ref[token])[:, :2])
        assert f.geometry.hausdorff_distance(expected) <= hd_source.config.centreline_simplify_m + 1e-9
        # the arcline paths run along their lanes (curved connectors included)
        assert surfaces.buffer(0.05).contains(f.geometry)
    # straight lanes are two points, arcs keep their curvature
    assert min(len(f.geometry.coords) for f in got) == 2
    assert max(len(f.geometry.coords) for f in got) > 5


def test_road_boundary_is_the_outline_of_the_drivable_union_in_pieces(
    hd_source: NuScenesMapSource, features: dict[str, list[Feature]]
) -> None:
    nmap = hd_source.map
    union = shapely.unary_union([nmap.extract_polygon(t) for r in nmap.drivable_area for t in r["polygon_tokens"]])
    pieces = features["road_boundary"]
    assert all(p.geometry.length <= hd_source.config.outline_piece_m + 1e-6 for p in pieces)
    merged = shapely.unary_union([p.geometry for p in pieces])
    assert merged.hausdorff_distance(union.boundary) < 1e-6
    assert abs(merged.length - union.boundary.length) < 1e-6
    # internal edges between touching drivable polygons are not boundaries
    assert not any(union.buffer(-0.5).intersects(p.geometry) for p in pieces)


def test_features_can_be_streamed_twice(hd_source: NuScenesMapSource) -> None:
    first = [f.source_id for f in hd_source.features()]
    assert first == [f.source_id for f in hd_source.features()]
    assert hd_source.stats["features"] == len(first)


def _edit(root: Path, edit) -> Path:  # type: ignore[no-untyped-def]
    path = root / "maps" / "expansion" / f"{MAP}.json"
    obj = json.loads(path.read_text())
    edit(obj)
    path.write_text(json.dumps(obj))
    return path


def test_invalid_and_degenerate_records_are_repaired_or_skipped_with_a_warning(
    tmp_path: Path, generator: ModuleType, caplog: pytest.LogCaptureFixture
) -> None:
    generator.generate(tmp_path, MAP, size_m=100.0)

    def add_bad_walkways(obj: dict) -> None:  # type: ignore[type-arg]
        def node(x: float, y: float) -> str:
            t = f"n{len(obj['node'])}"
            obj["node"].append({"token": t, "x": x, "y": y})
            return t

        bowtie = [node(*p) for p in ((10, 10), (20, 20), (20, 10), (10, 20))]
        obj["polygon"].append({"token": "bowtie", "exterior_node_tokens": bowtie, "holes": []})
        obj["polygon"].append({"token": "sliver", "exterior_node_tokens": bowtie[:2], "holes": []})
        obj["walkway"] += [
            {"token": "w-bowtie", "polygon_token": "bowtie"},
            {"token": "w-sliver", "polygon_token": "sliver"},
        ]

    _edit(tmp_path, add_bad_walkways)
    source = NuScenesMapSource(tmp_path, MAP)
    with caplog.at_level(logging.WARNING, logger="uvilar.maps.nuscenes"):
        feats = {f.source_id: f for f in source.features()}
    bowtie = feats["walkway/w-bowtie"].geometry
    assert bowtie.is_valid and abs(bowtie.area - 50.0) < 1e-6  # both triangles of the bow tie
    assert "walkway/w-sliver" not in feats
    assert source.stats["repaired_polygons"] == 1 and source.stats["skipped_records"] == 1
    assert "repaired" in caplog.text


def test_config_rejects_unknown_keys_and_bad_values() -> None:
    with pytest.raises(UvilarError, match="valid options: bounds_margin_m, centreline_simplify_m, outline_piece_m"):
        NuScenesSourceConfig.from_dict({"outline_piece": 5})
    with pytest.raises(UvilarError, match="outline_piece_m must be > 0"):
        NuScenesSourceConfig(outline_piece_m=0.0)


def test_a_drivable_polygon_with_a_hole_keeps_it(
    hd_source: NuScenesMapSource, features: dict[str, list[Feature]]
) -> None:
    network = max(features["drivable_area"], key=lambda f: f.geometry.area).geometry
    assert isinstance(network, Polygon) and len(network.interiors) == 9  # the 3 × 3 city blocks
    hole_centre = Polygon(network.interiors[0]).representative_point()
    assert not network.contains(hole_centre)
