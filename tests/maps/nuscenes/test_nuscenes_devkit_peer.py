"""The built store against nuscenes-devkit itself: ``get_map_mask`` for polygon layers,
``extract_line`` / ``discretize_lanes`` geometry for line layers, over the same windows.

Axes: the devkit's mask row ``r`` is at ``y = y_min + r / scale`` (row 0 = south) with
pixel centres on integer canvas coordinates; store rows run north → south with centres
at +0.5. Windows are placed so that both grids share pixel centres, and the devkit mask
is flipped up-down.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, box

from uvilar.maps.nuscenes import NuScenesMapSource
from uvilar.maps.store import TileStore

POLYGON_LAYERS = ["drivable_area", "road_segment", "lane", "ped_crossing", "walkway", "stop_line", "carpark_area"]
# layers at least ~40 px across: the devkit's ±0.5 px vertex rounding costs them < 2 % IoU
WIDE_LAYERS = {"drivable_area", "road_segment", "lane", "carpark_area"}
WINDOW_PX = 240  # 60 m at 0.25 m/px
N_WINDOWS = 8


def _windows(source: NuScenesMapSource, store: TileStore) -> list[tuple[int, int]]:
    """Seeded top-left store pixels (row, col) of windows over the generated streets."""
    nmap = source.map
    drivable = shapely.unary_union([nmap.extract_polygon(t) for r in nmap.drivable_area for t in r["polygon_tokens"]])
    x0, y0, x1, y1 = drivable.bounds
    rng = np.random.default_rng(7)
    out: list[tuple[int, int]] = []
    while len(out) < N_WINDOWS:
        x, y = rng.uniform(x0 + 20, x1 - 20), rng.uniform(y0 + 20, y1 - 20)
        if drivable.buffer(-2).contains(shapely.Point(x, y)):
            u, v = store.grid.world_to_pixel(x, y)
            out.append((int(v) - WINDOW_PX // 2, int(u) - WINDOW_PX // 2))
    return out


def _devkit_box(store: TileStore, row0: int, col0: int) -> tuple[float, float, float, float]:
    """get_map_mask patch_box (x_c, y_c, h, w) whose canvas pixels are the store window's."""
    g, n = store.grid, WINDOW_PX
    x_min, _ = g.pixel_to_world(col0 + 0.5, 0)
    _, y_min = g.pixel_to_world(0, row0 + n - 1 + 0.5)
    size = n * g.resolution_m
    return float(x_min + size / 2), float(y_min + size / 2), size, size


def _centres(store: TileStore, row0: int, col0: int) -> tuple[np.ndarray, np.ndarray]:
    cols, rows = np.meshgrid(np.arange(col0, col0 + WINDOW_PX), np.arange(row0, row0 + WINDOW_PX))
    return store.grid.pixel_to_world(cols + 0.5, rows + 0.5)


@pytest.fixture(scope="module")
def windows(hd_source: NuScenesMapSource, hd_store: TileStore) -> list[tuple[int, int]]:
    return _windows(hd_source, hd_store)


def test_polygon_layers_match_get_map_mask(
    hd_source: NuScenesMapSource, hd_store: TileStore, windows: list[tuple[int, int]]
) -> None:
    explorer = hd_source.map.explorer
    inter = {k: np.zeros(2) for k in POLYGON_LAYERS}  # [raw, banded]
    union = {k: np.zeros(2) for k in POLYGON_LAYERS}
    compared = dict.fromkeys(POLYGON_LAYERS, 0)
    shifts = [(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1)]
    shifted = {s: np.zeros(2) for s in shifts}  # all layers pooled, our raster moved by (dv, du) px
    kernel = np.ones((3, 3), np.uint8)
    for row0, col0 in windows:
        ours = hd_store.read(row0 - 1, col0 - 1, WINDOW_PX + 2, WINDOW_PX + 2)
        patch = _devkit_box(hd_store, row0, col0)
        for layer in POLYGON_LAYERS:
            try:
                mask = explorer.get_map_mask(patch, 0.0, [layer], (WINDOW_PX, WINDOW_PX))[0]
            except (TypeError, AttributeError):  # the devkit's Shapely-2 crashes: nothing to compare
                continue
            compared[layer] += 1
            theirs = mask[::-1] > 0
            full = ours[hd_store.class_index(layer)] >= 128
            mine = full[1:-1, 1:-1]
            # the devkit rounds vertices to whole pixels and fills inclusively: pixels within
            # 1 px of its edges are decided by that rounding, so the banded IoU leaves them out
            edge = cv2.dilate(theirs.astype(np.uint8), kernel) != cv2.erode(theirs.astype(np.uint8), kernel)
            for k, keep in enumerate((np.ones_like(edge), ~edge)):
                inter[layer][k] += (mine & theirs & keep).sum()
                union[layer][k] += ((mine | theirs) & keep).sum()
            for dv, du in shifts:
                moved = full[1 - dv : 1 - dv + WINDOW_PX, 1 - du : 1 - du + WINDOW_PX]
                shifted[dv, du] += [(moved & theirs).sum(), (moved | theirs).sum()]
    for layer in POLYGON_LAYERS:
        assert compared[layer] == N_WINDOWS, layer
        assert union[layer][0] > 500, f"{layer}: windows hold too little to compare"
        raw, banded = inter[layer] / union[layer]
        assert banded >= 0.98, f"{layer}: IoU outside the 1-px edge band {banded:.4f}"
        # measured 0.984-0.987 (wide) and 0.89-0.95 (crossings, walkways, stop zones 8-16 px
        # across); an exact pixel-centre rasterizer scores 0.980-0.984 and 0.85-0.93 here
        assert raw >= (0.97 if layer in WIDE_LAYERS else 0.8), f"{layer}: raw IoU {raw:.4f}"
    # registration: our pixels sit on the devkit's, not one pixel off in any direction
    iou = {s: v[0] / v[1] for s, v in shifted.items()}
    assert max(iou, key=iou.__getitem__) == (0, 0), iou


def _line_geometry(source: NuScenesMapSource, name: str) -> list[LineString]:
    """The devkit's geometry of a line class, line by line."""
    nmap = source.map
    if name in ("lane_divider", "road_divider"):
        return [nmap.extract_line(r["line_token"]) for r in getattr(nmap, name)]
    if name == "lane_centreline":
        tokens = [r["token"] for r in nmap.lane + nmap.lane_connector]
        return [LineString(np.asarray(p)[:, :2]) for p in nmap.discretize_lanes(tokens, 0.25).values()]
    drivable = [nmap.extract_polygon(t) for r in nmap.drivable_area for t in r["polygon_tokens"]]
    return list(shapely.get_parts(shapely.unary_union(drivable).boundary))


@pytest.mark.parametrize("name", ["lane_divider", "road_divider", "lane_centreline", "road_boundary"])
def test_line_layers_lie_on_the_devkit_geometry(
    hd_source: NuScenesMapSource, hd_store: TileStore, windows: list[tuple[int, int]], name: str
) -> None:
    parts = _line_geometry(hd_source, name)
    lines = shapely.multilinestrings(parts)
    # nearest-segment queries: a tree of 2-point segments answers fast
    coords = [np.asarray(p.coords) for p in parts]
    tree = shapely.STRtree(shapely.linestrings(np.concatenate([np.stack([c[:-1], c[1:]], axis=1) for c in coords])))
    width_m = next(c for c in hd_source.taxonomy.hd_classes if c.name == name).width_m
    res = hd_store.resolution_m
    # cv2's anti-aliased strokes run about a pixel wider than their thickness, plus a
    # fringe of faint pixels: half the width (at least a pixel) + 1.5 px for pixels at
    # least half covered, + 2.5 px for any trace
    half_m = max(width_m, res) / 2
    drawn_total, sampled, hit = 0, 0, 0
    for row0, col0 in windows:
        layer = hd_store.read(row0, col0, WINDOW_PX, WINDOW_PX)[hd_store.class_index(name)]
        x, y = _centres(hd_store, row0, col0)
        drawn = layer > 0
        for level, margin_px in ((1, 2.5), (128, 1.5)):
            m = layer >= level
            d = tree.query_nearest(shapely.points(x[m], y[m]), return_distance=True, all_matches=False)[1]
            assert d.size == 0 or d.max() <= half_m + margin_px * res, (
                f"{name}: a pixel of coverage ≥ {level} lies {d.max():.2f} m off the devkit line"
            )
        drawn_total += int(drawn.sum())
        # every point of the devkit lines inside the window is drawn
        inner = box(x.min() + res, y.min() + res, x.max() - res, y.max() - res)
        clipped = lines.intersection(inner)
        if clipped.is_empty:
            continue
        coords = shapely.get_coordinates(shapely.segmentize(clipped, res / 2))
        u, v = hd_store.grid.world_to_pixel(coords[:, 0], coords[:, 1])
        vals = layer[np.floor(v).astype(int) - row0, np.floor(u).astype(int) - col0]
        sampled += len(vals)
        hit += int((vals > 0).sum())
    assert drawn_total > 100 and sampled > 100
    assert hit / sampled >= 0.99, f"{name}: only {hit / sampled:.3f} of the devkit line is drawn"


def test_lines_the_devkit_patch_queries_miss_or_crash_on_are_drawn(
    hd_source: NuScenesMapSource, hd_store: TileStore
) -> None:
    nmap = hd_source.map
    two_node = next(r for r in nmap.road_divider if len(r["node_tokens"]) == 2)
    line = nmap.extract_line(two_node["line_token"])
    mid = line.interpolate(0.5, normalized=True)
    patch = (mid.x - 8, mid.y - 8, mid.x + 8, mid.y + 8)
    # nuscenes-devkit 1.2.0: a line with no vertex inside the patch is not "in" it
    assert two_node["token"] not in nmap.get_records_in_patch(patch, ["road_divider"])["road_divider"]
    u, v = hd_store.grid.world_to_pixel(mid.x, mid.y)
    window = hd_store.read(int(v) - 4, int(u) - 4, 9, 9)[hd_store.class_index("road_divider")]
    assert window.max() >= 128

    ring = next(r for r in nmap.road_divider if r["node_tokens"][0] == r["node_tokens"][-1])
    median = nmap.extract_line(ring["line_token"])
    start = shapely.Point(median.coords[0])
    # a window over the ring's seam clips it into two pieces: the devkit's mask_for_lines crashes
    x_c, y_c = start.x, start.y
    with pytest.raises(TypeError, match="MultiLineString"):
        nmap.explorer.get_map_mask((x_c, y_c, 20.0, 20.0), 0.0, ["road_divider"], (80, 80))
    u, v = hd_store.grid.world_to_pixel(x_c, y_c)
    assert hd_store.read(int(v) - 40, int(u) - 40, 80, 80)[hd_store.class_index("road_divider")].max() >= 128


def test_store_records_frame_classes_and_source(hd_source: NuScenesMapSource, hd_store: TileStore) -> None:
    meta = hd_store.metadata
    assert meta.crs == hd_source.crs and meta.rows == "north_to_south"
    assert hd_store.class_names == [c.name for c in hd_source.classes]
    assert meta.classes[hd_store.class_index("lane_divider")].rules["width_m"] == 0.3
    assert meta.source["kind"] == "nuscenes" and meta.source["frame"]["origin_lat_deg"] == pytest.approx(1.28821)
    assert meta.source["sha256"] == hd_source.sha256
