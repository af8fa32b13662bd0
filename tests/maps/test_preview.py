"""`maps render`: the preview's legend, labels and attribution all lie inside the picture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from matplotlib.transforms import Bbox

from uvilar.maps.grid import Grid
from uvilar.maps.preview import (
    composite,
    preview_figure,
    read_downsampled,
    render_png,
    window_around,
)
from uvilar.maps.store import StoreMetadata, TileStore, write_store
from uvilar.maps.taxonomy import ClassInfo

NAMES = ["road", "road_centreline_of_a_rather_long_taxonomy_name", "building", "street_furniture_and_signs"]


@pytest.fixture
def store(tmp_path: Path) -> TileStore:
    rng = np.random.default_rng(0)
    coverage = (rng.random((len(NAMES), 256, 256)) > 0.7).astype(np.uint8) * 255
    classes = tuple(
        ClassInfo(n, "area", {}, c) for n, c in zip(NAMES, ["#707070", "#ffffff", "#d08070", "#dd22dd"], strict=True)
    )
    meta = StoreMetadata(
        crs="EPSG:32632",
        grid=Grid(1000.0, 2000.0, 0.5, 256, 256),
        classes=classes,
        source={"kind": "osm", "path": "/data/city.osm.pbf", "attribution": "© OpenStreetMap contributors (ODbL 1.0)"},
        builder_version="test",
        build_time="",
        options={},
    )
    return write_store(tmp_path / "s.zarr", coverage, meta)


def _inside(b: Bbox, f: Bbox) -> bool:
    return bool(b.x0 >= f.x0 - 0.5 and b.y0 >= f.y0 - 0.5 and b.x1 <= f.x1 + 0.5 and b.y1 <= f.y1 + 0.5)


@pytest.mark.parametrize("window_m", [None, 40.0])
def test_every_legend_name_and_label_fits_inside_the_picture(store: TileStore, window_m: float | None) -> None:
    window = None if window_m is None else window_around(store, 1064.0, 1936.0, window_m)
    coverage, m_per_px = read_downsampled(store, window, 2000)
    fig = preview_figure(store, composite(coverage, store), window, m_per_px)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    (legend,) = fig.legends
    texts = legend.get_texts()
    assert [t.get_text() for t in texts] == NAMES
    ax = fig.axes[0]
    (x0, x1), (y0, y1) = sorted(ax.get_xlim()), sorted(ax.get_ylim())
    ticks = [t for t in ax.get_xticklabels() if x0 <= t.get_position()[0] <= x1]
    ticks += [t for t in ax.get_yticklabels() if y0 <= t.get_position()[1] <= y1]
    others = [ax.xaxis.label, ax.yaxis.label, ax.title, *ax.texts, *ticks]
    assert any("OpenStreetMap" in t.get_text() for t in ax.texts)
    for t in [*texts, *others]:
        if t.get_text():
            assert _inside(t.get_window_extent(renderer), fig.bbox), t.get_text()
    # the legend sits beside the map, not over it
    assert legend.get_window_extent(renderer).x0 >= ax.get_window_extent(renderer).x1


def test_render_png_writes_the_figure(store: TileStore, tmp_path: Path) -> None:
    out = render_png(store, tmp_path / "preview.png")
    h, w = cv2.imread(str(out)).shape[:2]
    assert w > 256 and h > 256
    assert not list(tmp_path.glob(".preview*"))  # written through a temporary file
