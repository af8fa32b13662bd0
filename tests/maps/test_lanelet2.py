"""The Lanelet2 map source against an independent reading of the same map, and end to end.

The peer: the committed fixture parsed with ``xml.etree`` (not pyosmium), its lanelets' polygons
(left bound, then the right bound reversed) and multipolygons built with shapely, projected with
pyproj's UTM minus the origin's UTM coordinates (lanelet2's ``UtmProjector``; checked against the
``lanelet2`` package itself where it is installed), rasterized by pixel-centre tests. Areas are
compared by IoU, lines (1–2 px wide) by IoU at one pixel's tolerance; the best alignment of all
classes pooled must be at zero shift.
"""

from __future__ import annotations

import csv
import importlib.util
import itertools
import json
import logging
import sys
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import cv2
import numpy as np
import pytest
import shapely
import yaml
from pyproj import Transformer
from shapely.geometry import LineString, Polygon

from uvilar.datasets.samples import read_sample_set
from uvilar.errors import UvilarError
from uvilar.maps.build import build_store
from uvilar.maps.lanelet2 import SOURCE, Lanelet2Source, utm_offset_crs
from uvilar.maps.store import TileStore, open_store

REPO = Path(__file__).resolve().parents[2]
FIXTURE = REPO / "tests" / "data" / "lanelet2" / "map.osm"
ORIGIN = (49.0, 8.4)
WINDOW_PX = 200  # 50 m at 0.25 m/px
ROAD = {"road", "highway", "play_street", "emergency_lane", "bus_lane", "exit"}
LINE_TYPES = {
    "stop_line": (lambda t: t.get("type") == "stop_line", 0.5),
    "lane_divider_dashed": (
        lambda t: t.get("type") in ("line_thin", "line_thick") and "dashed" in t.get("subtype", ""),
        0.3,
    ),
    "lane_divider_solid": (
        lambda t: t.get("type") in ("line_thin", "line_thick") and "solid" in t.get("subtype", ""),
        0.3,
    ),
    "road_boundary": (
        lambda t: t.get("type") in ("curbstone", "road_border", "guard_rail", "wall", "fence", "jersey_barrier"),
        0.3,
    ),
}


def load_generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "uvilar_test_generate_lanelet2", REPO / "tests/data/generate_lanelet2.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def source() -> Lanelet2Source:
    return SOURCE.open(FIXTURE, taxonomy=None, crs=None, bbox_lonlat=None, options={"origin": "49.0,8.4"})


@pytest.fixture(scope="module")
def store(source: Lanelet2Source, tmp_path_factory: pytest.TempPathFactory) -> TileStore:
    out = tmp_path_factory.mktemp("lanelet2") / "map.zarr"
    build_store(source, out, resolution_m=0.25, quiet=True)
    return open_store(out)


def peer_geometry(path: Path) -> dict[str, list[shapely.Geometry]]:
    """The classes of the default taxonomy read independently (ElementTree + pyproj UTM + shapely)."""
    root = ET.parse(path).getroot()
    to_utm = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    e0, n0 = to_utm.transform(ORIGIN[1], ORIGIN[0])
    nodes = {}
    for n in root.iter("node"):
        e, no = to_utm.transform(float(n.get("lon")), float(n.get("lat")))
        nodes[n.get("id")] = (e - e0, no - n0)
    ways, way_tags = {}, {}
    for w in root.iter("way"):
        ways[w.get("id")] = np.array([nodes[nd.get("ref")] for nd in w.iter("nd")])
        way_tags[w.get("id")] = {t.get("k"): t.get("v") for t in w.iter("tag")}
    out: dict[str, list[shapely.Geometry]] = {"drivable_area": [], "ped_crossing": [], "lane_centreline": []}
    for name in LINE_TYPES:
        out[name] = [LineString(ways[i]) for i, t in way_tags.items() if LINE_TYPES[name][0](t)]
    for r in root.iter("relation"):
        tags = {t.get("k"): t.get("v") for t in r.iter("tag")}
        role = {m.get("role"): m.get("ref") for m in r.iter("member")}
        if tags.get("type") == "lanelet":
            left, right = ways[role["left"]], ways[role["right"]]
            if np.hypot(*(left[0] - right[0])) > np.hypot(*(left[0] - right[-1])):
                right = right[::-1]
            poly = Polygon(np.concatenate([left, right[::-1]]))
            subtype = tags.get("subtype", "road")
            if subtype in ROAD:
                out["drivable_area"].append(poly)
                n = 60
                mid = [
                    (
                        LineString(left).interpolate(f, normalized=True),
                        LineString(right).interpolate(f, normalized=True),
                    )
                    for f in np.linspace(0, 1, n)
                ]
                out["lane_centreline"].append(LineString([((a.x + b.x) / 2, (a.y + b.y) / 2) for a, b in mid]))
            elif subtype == "crosswalk":
                out["ped_crossing"].append(poly)
        elif tags.get("type") == "multipolygon" and tags.get("subtype") == "parking":
            members = [(m.get("role"), ways[m.get("ref")]) for m in r.iter("member")]
            outer = np.concatenate(
                [w if k == 0 else w[1:] for k, (_, w) in enumerate(x for x in members if x[0] == "outer")]
            )
            holes = [w for role_, w in members if role_ == "inner"]
            out["drivable_area"].append(Polygon(outer, holes))
    return out


def _windows(store: TileStore, drivable: shapely.Geometry, n: int) -> list[tuple[int, int]]:
    rng = np.random.default_rng(3)
    x0, y0, x1, y1 = drivable.bounds
    out: list[tuple[int, int]] = []
    while len(out) < n:
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        if drivable.contains(shapely.Point(x, y)):
            u, v = store.grid.world_to_pixel(x, y)
            out.append((int(v) - WINDOW_PX // 2, int(u) - WINDOW_PX // 2))
    return out


def test_the_store_frame_is_lanelet2s_utm_projector(source: Lanelet2Source) -> None:
    lanelet2 = pytest.importorskip("lanelet2")
    from lanelet2.projection import UtmProjector

    projector = UtmProjector(lanelet2.io.Origin(*ORIGIN))
    lonlat = source.map.node_lonlat[::50]
    theirs = np.array(
        [[p.x, p.y] for p in (projector.forward(lanelet2.core.GPSPoint(la, lo, 0.0)) for lo, la in lonlat)]
    )
    x, y = Transformer.from_crs("EPSG:4326", source.crs, always_xy=True).transform(lonlat[:, 0], lonlat[:, 1])
    assert np.abs(np.stack([x, y], axis=1) - theirs).max() < 1e-3
    # and the map holds no error lanelet2's own loader reports
    assert (
        SOURCE.open(
            FIXTURE, taxonomy=None, crs=None, bbox_lonlat=None, options={"origin": "49.0,8.4", "validate": "yes"}
        ).validation_errors
        == []
    )


def test_classes_match_an_independent_rasterization(source: Lanelet2Source, store: TileStore) -> None:
    peer = peer_geometry(FIXTURE)
    drivable = shapely.unary_union(peer["drivable_area"])
    windows = _windows(store, drivable, 10)
    g, res = store.grid, store.resolution_m
    kernel = np.ones((3, 3), np.uint8)
    shifts = [(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1)]
    shifted = {s: np.zeros(2) for s in shifts}
    scores = {}
    for name, geoms in peer.items():
        width = LINE_TYPES.get(name, (None, 0.5 if name == "lane_centreline" else 0.0))[1]
        geom = shapely.unary_union(geoms)
        # lines: pixels within half the width plus half a pixel of the line (cv2's strokes are ±1 px)
        ref_geom = geom if width == 0 else geom.buffer(max(width, res) / 2 + res / 2, cap_style="flat")
        inter = union = tol_hit = tol_total = 0
        for row0, col0 in windows:
            full = store.read(row0 - 1, col0 - 1, WINDOW_PX + 2, WINDOW_PX + 2)[store.class_index(name)] >= 128
            mine = full[1:-1, 1:-1]
            cols, rows = np.meshgrid(np.arange(col0, col0 + WINDOW_PX) + 0.5, np.arange(row0, row0 + WINDOW_PX) + 0.5)
            x, y = g.pixel_to_world(cols, rows)
            window = shapely.box(x.min() - 1, y.min() - 1, x.max() + 1, y.max() + 1).intersection(ref_geom)
            shapely.prepare(window)
            theirs = shapely.contains_xy(window, x, y)
            inter += int((mine & theirs).sum())
            union += int((mine | theirs).sum())
            near_theirs = cv2.dilate(theirs.astype(np.uint8), kernel) > 0
            near_mine = cv2.dilate(mine.astype(np.uint8), kernel) > 0
            tol_hit += int((mine & near_theirs).sum() + (theirs & near_mine).sum())
            tol_total += int(mine.sum() + theirs.sum())
            for dv, du in shifts:
                moved = full[1 - dv : 1 - dv + WINDOW_PX, 1 - du : 1 - du + WINDOW_PX]
                shifted[dv, du] += [(moved & theirs).sum(), (moved | theirs).sum()]
        assert union > 300, f"{name}: the windows hold too little to compare"
        scores[name] = inter / union if width == 0 else tol_hit / tol_total
    for name, score in scores.items():
        assert score >= 0.95, f"{name}: IoU {score:.4f} ({scores})"
    iou = {s: v[0] / v[1] for s, v in shifted.items()}
    assert max(iou, key=iou.__getitem__) == (0, 0), iou


def test_lanelets_and_areas_are_merged_and_holes_kept(source: Lanelet2Source, store: TileStore) -> None:
    da = store.class_index("drivable_area")
    # the parking area's hole (x0 + 12..18, y0 + 8..12 before the 17° turn) stays empty inside
    x0 = y0 = -80.0 + 3.5 + 6.0
    c, s = np.cos(np.radians(17.0)), np.sin(np.radians(17.0))
    hx, hy = x0 + 15.0, y0 + 10.0
    wx, wy = c * hx - s * hy, s * hx + c * hy
    u, v = store.grid.world_to_pixel(wx, wy)
    assert store.read(int(v) - 2, int(u) - 2, 4, 4)[da].max() == 0
    px, py = x0 + 5.0, y0 + 5.0
    u, v = store.grid.world_to_pixel(c * px - s * py, s * px + c * py)
    assert store.read(int(v) - 2, int(u) - 2, 4, 4)[da].min() == 255
    # the two lanelets of a street share their centre marking: no seam along it
    ux, uy = store.grid.world_to_pixel(c * 40.0, s * 40.0)  # on the middle east-west street's centre line
    assert store.read(int(uy) - 3, int(ux) - 3, 6, 6)[da].min() == 255


def test_the_committed_fixture_is_what_the_seeded_generator_writes(tmp_path: Path) -> None:
    gen = load_generator()
    assert gen.generate(tmp_path / "map.osm").read_bytes() == FIXTURE.read_bytes()
    table = gen.generate_drive(tmp_path / "drive")
    assert table.read_bytes() == (FIXTURE.parent / "drive" / "drive.csv").read_bytes()
    assert sum(p.stat().st_size for p in FIXTURE.parent.rglob("*") if p.is_file()) < 1_000_000


def test_origin_from_a_georeference_element_and_from_crs(tmp_path: Path) -> None:
    path = load_generator().generate(tmp_path / "georef.osm", georeference=True)
    src = SOURCE.open(path, taxonomy=None, crs=None, bbox_lonlat=None, options={})
    assert "+proj=utm" in src.crs and "+zone=32" in src.crs
    x0, y0, _, _ = src.bounds()
    assert 450_000 < x0 < 500_000 and 5_400_000 < y0 < 5_450_000  # plain UTM 32N metres
    given = SOURCE.open(FIXTURE, taxonomy=None, crs="EPSG:25832", bbox_lonlat=None, options={})
    assert given.crs == "EPSG:25832"
    assert (
        utm_offset_crs(*ORIGIN)
        == SOURCE.open(FIXTURE, taxonomy=None, crs=None, bbox_lonlat=None, options={"origin": "49.0,8.4"}).crs
    )


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({}, "has no projector origin: pass --source-option origin=LAT,LON"),
        ({"origin": "49.0"}, "is not LAT,LON in degrees"),
        ({"origin": "49.0,8.4", "orgin": "1"}, "unknown --source-option 'orgin' for lanelet2; it accepts: origin="),
        ({"origin": "49.0,8.4", "validate": "maybe"}, "validate=maybe: give yes or no"),
        ({"origin": "52.5,13.4"}, "km from the origin 52.5,13.4"),
    ],
)
def test_bad_options_are_one_line_errors(options: dict[str, str], message: str) -> None:
    with pytest.raises(UvilarError, match=message) as e:
        SOURCE.open(FIXTURE, taxonomy=None, crs=None, bbox_lonlat=None, options=options)
    assert "\n" not in str(e.value)


def test_negative_josm_ids_read_as_the_same_map(
    tmp_path: Path, source: Lanelet2Source, caplog: pytest.LogCaptureFixture
) -> None:
    path = load_generator().generate(tmp_path / "josm.osm", negative_ids=True)
    neg = SOURCE.open(path, taxonomy=None, crs=None, bbox_lonlat=None, options={"origin": "49.0,8.4"})
    with caplog.at_level(logging.WARNING):
        a = [(f.class_index, f.geometry.wkt) for f in neg.features()]
    b = [(f.class_index, f.geometry.wkt) for f in source.features()]
    assert len(a) == len(b) > 50
    assert shapely.unary_union([shapely.from_wkt(w) for k, w in a if k == 0]).equals_exact(
        shapely.unary_union([shapely.from_wkt(w) for k, w in b if k == 0]), 1e-6
    )
    assert not caplog.records


@pytest.mark.slow
@pytest.mark.usefixtures("one_torch_thread")
def test_lanelet2_store_to_fine_set_train_and_evaluate(
    tmp_path: Path, source: Lanelet2Source, tiny_run_config: Callable[..., dict[str, Any]]
) -> None:
    """Your own drive over your own Lanelet2 map: the map → store, a custom table (poses in the map's
    lanelet2 frame) → fine set → train a step → evaluate."""
    from uvilar.cli.main import main

    store = build_store(source, tmp_path / "map.zarr", resolution_m=0.5, quiet=True).path
    sset = tmp_path / "fine"
    table = REPO / "tests" / "data" / "lanelet2" / "drive" / "drive.csv"
    args = ["datasets", "prepare", "custom", "--table", str(table), "--store", str(store), "--noise", "fine"]
    assert main([*args, "--crop-size-m", "64", "--out", str(sset), "--quiet"]) == 0
    samples = read_sample_set(sset).samples
    assert len(samples) == 8
    # the drive lies on the map's eastbound lane: the store's drivable area under every pose
    st = open_store(store)
    for s in samples:
        u, v = st.grid.world_to_pixel(*s.frame.pose[:2])
        assert st.read(int(v), int(u), 1, 1)[st.class_index("drivable_area"), 0, 0] == 255
    config = tmp_path / "tiny.yaml"
    run = tiny_run_config(data={"map_resolution_m": 1.0}, pose_range_m=4.0, pose_range_deg=4.0)
    config.write_text(yaml.safe_dump(run))
    out = tmp_path / "run"
    train = ["train", "--data", str(sset), "--config", str(config), "--train-split", "all", "--no-val"]
    assert main([*train, "--out", str(out), "--max-steps", "1", "-q"]) == 0
    pred = tmp_path / "pred"
    ckpt = str(out / "checkpoints" / "best.pt")
    assert (
        main(["evaluate", "--checkpoint", ckpt, "--data", str(sset), "--split", "all", "--out", str(pred), "-q"]) == 0
    )
    summary = json.loads((pred / "evaluation.json").read_text())["summary"]
    assert summary["num_frames"] == 8 and np.isfinite(summary["orientation_deg_mae"])


@pytest.mark.parametrize(
    ("lat", "lon", "square"),
    # GeographicLib's MGRS test points (MGRS::Forward): 38SMB4414084706, 31NAA6602100000, 44PKU7177565663
    [(33.3, 44.4, "38SMB"), (0.0, 0.0, "31NAA"), (12.3456, 78.9012, "44PKU")],
)
def test_mgrs_squares_are_geographiclibs(lat: float, lon: float, square: str) -> None:
    from pyproj import Proj

    from uvilar.maps.lanelet2 import mgrs_square, utm_zone

    zone = utm_zone(lat, lon)
    e, n = Proj(proj="utm", zone=zone, ellps="WGS84")(lon, lat)
    assert mgrs_square(zone, e, n, lat) == square


def test_autoware_mgrs_frame_is_utm_modulo_100_km(tmp_path: Path) -> None:
    """Autoware's MGRSProjector: x, y = fmod(UTM easting, 1e5), fmod(UTM northing, 1e5) of the grid square."""
    from pyproj import Proj

    path = load_generator().generate(tmp_path / "autoware.osm", origin=(33.3, 44.4))
    src = SOURCE.open(path, taxonomy=None, crs=None, bbox_lonlat=None, options={"mgrs": "38SMB"})
    lon, lat = src.map.node_lonlat[::40].T
    e, n = Proj(proj="utm", zone=38, ellps="WGS84")(lon, lat)
    x, y = Transformer.from_crs("EPSG:4326", src.crs, always_xy=True).transform(lon, lat)
    assert np.abs(x - np.fmod(e, 1e5)).max() < 1e-3 and np.abs(y - np.fmod(n, 1e5)).max() < 1e-3
    with pytest.raises(UvilarError, match="lies in MGRS square 38SMB, not in 38SMC"):
        SOURCE.open(path, taxonomy=None, crs=None, bbox_lonlat=None, options={"mgrs": "38SMC"})
    with pytest.raises(UvilarError, match="is not an MGRS 100 km square"):
        SOURCE.open(path, taxonomy=None, crs=None, bbox_lonlat=None, options={"mgrs": "SMB"})
    with pytest.raises(UvilarError, match="origin and mgrs name two projectors"):
        SOURCE.open(path, taxonomy=None, crs=None, bbox_lonlat=None, options={"mgrs": "38SMB", "origin": "33.3,44.4"})


def test_the_cli_builds_a_lanelet2_store_and_lists_the_source(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from uvilar.cli.main import main

    out = tmp_path / "cli.zarr"
    args = ["maps", "build", "--source", "lanelet2", str(FIXTURE), "--source-option", "origin=49.0,8.4"]
    assert main([*args, "--out", str(out), "--quiet"]) == 0
    st = open_store(out)
    assert st.metadata.source["kind"] == "lanelet2" and st.crs == utm_offset_crs(*ORIGIN)
    assert st.class_names[0] == "drivable_area"
    capsys.readouterr()
    assert main(["maps", "sources"]) == 0
    assert "lanelet2" in capsys.readouterr().out
    assert main([*args[:-1], "orgin=49.0,8.4", "--out", str(tmp_path / "bad.zarr"), "--quiet"]) == 1
    assert "unknown --source-option 'orgin' for lanelet2" in capsys.readouterr().err


def test_a_bbox_cuts_the_map_to_it(tmp_path: Path, source: Lanelet2Source) -> None:
    """--bbox (west, south, east, north): the store stops at the box; inside it, the map is the whole map's."""
    lon, lat = source.map.node_lonlat.mean(axis=0)
    box = (lon - 0.0004, lat - 0.0003, lon + 0.0004, lat + 0.0003)  # about 60 m × 65 m
    cut = SOURCE.open(FIXTURE, taxonomy=None, crs=None, bbox_lonlat=box, options={"origin": "49.0,8.4"})
    x0, y0, x1, y1 = cut.clip_box_m()
    assert 50 < x1 - x0 < 70 and 55 < y1 - y0 < 75
    store = open_store(build_store(cut, tmp_path / "cut.zarr", quiet=True).path)
    full = open_store(build_store(source, tmp_path / "full.zarr", quiet=True).path)
    g = store.grid
    ours = store.read(0, 0, g.height_px, g.width_px)
    cols, rows = np.nonzero(ours.max(axis=0).T)
    xs, ys = g.pixel_to_world(cols + 0.5, rows + 0.5)
    assert xs.min() >= x0 - 1 and xs.max() <= x1 + 1 and ys.min() >= y0 - 1 and ys.max() <= y1 + 1
    u, v = full.grid.world_to_pixel((x0 + x1) / 2, (y0 + y1) / 2)
    cu, cv = g.world_to_pixel((x0 + x1) / 2, (y0 + y1) / 2)
    a = full.read(int(v) - 20, int(u) - 20, 40, 40)
    b = store.read(int(cv) - 20, int(cu) - 20, 40, 40)
    assert np.array_equal(a, b) and a.max() == 255


def test_lanelets_run_both_ways_and_the_drive_heads_along_its_lane() -> None:
    """Read with lanelet2 itself (which orients a lanelet by its left / right roles): every street has
    a lanelet each way, and each pose of the drive lies in a lanelet that runs where the pose heads,
    which is also where the drive moves next."""
    lanelet2 = pytest.importorskip("lanelet2")
    from lanelet2.projection import UtmProjector

    lmap = lanelet2.io.load(str(FIXTURE), UtmProjector(lanelet2.io.Origin(*ORIGIN)))
    roads = [ll for ll in lmap.laneletLayer if ll.attributes["subtype"] == "road"]
    headings = []
    for ll in roads:
        c = ll.centerline
        headings.append(round(((np.degrees(np.arctan2(c[-1].y - c[0].y, c[-1].x - c[0].x)) - 17.0) % 360) / 90) % 4)
    assert sorted(np.bincount(headings, minlength=4).tolist()) == [len(roads) // 4] * 4  # E, N, W, S alike
    rows = list(csv.DictReader((FIXTURE.parent / "drive" / "drive.csv").open()))
    for row, after in itertools.pairwise(rows):
        x, y, yaw = float(row["x_m"]), float(row["y_m"]), np.radians(float(row["yaw_deg"]))
        moved = np.arctan2(float(after["y_m"]) - y, float(after["x_m"]) - x)
        assert abs(np.angle(np.exp(1j * (moved - yaw)))) < np.radians(1.0)
        here = lanelet2.core.BasicPoint2d(x, y)
        (lane,) = [ll for ll in roads if lanelet2.geometry.inside(ll, here)]
        c = lanelet2.geometry.to2D(lane.centerline)
        arc = lanelet2.geometry.toArcCoordinates(c, here).length
        ahead = lanelet2.geometry.interpolatedPointAtDistance(c, arc + 1.0)
        behind = lanelet2.geometry.interpolatedPointAtDistance(c, max(0.0, arc - 1.0))
        lane_dir = np.arctan2(ahead.y - behind.y, ahead.x - behind.x)
        assert abs(np.angle(np.exp(1j * (lane_dir - yaw)))) < np.radians(3.0)


def test_a_lanelets_own_centerline_member_is_its_centreline(tmp_path: Path, source: Lanelet2Source) -> None:
    """A lanelet relation may name its centreline (role ``centerline``, which lanelet2 then uses): that
    way is drawn, not the mean of the bounds."""
    text = FIXTURE.read_text()
    root = ET.fromstring(text)
    markings = {w.get("id") for w in root.iter("way") for t in w.iter("tag") if t.get("v") == "line_thin"}
    rel, left = next(  # a street's lanelet: its left bound is the centre marking between the two lanes
        (r, m.get("ref"))
        for r in root.iter("relation")
        for m in r.iter("member")
        if m.get("role") == "left" and m.get("ref") in markings
    )
    member = f'<member type="way" ref="{left}" role="centerline"/>'
    head = f'<relation id="{rel.get("id")}" visible="true" version="1">'
    assert text.count(head) == 1
    edited = tmp_path / "centerline.osm"
    edited.write_text(text.replace(head, head + "\n    " + member))
    nodes = {n.get("id"): n for n in root.iter("node")}
    refs = [nd.get("ref") for w in root.iter("way") if w.get("id") == left for nd in w.iter("nd")]
    mid = nodes[refs[len(refs) // 2]]
    x, y = Transformer.from_crs("EPSG:4326", source.crs, always_xy=True).transform(
        float(mid.get("lon")), float(mid.get("lat"))
    )

    def centreline_at(path: Path) -> int:
        src = SOURCE.open(path, taxonomy=None, crs=None, bbox_lonlat=None, options={"origin": "49.0,8.4"})
        st = open_store(build_store(src, tmp_path / f"{path.stem}.zarr", resolution_m=0.25, quiet=True).path)
        u, v = st.grid.world_to_pixel(x, y)
        return int(st.read(int(v), int(u), 1, 1)[st.class_index("lane_centreline"), 0, 0])

    assert centreline_at(FIXTURE) == 0  # the marking between two lanes: no centreline there
    assert centreline_at(edited) >= 128  # drawn along the member way (0.5 m wide)


def test_elements_josm_marked_deleted_are_not_drawn(tmp_path: Path, source: Lanelet2Source) -> None:
    """JOSM keeps an element deleted but not yet uploaded in the file with ``action='delete'``;
    lanelet2's loader skips it, and so does the store."""
    text = FIXTURE.read_text()
    root = ET.fromstring(text)
    stop = next(w for w in root.iter("way") if any(t.get("v") == "stop_line" for t in w.iter("tag")))
    head = f'<way id="{stop.get("id")}" visible="true" version="1">'
    assert text.count(head) == 1
    edited = tmp_path / "deleted.osm"
    edited.write_text(text.replace(head, f'<way id="{stop.get("id")}" action="delete" visible="true" version="1">'))
    nodes = {n.get("id"): n for n in root.iter("node")}
    a, b = (nodes[nd.get("ref")] for nd in list(stop.iter("nd"))[:2])
    x, y = Transformer.from_crs("EPSG:4326", source.crs, always_xy=True).transform(
        (float(a.get("lon")) + float(b.get("lon"))) / 2, (float(a.get("lat")) + float(b.get("lat"))) / 2
    )

    def stop_line_at(path: Path) -> int:
        src = SOURCE.open(path, taxonomy=None, crs=None, bbox_lonlat=None, options={"origin": "49.0,8.4"})
        st = open_store(build_store(src, tmp_path / f"{path.stem}.zarr", resolution_m=0.25, quiet=True).path)
        u, v = st.grid.world_to_pixel(x, y)
        return int(st.read(int(v), int(u), 1, 1)[st.class_index("stop_line"), 0, 0])

    assert stop_line_at(FIXTURE) >= 128
    assert stop_line_at(edited) == 0
