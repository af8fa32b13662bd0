"""The Argoverse 2 map source against an independent reading of the same archives, per log and per city.

The peer: the committed archives read with ``json`` and built with shapely the way av2's own
classes define them (``LaneSegment.polygon_boundary``: right boundary + left reversed;
``PedestrianCrossing.polygon``: edge1 then edge2 reversed; drivable ``area_boundary`` rings; lane
marks by ``left/right_lane_mark_type``), rasterized by pixel-centre tests. Areas by IoU, lines at
one pixel's tolerance; the best alignment of all classes pooled must be at zero shift. The city
frame is checked against av2's definition (pyproj UTM of the city's zone minus its origin).
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np
import pytest
import shapely
from pyproj import Proj
from shapely.geometry import LineString, Polygon

from uvilar.errors import UvilarError
from uvilar.maps.av2 import CITY_ORIGINS, SOURCE, UTM_ZONES, Av2MapSource, city_crs
from uvilar.maps.build import build_store
from uvilar.maps.store import TileStore, open_store

REPO = Path(__file__).resolve().parents[2]
ROOT = REPO / "tests" / "data" / "av2"
WINDOW_PX = 160
DASHED = {"DASHED_WHITE", "DASHED_YELLOW", "DOUBLE_DASH_WHITE", "DOUBLE_DASH_YELLOW"}
SOLID = {"SOLID_WHITE", "SOLID_YELLOW", "SOLID_BLUE", "DOUBLE_SOLID_WHITE", "DOUBLE_SOLID_YELLOW"}
MIXED = {"DASH_SOLID_WHITE", "DASH_SOLID_YELLOW", "SOLID_DASH_WHITE", "SOLID_DASH_YELLOW"}


def load_generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location("uvilar_test_generate_av2", REPO / "tests/data/generate_av2.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def city_source() -> Av2MapSource:
    return SOURCE.open(ROOT, taxonomy=None, crs=None, bbox_lonlat=None, options={})


@pytest.fixture(scope="module")
def city_store(city_source: Av2MapSource, tmp_path_factory: pytest.TempPathFactory) -> TileStore:
    out = tmp_path_factory.mktemp("av2") / "pit.zarr"
    build_store(city_source, out, resolution_m=0.25, quiet=True)
    return open_store(out)


def archives(root: Path) -> list[Path]:
    return sorted(root.glob("*/*/map/log_map_archive_*.json"))


def xy(points: list[dict[str, float]]) -> np.ndarray:
    return np.array([(p["x"], p["y"]) for p in points])


def peer_geometry(paths: list[Path]) -> dict[str, shapely.Geometry]:
    """The default classes read independently (json + shapely, av2's own polygon conventions)."""
    drivable, crossings, dashed, solid, centres = {}, {}, [], [], {}
    for path in paths:
        data = json.loads(path.read_text())
        for d in data["drivable_areas"].values():
            drivable[d["id"]] = Polygon(xy(d["area_boundary"]))
        for c in data["pedestrian_crossings"].values():
            e1, e2 = xy(c["edge1"]), xy(c["edge2"])
            crossings[c["id"]] = Polygon([e1[0], e1[1], e2[1], e2[0]])
        for ls in data["lane_segments"].values():
            for side in ("left", "right"):
                line = LineString(xy(ls[f"{side}_lane_boundary"]))
                mark = ls[f"{side}_lane_mark_type"]
                if mark in DASHED | MIXED:
                    dashed.append(line)
                if mark in SOLID | MIXED:
                    solid.append(line)
            if ls["lane_type"] in ("VEHICLE", "BUS"):
                left, right = LineString(xy(ls["left_lane_boundary"])), LineString(xy(ls["right_lane_boundary"]))
                f = np.linspace(0, 1, 80)
                centres[ls["id"]] = LineString(
                    [
                        ((a.x + b.x) / 2, (a.y + b.y) / 2)
                        for a, b in zip(
                            left.interpolate(f, normalized=True), right.interpolate(f, normalized=True), strict=True
                        )
                    ]
                )
    area = shapely.unary_union(list(drivable.values()))
    return {
        "drivable_area": area,
        "ped_crossing": shapely.unary_union(list(crossings.values())),
        "lane_divider_dashed": shapely.unary_union(dashed),
        "lane_divider_solid": shapely.unary_union(solid),
        "road_boundary": area.boundary,
        "lane_centreline": shapely.unary_union(list(centres.values())),
    }


WIDTHS = {"lane_divider_dashed": 0.3, "lane_divider_solid": 0.3, "road_boundary": 0.3, "lane_centreline": 0.5}


def compare(
    store: TileStore, peer: dict[str, shapely.Geometry], n_windows: int = 10
) -> tuple[dict[str, float], dict[tuple[int, int], float]]:
    """Per class: IoU (areas) or IoU at 1 px tolerance (lines); pooled IoU per shift of our raster."""
    rng = np.random.default_rng(5)
    area = peer["drivable_area"]
    x0, y0, x1, y1 = area.bounds
    windows: list[tuple[int, int]] = []
    while len(windows) < n_windows:
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        if area.contains(shapely.Point(x, y)):
            u, v = store.grid.world_to_pixel(x, y)
            windows.append((int(v) - WINDOW_PX // 2, int(u) - WINDOW_PX // 2))
    res, kernel = store.resolution_m, np.ones((3, 3), np.uint8)
    shifts = [(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1)]
    shifted = {s: np.zeros(2) for s in shifts}
    scores: dict[str, float] = {}
    for name, geom in peer.items():
        width = WIDTHS.get(name, 0.0)
        ref = geom if width == 0 else geom.buffer(max(width, res) / 2 + res / 2, cap_style="flat")
        inter = union = hit = total = 0
        for row0, col0 in windows:
            full = store.read(row0 - 1, col0 - 1, WINDOW_PX + 2, WINDOW_PX + 2)[store.class_index(name)] >= 128
            mine = full[1:-1, 1:-1]
            cols, rows = np.meshgrid(np.arange(col0, col0 + WINDOW_PX) + 0.5, np.arange(row0, row0 + WINDOW_PX) + 0.5)
            x, y = store.grid.pixel_to_world(cols, rows)
            clip = shapely.box(x.min() - 1, y.min() - 1, x.max() + 1, y.max() + 1).intersection(ref)
            shapely.prepare(clip)
            theirs = shapely.contains_xy(clip, x, y)
            inter += int((mine & theirs).sum())
            union += int((mine | theirs).sum())
            hit += int((mine & (cv2.dilate(theirs.astype(np.uint8), kernel) > 0)).sum())
            hit += int((theirs & (cv2.dilate(mine.astype(np.uint8), kernel) > 0)).sum())
            total += int(mine.sum() + theirs.sum())
            for dv, du in shifts:
                moved = full[1 - dv : 1 - dv + WINDOW_PX, 1 - du : 1 - du + WINDOW_PX]
                shifted[dv, du] += [(moved & theirs).sum(), (moved | theirs).sum()]
        assert union > 200, f"{name}: the windows hold too little to compare"
        scores[name] = inter / union if width == 0 else hit / total
    return scores, {s: v[0] / v[1] for s, v in shifted.items()}


def test_city_frame_is_av2s_utm_minus_the_city_origin() -> None:
    from pyproj import Transformer

    for city, (lat, lon) in CITY_ORIGINS.items():
        utm = Proj(proj="utm", zone=UTM_ZONES[city], ellps="WGS84", datum="WGS84", units="m")
        e0, n0 = utm(lon, lat)
        pts_lonlat = np.array([[lon + 0.01, lat - 0.02], [lon - 0.03, lat + 0.01]])
        e, n = utm(pts_lonlat[:, 0], pts_lonlat[:, 1])
        x, y = Transformer.from_crs("EPSG:4326", city_crs(city), always_xy=True).transform(
            pts_lonlat[:, 0], pts_lonlat[:, 1]
        )
        assert np.abs(np.stack([x, y], 1) - np.stack([e - e0, n - n0], 1)).max() < 1e-3, city


def test_city_store_matches_an_independent_rasterization(city_source: Av2MapSource, city_store: TileStore) -> None:
    assert city_store.crs == city_crs("PIT") and city_store.metadata.source["city"] == "PIT"
    assert city_store.class_names == [
        "drivable_area",
        "ped_crossing",
        "stop_line",
        "lane_divider_dashed",
        "lane_divider_solid",
        "road_boundary",
        "lane_centreline",
    ]
    scores, shifts = compare(city_store, peer_geometry(archives(ROOT)))
    for name, score in scores.items():
        assert score >= 0.95, f"{name}: {score:.4f} ({scores})"
    assert max(shifts, key=shifts.__getitem__) == (0, 0), shifts
    # AV2 maps have no stop lines: that channel is empty, never filled from something else
    g = city_store.grid
    assert city_store.read(0, 0, g.height_px, g.width_px)[city_store.class_index("stop_line")].max() == 0


def test_a_log_store_holds_its_own_archive_and_the_city_store_both(tmp_path: Path, city_source: Av2MapSource) -> None:
    log = next((ROOT / "val").iterdir())
    one = SOURCE.open(log, taxonomy=None, crs=None, bbox_lonlat=None, options={})
    assert one.log_ids == [log.name] and one.city == "PIT"
    store = open_store(build_store(one, tmp_path / "val.zarr", quiet=True).path)
    scores, _ = compare(store, peer_geometry(sorted((log / "map").glob("log_map_archive_*.json"))))
    assert min(scores.values()) >= 0.95, scores
    # the logs share lane segments 1004, 2004, 3004 (same ids): the city store draws each once
    ids = [f.source_id for f in city_source.features() if f.source_id.startswith("centreline/")]
    assert len(ids) == len(set(ids)) and {"centreline/1004", "centreline/2004"} <= set(ids)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"city": "BER"}, "unknown Argoverse 2 city 'BER'; the cities are ATX"),
        ({"city": "MIA"}, "holds no map archive of MIA; its cities: \\['PIT'\\]"),
        ({"town": "PIT"}, "unknown --source-option 'town' for av2; it accepts: city="),
    ],
)
def test_bad_options_are_one_line_errors(options: dict[str, str], message: str) -> None:
    with pytest.raises(UvilarError, match=message) as e:
        SOURCE.open(ROOT, taxonomy=None, crs=None, bbox_lonlat=None, options=options)
    assert "\n" not in str(e.value)


def test_an_archive_whose_name_does_not_say_its_city_needs_the_option(tmp_path: Path) -> None:
    src = archives(ROOT)[0]
    renamed = tmp_path / "log_map_archive_mylog.json"
    renamed.write_bytes(src.read_bytes())
    with pytest.raises(UvilarError, match=r"cannot tell the city .* pass --source-option city=CODE"):
        SOURCE.open(renamed, taxonomy=None, crs=None, bbox_lonlat=None, options={})
    got = SOURCE.open(renamed, taxonomy=None, crs=None, bbox_lonlat=None, options={"city": "pit"})
    assert got.city == "PIT" and got.crs == city_crs("PIT")


def test_the_committed_fixture_is_what_the_seeded_generator_writes(tmp_path: Path) -> None:
    # the generator writes the logs' feather tables: pyarrow (pip install 'uvilar[av2]')
    feather = pytest.importorskip("pyarrow.feather")

    out = load_generator().generate(tmp_path / "av2")
    for ours in sorted(ROOT.rglob("*")):
        theirs = out / ours.relative_to(ROOT)
        assert theirs.exists(), theirs
        if ours.suffix == ".json":
            assert ours.read_bytes() == theirs.read_bytes(), ours
        elif ours.suffix == ".feather":
            assert feather.read_table(ours).equals(feather.read_table(theirs)), ours
    assert sum(p.stat().st_size for p in ROOT.rglob("*") if p.is_file()) < 1_000_000


def test_a_store_in_another_crs_holds_the_same_map_moved_there(tmp_path: Path, city_store: TileStore) -> None:
    """--crs EPSG:32617 (UTM 17N): every element lands at its city-frame position plus the origin's UTM."""
    src = SOURCE.open(ROOT, taxonomy=None, crs="EPSG:32617", bbox_lonlat=None, options={})
    utm = Proj(proj="utm", zone=17, ellps="WGS84", datum="WGS84", units="m")
    e0, n0 = utm(CITY_ORIGINS["PIT"][1], CITY_ORIGINS["PIT"][0])
    x0, y0, x1, y1 = src.bounds()
    c0, d0, c1, d1 = SOURCE.open(ROOT, taxonomy=None, crs=None, bbox_lonlat=None, options={}).bounds()
    assert np.allclose([x0, y0, x1, y1], [c0 + e0, d0 + n0, c1 + e0, d1 + n0], atol=0.01)
    store = open_store(build_store(src, tmp_path / "utm.zarr", quiet=True).path)
    da = store.class_index("drivable_area")
    for x, y in [(2620.0, 1703.0), (2700.0, 1727.0)]:  # on the generated road, city frame
        u, v = store.grid.world_to_pixel(x + e0, y + n0)
        cu, cv = city_store.grid.world_to_pixel(x, y)
        assert store.read(int(v), int(u), 1, 1)[da, 0, 0] == city_store.read(int(cv), int(cu), 1, 1)[da, 0, 0] == 255


def test_the_cli_builds_a_city_store_and_lists_the_source(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from uvilar.cli.main import main

    out = tmp_path / "cli.zarr"
    assert (
        main(
            ["maps", "build", "--source", "av2", str(ROOT), "--source-option", "city=PIT", "--out", str(out), "--quiet"]
        )
        == 0
    )
    st = open_store(out)
    assert st.metadata.source["kind"] == "av2" and st.crs == city_crs("PIT")
    capsys.readouterr()
    assert main(["maps", "sources"]) == 0
    assert "av2" in capsys.readouterr().out


def test_around_av2_logs_takes_every_pose_from_the_city_frame(tmp_path: Path, city_source: Av2MapSource) -> None:
    """`maps build --around LOGS`: the logs' ego positions (city frame) decide the corridor; in the city's own
    CRS they are the pose tables' tx_m, ty_m, elsewhere the same points moved by pyproj."""
    pytest.importorskip("pyarrow.feather")
    from uvilar.datasets.av2 import PoseTable
    from uvilar.maps.build import around_poses, corridor_around
    from uvilar.proj import transform_xy, transformer

    tables = sorted(ROOT.glob("*/*/city_SE3_egovehicle.feather"))
    assert len(tables) == 2
    expected = np.concatenate([PoseTable.read(t).translations_m[:, :2] for t in tables])
    xy, record = around_poses(ROOT, city_crs("PIT"))
    assert record["kind"] == "av2_logs" and record["poses"] == len(expected)
    np.testing.assert_allclose(np.sort(xy, axis=0), np.sort(expected, axis=0))
    utm, _ = around_poses(ROOT / "train", "EPSG:32617")  # one split folder: its log only
    one = PoseTable.read(tables[0]).translations_m[:, :2]
    x, y = transform_xy(transformer(city_crs("PIT"), "EPSG:32617"), one[:, 0], one[:, 1])
    np.testing.assert_allclose(utm, np.stack([x, y], axis=1), atol=1e-6)
    corridor = corridor_around(ROOT, 30.0, city_crs("PIT"), 0.25)
    part = open_store(
        build_store(city_source, tmp_path / "c.zarr", resolution_m=0.25, quiet=True, around=corridor).path
    )
    assert part.coverage is not None and all(part.covers(float(a), float(b)) for a, b in expected)
