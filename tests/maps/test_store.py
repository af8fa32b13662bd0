"""Reading tile stores: crops, windows across chunk and shard seams, metadata, versions."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely

from uvilar.errors import UvilarError
from uvilar.maps.build import build_store
from uvilar.maps.grid import Grid
from uvilar.maps.osm import OsmSource
from uvilar.maps.raster import render_block
from uvilar.maps.spill import Spiller, read_block
from uvilar.maps.store import (
    StoreMetadata,
    TileStore,
    open_store,
    read_metadata,
    write_store,
)
from uvilar.maps.taxonomy import ClassInfo


@pytest.fixture(scope="module")
def berlin_source(data_dir: Path) -> OsmSource:
    return OsmSource(data_dir / "osm" / "berlin-siegessaeule.osm.gz")


@pytest.fixture(scope="module")
def berlin(berlin_source: OsmSource, tmp_path_factory: pytest.TempPathFactory) -> TileStore:
    out = tmp_path_factory.mktemp("store") / "berlin.zarr"
    build_store(berlin_source, out, quiet=True)
    return open_store(out)


@pytest.fixture(scope="module")
def dense_reference(berlin_source: OsmSource, tmp_path_factory: pytest.TempPathFactory) -> np.ndarray:
    """All features rendered unclipped into one 512 m canvas centred on the CRS origin.

    The store's 512 m shards have seams at x = 0 and y = 0; this canvas has none there.
    Returns uint8[C, 2048, 2048] covering x ∈ [-256, 256), y ∈ (-256, 256].
    """
    spill = tmp_path_factory.mktemp("ref")
    box = berlin_source.clip_box_m()
    assert box is not None
    shifted_box = (box[0] + 256.0, box[1] - 256.0, box[2] + 256.0, box[3] - 256.0)
    spiller = Spiller(spill, 0.25, 2048, shifted_box)  # the store's map box, shifted alike
    for f in berlin_source.features():
        shifted = shapely.transform(f.geometry, lambda xy: xy + np.array([256.0, -256.0]))
        spiller.add(type(f)(f.class_index, shifted, f.width_m, f.source_id))
    spiller.flush()
    return render_block(read_block(spill / "0_0.bin"), len(berlin_source.classes), 2048)


def test_window_across_shard_seams_matches_dense_raster(berlin: TileStore, dense_reference: np.ndarray) -> None:
    u, v = berlin.grid.world_to_pixel(-256.0, 256.0)
    window = berlin.read(round(float(v)), round(float(u)), 2048, 2048)
    diff = np.abs(window.astype(int) - dense_reference.astype(int))
    # identical but for anti-aliased edges where clipping added a vertex (cv2 blends the
    # two segments' AA edges at a joint): a few hundred edge pixels in 54 million
    assert diff.mean() < 0.05
    assert (diff > 64).mean() < 5e-5
    assert np.abs(window.astype(float).sum() - dense_reference.astype(float).sum()) / dense_reference.sum() < 1e-3
    assert dense_reference.any(axis=(1, 2)).sum() >= 8  # most classes are present there


def test_north_up_crop_equals_window(berlin: TileStore, dense_reference: np.ndarray) -> None:
    # centred on a pixel corner, a north-up crop's pixel centres are store pixel centres
    crop = berlin.crop(0.0, 0.0, np.pi / 2, 120.0)
    assert crop.shape == (berlin.num_classes, 480, 480) and crop.dtype == np.uint8
    ref = dense_reference[:, 1024 - 240 : 1024 + 240, 1024 - 240 : 1024 + 240]
    diff = np.abs(crop.astype(int) - ref.astype(int))
    assert diff.mean() < 0.05 and (diff > 64).mean() < 5e-5


def test_crop_rotation_agrees_with_rotating_the_yaw0_crop(berlin: TileStore) -> None:
    x, y = 12.3, -40.7
    base = berlin.crop(x, y, 0.0, 100.0, channels_last=True)
    for theta in (0.3, 1.1, -2.0):
        rotated = berlin.crop(x, y, theta, 100.0, channels_last=True)
        # a crop at yaw θ is the yaw-0 crop rotated by θ clockwise about the centre
        m = cv2.getRotationMatrix2D((199.5, 199.5), -np.degrees(theta), 1.0)
        expected = np.concatenate(
            [
                cv2.warpAffine(
                    np.ascontiguousarray(base[..., i : i + 4]), m, (400, 400), flags=cv2.INTER_LINEAR
                ).reshape(400, 400, -1)
                for i in range(0, base.shape[2], 4)
            ],
            axis=2,
        )
        yy, xx = np.mgrid[:400, :400]
        inner = (yy - 199.5) ** 2 + (xx - 199.5) ** 2 < 190**2
        err = np.abs(rotated.astype(float) - expected.astype(float))[inner]
        assert err.mean() < 2.0, theta
        assert rotated[inner].sum() > 0


def test_crop_puts_what_is_ahead_at_the_top(tmp_path: Path) -> None:
    g = Grid(0.0, 100.0, 0.5, 200, 200)
    cov = np.zeros((1, 200, 200), np.uint8)
    cov[0, 40:60, 100:120] = 255  # a square 10..20 m north-east... of (50, 50)
    meta = StoreMetadata("EPSG:32632", g, (ClassInfo("a", "area"),), {}, "t", "", {})
    store = write_store(tmp_path / "s.zarr", cov, meta)
    # square centre: x = 55 m, y = 75 m; standing at (55, 50) facing north it is 25 m ahead
    crop = store.crop(55.0, 50.0, np.pi / 2, 80.0, resolution_m=1.0)
    rows, cols = np.nonzero(crop[0] > 128)
    assert rows.mean() == pytest.approx(40 - 25 - 0.5, abs=0.6)
    assert cols.mean() == pytest.approx(39.5, abs=0.6)
    # facing east, it is 25 m to the left
    crop = store.crop(55.0, 50.0, 0.0, 80.0, resolution_m=1.0)
    rows, cols = np.nonzero(crop[0] > 128)
    assert rows.mean() == pytest.approx(39.5, abs=0.6) and cols.mean() == pytest.approx(14.5, abs=0.6)


def test_crop_is_zero_outside_and_valid_mask(berlin: TileStore) -> None:
    min_x, min_y, _, _ = berlin.grid.bounds_m
    crop = berlin.crop(min_x, min_y, 0.3, 60.0)
    valid = berlin.crop_valid(min_x, min_y, 0.3, 60.0)
    assert 0.2 < valid.mean() < 0.3  # a quarter of a crop at the corner lies on the map
    assert not crop[:, ~valid].any()
    far = berlin.crop(min_x - 1000.0, min_y - 1000.0, 0.0, 30.0)
    assert not far.any()


def test_metadata_round_trip(berlin: TileStore) -> None:
    m = read_metadata(berlin.path)
    assert StoreMetadata.from_dict(m.to_dict()) == m
    assert m.complete and m.format_version == 2 and m.levels == (1, 2, 4, 8)
    assert m.rows == "north_to_south"
    assert m.class_names[:2] == ["road", "road_centreline"]
    assert m.source["kind"] == "osm" and len(m.source["sha256"]) == 64
    assert "OpenStreetMap contributors" in m.source["attribution"]
    # reopening needs nothing but the store folder
    assert open_store(berlin.path).grid == berlin.grid


def _edit_attrs(store: Path, **changes: object) -> None:
    meta_file = store / "zarr.json"
    doc = json.loads(meta_file.read_text())
    doc["attributes"]["uvilar"].update(changes)
    meta_file.write_text(json.dumps(doc))


def test_other_format_version_is_refused(tmp_path: Path) -> None:
    g = Grid(0.0, 10.0, 1.0, 10, 10)
    meta = StoreMetadata("EPSG:32632", g, (ClassInfo("a", "area"),), {}, "t", "", {})
    write_store(tmp_path / "s.zarr", np.zeros((1, 10, 10), np.uint8), meta)
    _edit_attrs(tmp_path / "s.zarr", format_version=99)
    with pytest.raises(UvilarError, match=r"format version 99, this uvilar reads versions 1 and 2.*rebuild"):
        open_store(tmp_path / "s.zarr")


def test_incomplete_store_is_refused(tmp_path: Path) -> None:
    g = Grid(0.0, 10.0, 1.0, 10, 10)
    meta = StoreMetadata("EPSG:32632", g, (ClassInfo("a", "area"),), {}, "t", "", {})
    write_store(tmp_path / "s.zarr", np.zeros((1, 10, 10), np.uint8), meta)
    _edit_attrs(tmp_path / "s.zarr", complete=False)
    with pytest.raises(UvilarError, match="incomplete"):
        open_store(tmp_path / "s.zarr")


def test_not_a_store(tmp_path: Path) -> None:
    with pytest.raises(UvilarError, match="not a uvilar tile store"):
        open_store(tmp_path)


def test_store_pickles_for_dataloader_workers(berlin: TileStore) -> None:
    import pickle

    clone = pickle.loads(pickle.dumps(berlin))
    np.testing.assert_array_equal(clone.crop(5.0, 5.0, 1.0, 40.0), berlin.crop(5.0, 5.0, 1.0, 40.0))


def test_fsspec_url_store_reads_like_the_local_one(berlin: TileStore) -> None:
    from uvilar.maps.info import format_info, store_info

    remote = open_store(f"file://{berlin.path}", allow_remote=True)
    assert not remote.local and remote.grid == berlin.grid and remote.class_names == berlin.class_names
    for pose in ((0.0, 0.0, 0.4), (-130.0, 60.0, 2.5)):
        np.testing.assert_array_equal(remote.crop(*pose, 80.0), berlin.crop(*pose, 80.0))
    assert "remote store" in format_info(store_info(remote))
    with pytest.raises(UvilarError, match="not a uvilar tile store"):
        open_store(f"file://{berlin.path.parent}/missing.zarr", allow_remote=True)


@pytest.mark.parametrize("url", ["s3://bucket/city.zarr", "https://example.org/city.zarr", "file:///x/city.zarr"])
def test_a_url_store_is_refused_unless_remote_stores_are_allowed(url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from uvilar.maps.metadata import ALLOW_REMOTE_ENV

    pytest.importorskip("fsspec")
    monkeypatch.delenv(ALLOW_REMOTE_ENV, raising=False)
    monkeypatch.delenv("UVILAR_REMOTE_SCHEMES", raising=False)
    with pytest.raises(UvilarError, match=f"is a URL .*set {ALLOW_REMOTE_ENV}=1 \\(or pass allow_remote=True\\)"):
        open_store(url)
    with pytest.raises(UvilarError, match=f"{ALLOW_REMOTE_ENV}=1"):
        read_metadata(url)


def test_plain_http_stores_need_their_scheme_listed(berlin: TileStore, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("fsspec")
    monkeypatch.setenv("UVILAR_ALLOW_REMOTE_STORES", "1")
    monkeypatch.delenv("UVILAR_REMOTE_SCHEMES", raising=False)
    long = "http://127.0.0.1:9/" + "x" * 500 + "/store.zarr"
    with pytest.raises(UvilarError, match=r"scheme http:// is not one .* list it in UVILAR_REMOTE_SCHEMES") as e:
        open_store(long)
    assert len(str(e.value)) < 400  # the URL is shortened
    monkeypatch.setenv("UVILAR_REMOTE_SCHEMES", "s3")
    with pytest.raises(UvilarError, match="scheme file:// is not one"):
        open_store(f"file://{berlin.path}")
    monkeypatch.setenv("UVILAR_REMOTE_SCHEMES", "s3,file")
    assert open_store(f"file://{berlin.path}").grid == berlin.grid
