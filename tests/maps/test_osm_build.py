"""Building stores from OSM input: geometry accuracy, caching, resume, parallel, bad input."""

from __future__ import annotations

import gzip
import json
import logging
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyproj
import pytest

from uvilar.errors import UvilarError
from uvilar.maps import build as build_module
from uvilar.maps.build import build_store
from uvilar.maps.osm import OsmSource
from uvilar.maps.store import TileStore, open_store

# a residential road (2 lanes → 6.5 m), a service road with width=5.5, a 40 m × 20 m
# building with a 10 m × 10 m courtyard (multipolygon relation), a tree and a fence
SCENE = """
n1 v1 x7.4200 y43.7300
n2 v1 x7.4300 y43.7300
w1 v1 Thighway=residential,lanes=2 Nn1,n2
n3 v1 x7.4200 y43.7310
n4 v1 x7.4300 y43.7310
w2 v1 Thighway=service,width=5.5 Nn3,n4
n10 v1 x7.42200 y43.72900
n11 v1 x7.42250 y43.72900
n12 v1 x7.42250 y43.72918
n13 v1 x7.42200 y43.72918
n14 v1 x7.42220 y43.72904
n15 v1 x7.42232 y43.72904
n16 v1 x7.42232 y43.72913
n17 v1 x7.42220 y43.72913
w10 v1 T Nn10,n11,n12,n13,n10
w11 v1 T Nn14,n15,n16,n17,n14
r1 v1 Ttype=multipolygon,building=yes Mw10@outer,w11@inner
n20 v1 x7.4240 y43.7295 Tnatural=tree
n30 v1 x7.4260 y43.7290
n31 v1 x7.4260 y43.7296
w30 v1 Tbarrier=fence Nn30,n31
"""


@pytest.fixture
def scene(opl_file: Callable[[str], Path]) -> Path:
    return opl_file(SCENE)


def _build(path: Path, out: Path, **kw: object) -> TileStore:
    build_store(OsmSource(path), out, quiet=True, **kw)  # type: ignore[arg-type]
    return open_store(out)


def _at(store: TileStore, lon: float, lat: float) -> tuple[float, float]:
    t = pyproj.Transformer.from_crs("EPSG:4326", store.crs, always_xy=True)
    x, y = t.transform(lon, lat)
    return float(x), float(y)


def test_road_widths_follow_tags(scene: Path, tmp_path: Path) -> None:
    store = _build(scene, tmp_path / "s.zarr")
    road = store.class_index("road")
    for lat, width_m in ((43.7300, 6.5), (43.7310, 5.5)):
        x, y = _at(store, 7.425, lat)
        # a north-south profile of store pixels across the east-west road
        u, v = store.grid.world_to_pixel(x, y)
        profile = store.read(int(v) - 40, int(u), 80, 1)[:, :, 0].astype(float) / 255.0
        assert profile[road].sum() * store.resolution_m == pytest.approx(width_m, abs=0.25)
        # 0.5 m centreline: cv2's thinnest anti-aliased line is 1.4 px (0.35 m)
        assert profile[store.class_index("road_centreline")].sum() * 0.25 == pytest.approx(0.5, abs=0.2)


def test_multipolygon_building_with_courtyard(scene: Path, tmp_path: Path) -> None:
    store = _build(scene, tmp_path / "s.zarr")
    b = store.class_index("building")
    t = pyproj.Transformer.from_crs("EPSG:4326", store.crs, always_xy=True)
    xs, ys = t.transform([7.42200, 7.42250, 7.42220, 7.42232], [43.72900, 43.72918, 43.72904, 43.72913])
    outer_m2 = (xs[1] - xs[0]) * (ys[1] - ys[0])
    inner_m2 = (xs[3] - xs[2]) * (ys[3] - ys[2])
    cx, cy = (xs[0] + xs[1]) / 2, (ys[0] + ys[1]) / 2
    crop = store.crop(cx, cy, np.pi / 2, 80.0)
    area = crop[b].sum() / 255.0 * store.resolution_m**2
    assert area == pytest.approx(outer_m2 - inner_m2, rel=0.02)
    # the courtyard is empty, the ring around it is built
    icx, icy = (xs[2] + xs[3]) / 2, (ys[2] + ys[3]) / 2
    assert store.crop(icx, icy, np.pi / 2, 2.0)[b].max() == 0
    assert store.crop(xs[0] + 3.0, ys[0] + 3.0, np.pi / 2, 1.0)[b].min() == 255
    assert store.metadata.stats["features_per_class"]["building"] == 1


def test_points_and_barriers(scene: Path, tmp_path: Path) -> None:
    store = _build(scene, tmp_path / "s.zarr")
    x, y = _at(store, 7.4240, 43.7295)
    tree = store.crop(x, y, np.pi / 2, 10.0)[store.class_index("tree")]
    assert tree.sum() / 255 * 0.0625 == pytest.approx(np.pi * 1.5**2, rel=0.1)  # 3 m disc
    x, y = _at(store, 7.4260, 43.7293)
    # facing east, the northward fence runs from right to left through the crop centre
    fence = store.crop(x, y, 0.0, 10.0)[store.class_index("barrier")].astype(float) / 255.0
    assert fence[19:21, 5:35].max(axis=0).min() > 0.3
    assert fence[:, 20].sum() * 0.25 == pytest.approx(0.5, abs=0.2)


def test_rerun_reuses_and_force_rebuilds(scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.zarr"
    first = build_store(OsmSource(scene), out, quiet=True)
    assert not first.reused
    stamp = (out / "zarr.json").stat().st_mtime_ns
    again = build_store(OsmSource(scene), out, quiet=True)
    assert again.reused and (out / "zarr.json").stat().st_mtime_ns == stamp
    forced = build_store(OsmSource(scene), out, quiet=True, force=True)
    assert not forced.reused
    np.testing.assert_array_equal(open_store(out).read(0, 0, 512, 512), open_store(out).read(0, 0, 512, 512))


def test_other_options_do_not_overwrite_silently(scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.zarr"
    build_store(OsmSource(scene), out, quiet=True)
    with pytest.raises(UvilarError, match="--force"):
        build_store(OsmSource(scene), out, quiet=True, resolution_m=0.5)
    assert open_store(out).resolution_m == 0.25  # the existing store is intact


def test_interrupted_build_resumes(scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "s.zarr"
    reference = _build(scene, tmp_path / "ref.zarr")
    calls = {"n": 0}
    real = build_module.rasterize_block

    def flaky(task: build_module.BlockTask) -> dict:
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(task)

    monkeypatch.setattr(build_module, "rasterize_block", flaky)
    with pytest.raises(KeyboardInterrupt):
        build_store(OsmSource(scene), out, quiet=True)
    assert not out.exists()  # nothing that looks complete
    partial = tmp_path / "s.zarr.partial"
    with pytest.raises(UvilarError, match=r"incomplete|not a uvilar"):
        open_store(partial)
    done_before = len(list((partial / "_done").iterdir()))
    assert done_before == 1
    monkeypatch.setattr(build_module, "rasterize_block", real)
    result = build_store(OsmSource(scene), out, quiet=True)
    assert not result.reused and not partial.exists()
    store = open_store(out)
    assert store.grid == reference.grid
    g = store.grid
    np.testing.assert_array_equal(
        store.read(0, 0, g.height_px, g.width_px), reference.read(0, 0, g.height_px, g.width_px)
    )


def test_workers_give_the_same_store(data_dir: Path, tmp_path: Path) -> None:
    src = data_dir / "osm" / "berlin-siegessaeule.osm.gz"
    one = _build(src, tmp_path / "one.zarr", resolution_m=0.5)
    two = _build(src, tmp_path / "two.zarr", resolution_m=0.5, workers=2)
    g = one.grid
    assert g == two.grid
    np.testing.assert_array_equal(one.read(0, 0, g.height_px, g.width_px), two.read(0, 0, g.height_px, g.width_px))


def test_dask_local_cluster_gives_the_same_store(data_dir: Path, tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    src = data_dir / "osm" / "berlin-siegessaeule.osm.gz"
    one = _build(src, tmp_path / "one.zarr", resolution_m=0.5)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        dask_store = _build(src, tmp_path / "dask.zarr", resolution_m=0.5, scheduler=cluster.scheduler_address)
    g = one.grid
    np.testing.assert_array_equal(
        one.read(0, 0, g.height_px, g.width_px), dask_store.read(0, 0, g.height_px, g.width_px)
    )


@pytest.mark.parametrize(
    "name",
    [
        "monaco-2016.osm.pbf",
        "andorra-2019.osm.pbf",
        "liechtenstein-2022.osm.pbf",
        "berlin-siegessaeule.osm.gz",
        "north-bayreuth.osm.gz",
    ],
)
def test_every_shared_extract_builds(name: str, data_dir: Path, tmp_path: Path) -> None:
    path = data_dir / "osm" / name
    src = OsmSource(path)
    w, s, e, n = src._data_box
    cx, cy = (w + e) / 2, (s + n) / 2
    box = (cx - 0.002, cy - 0.002, cx + 0.002, cy + 0.002)
    if name.startswith("berlin"):
        box = (13.3485, 52.5135, 13.3520, 52.5155)
    src = OsmSource(path, bbox_lonlat=box)
    result = build_store(src, tmp_path / "s.zarr", quiet=True)
    stats = result.metadata.stats
    assert stats["features"] > 0 and stats["shards_written"] >= 1


# --- bad input ------------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(UvilarError, match="does not exist"):
        OsmSource(tmp_path / "nope.osm.pbf")


def test_wrong_file_type(tmp_path: Path) -> None:
    p = tmp_path / "map.geojson"
    p.write_text("{}")
    with pytest.raises(UvilarError, match="not an OSM file type"):
        OsmSource(p)


def test_truncated_pbf(data_dir: Path, tmp_path: Path) -> None:
    p = tmp_path / "cut.osm.pbf"
    data = (data_dir / "osm" / "monaco-2016.osm.pbf").read_bytes()
    p.write_bytes(data[: len(data) // 3])
    out = tmp_path / "s.zarr"
    with pytest.raises(UvilarError, match="corrupt or truncated"):
        build_store(OsmSource(p), out, quiet=True)
    assert not out.exists()


def test_corrupt_xml(data_dir: Path, tmp_path: Path) -> None:
    p = tmp_path / "bad.osm.gz"
    raw = gzip.decompress((data_dir / "osm" / "berlin-siegessaeule.osm.gz").read_bytes())
    p.write_bytes(gzip.compress(raw[: len(raw) // 2] + b"<<garbage>>"))
    with pytest.raises(UvilarError, match="corrupt or truncated"):
        build_store(OsmSource(p), tmp_path / "s.zarr", quiet=True)
    assert not (tmp_path / "s.zarr").exists()


def test_no_features_of_any_class(opl_file: Callable[[str], Path], tmp_path: Path) -> None:
    p = opl_file("n1 v1 x7.42 y43.73\nn2 v1 x7.43 y43.74 Tname=nothing")
    with pytest.raises(UvilarError, match="no map features of any class"):
        build_store(OsmSource(p), tmp_path / "s.zarr", quiet=True)
    assert not (tmp_path / "s.zarr").exists()


def test_bbox_outside_the_data(scene: Path) -> None:
    with pytest.raises(UvilarError, match="does not overlap"):
        OsmSource(scene, bbox_lonlat=(10.0, 50.0, 10.1, 50.1))
    with pytest.raises(UvilarError, match="west < east"):
        OsmSource(scene, bbox_lonlat=(7.43, 43.72, 7.42, 43.74))


def test_crs_that_does_not_fit(scene: Path) -> None:
    with pytest.raises(UvilarError, match="does not fit"):
        OsmSource(scene, crs="EPSG:32610")
    assert OsmSource(scene, crs="EPSG:32632").crs == "EPSG:32632"


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_output(scene: Path, tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    with pytest.raises(UvilarError, match="not writable"):
        build_store(OsmSource(scene), ro / "s.zarr", quiet=True)


def test_output_under_a_file(scene: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(UvilarError, match=r"lies under .*/file, which is a file, not a folder; choose another --out"):
        build_store(OsmSource(scene), blocker / "sub" / "s.zarr", quiet=True)


def test_taxonomy_from_file_changes_the_channels(scene: Path, tmp_path: Path) -> None:
    from uvilar.maps.taxonomy import Taxonomy

    tax = tmp_path / "t.json"
    tax.write_text(
        json.dumps(
            {
                "name": "roads-only",
                "classes": [
                    {
                        "name": "drivable",
                        "kind": "line",
                        "rules": [{"geometry": "line", "width_m": 4.0, "tags": {"highway": "*"}}],
                    }
                ],
            }
        )
    )
    out = tmp_path / "s.zarr"
    build_store(OsmSource(scene, taxonomy=Taxonomy.from_file(tax)), out, quiet=True)
    store = open_store(out)
    assert store.class_names == ["drivable"]
    assert store.metadata.classes[0].rules["rules"][0]["tags"] == {"highway": "*"}
    shutil.rmtree(out)


@pytest.mark.parametrize(("blocks_kept", "outcome"), [(1, "refused"), (2, "warned")])
def test_pbf_cut_at_a_block_boundary_does_not_pass_silently(
    data_dir: Path,
    tmp_path: Path,
    blocks_kept: int,
    outcome: str,
    caplog: pytest.LogCaptureFixture,
    pbf_block_starts: Callable[[bytes], list[int]],
) -> None:
    """Monaco is a header and three data blocks: nodes, ways, relations. Cut after the nodes it
    is refused; cut after the ways it builds, with a warning and its feature count recorded."""
    data = (data_dir / "osm" / "monaco-2016.osm.pbf").read_bytes()
    starts = pbf_block_starts(data)
    assert len(starts) == 4
    cut = tmp_path / "cut.osm.pbf"
    cut.write_bytes(data[: starts[1 + blocks_kept]])
    out = tmp_path / "s.zarr"
    source = OsmSource(cut, bbox_lonlat=(7.42, 43.73, 7.425, 43.735))
    if outcome == "refused":
        with pytest.raises(UvilarError, match="has no ways or relations: it looks cut short"):
            build_store(source, out, quiet=True)
        assert not out.exists()
        return
    with caplog.at_level(logging.WARNING, logger="uvilar.maps"):
        result = build_store(source, out, quiet=True)
    assert any(
        "ends after its 27377 ways, with no relations: it may be cut short" in r.getMessage() for r in caplog.records
    )
    assert result.metadata.stats["features"] > 0


def test_spill_bounds(tmp_path: Path) -> None:
    import shapely

    from uvilar.maps.features import Feature
    from uvilar.maps.spill import Spiller

    road = Feature(0, shapely.LineString([(0, 0), (5000, 0)]), 6.0)
    small_grid = Spiller(tmp_path / "a", 0.25, 2048, max_blocks=3)
    small_grid.add(road)
    with pytest.raises(UvilarError, match=r"span .* blocks .* more than --max-pixels"):
        small_grid.flush()
    spiller = Spiller(tmp_path / "b", 0.25, 2048, max_bytes=100)
    spiller.add(road)
    with pytest.raises(UvilarError, match="free disk space there allows a build"):
        spiller.flush()
    assert list((tmp_path / "b").iterdir()) == []
