"""Corridor builds (``maps build --around POSES --radius-m R``): only the blocks near the poses are built,
crops inside them equal the full build's, crops that reach outside are refused or marked invalid."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from uvilar.errors import UvilarError
from uvilar.maps.blocks import Corridor
from uvilar.maps.build import around_poses, build_store, corridor_around
from uvilar.maps.osm import OsmSource
from uvilar.maps.projection import lonlat_to_crs
from uvilar.maps.store import SHARD_PX, TileStore, open_store

RES = 0.1  # blocks of 204.8 m: the ~1 km Berlin extract spans 6 × 6 of them
RADIUS = 40.0
# a drive south-west → north-east past the Siegessäule (13.3502, 52.5144)
DRIVE = [(13.3470 + 0.0008 * i, 52.5132 + 0.0003 * i) for i in range(8)]


def _csv(path: Path, rows: list[tuple[float, float]]) -> Path:
    path.write_text("lon,lat,label\n" + "".join(f"{lon},{lat},p{i}\n" for i, (lon, lat) in enumerate(rows)))
    return path


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> tuple[TileStore, TileStore, Path]:
    tmp = tmp_path_factory.mktemp("around")
    extract = data_dir / "osm" / "berlin-siegessaeule.osm.gz"
    full = build_store(OsmSource(extract), tmp / "full.zarr", resolution_m=RES, quiet=True)
    src = OsmSource(extract)
    poses = _csv(tmp / "drive.csv", DRIVE)
    corridor = corridor_around(poses, RADIUS, src.crs, RES)
    part = build_store(src, tmp / "corridor.zarr", resolution_m=RES, quiet=True, around=corridor)
    return open_store(full.path), open_store(part.path), poses


def _drive_xy(store: TileStore) -> np.ndarray:
    return np.array([lonlat_to_crs(lon, lat, store.crs) for lon, lat in DRIVE])


def test_only_the_blocks_near_the_poses_are_built(stores: tuple[TileStore, TileStore, Path]) -> None:
    full, part, _ = stores
    assert part.coverage is not None and full.coverage is None
    built = {tuple(b) for b in part.metadata.stats["shards"]}
    assert built <= part.coverage
    assert 0 < len(part.coverage) < len(full.metadata.stats["shards"]) / 2
    # every built block lies within the radius of a pose, and every pose's block is built
    xy = _drive_xy(part)
    g = part.grid
    block_m = SHARD_PX * RES
    for r, c in part.coverage:
        x0, y1 = g.origin_x_m + c * block_m, g.origin_y_m - r * block_m
        dx = np.maximum(0, np.maximum(x0 - xy[:, 0], xy[:, 0] - (x0 + block_m)))
        dy = np.maximum(0, np.maximum((y1 - block_m) - xy[:, 1], xy[:, 1] - y1))
        assert np.min(np.hypot(dx, dy)) < RADIUS
    assert all(part.covers(x, y) for x, y in xy)
    assert part.metadata.options["around"]["poses"] == len(DRIVE)


def test_crops_inside_the_corridor_equal_the_full_builds(stores: tuple[TileStore, TileStore, Path]) -> None:
    full, part, _ = stores
    rng = np.random.default_rng(0)
    xy = _drive_xy(part)
    checked = 0
    for i in range(40):
        x, y = xy[i % len(xy)] + rng.uniform(-10, 10, 2)
        yaw = rng.uniform(-math.pi, math.pi)
        for res, sampling in ((None, "exact"), (0.5, "exact"), (1.0, "level")):
            a = full.crop(x, y, yaw, 40.0, resolution_m=res, sampling=sampling)
            b = part.crop(x, y, yaw, 40.0, resolution_m=res, sampling=sampling)
            assert np.array_equal(a, b), (x, y, yaw, res)
            assert part.crop_valid(x, y, yaw, 40.0, resolution_m=res).all()
            checked += 1
    assert checked == 120
    # the built shards hold the same bytes' worth of map: per-block pixel counts agree
    for r, c in part.coverage or ():
        win = (r * SHARD_PX, c * SHARD_PX, SHARD_PX, SHARD_PX)
        rf, cf = full.grid.world_to_pixel(*part.grid.pixel_to_world(win[1], win[0]))
        assert np.array_equal(part.read(*win), full.read(round(float(cf)), round(float(rf)), SHARD_PX, SHARD_PX))


def test_crops_outside_the_corridor_are_refused_and_marked_invalid(stores: tuple[TileStore, TileStore, Path]) -> None:
    full, part, _ = stores
    assert part.coverage is not None
    g = part.grid
    rows, cols = g.height_px // SHARD_PX, g.width_px // SHARD_PX
    missing = [(r, c) for r in range(rows) for c in range(cols) if (r, c) not in part.coverage]
    assert missing, "the corridor covers the whole grid: the test needs blocks outside it"
    r, c = missing[0]
    x, y = (float(v) for v in g.pixel_to_world((c + 0.5) * SHARD_PX, (r + 0.5) * SHARD_PX))
    assert not part.covers(x, y) and full.covers(x, y)
    with pytest.raises(UvilarError, match=r"outside the corridor.*--radius-m"):
        part.crop(x, y, 0.0, 20.0)
    assert not part.crop_valid(x, y, 0.0, 20.0).any()
    # the loader's short cut (four corners inside the grid = all valid) must not hold for a corridor store
    from uvilar.datasets.loader import crop_valid

    assert not crop_valid(part, x, y, 0.0, 20.0, RES).any() and crop_valid(full, x, y, 0.0, 20.0, RES).all()
    # a crop half in the corridor is refused too, and its mask says which half is valid
    inside = sorted(part.coverage)[0]
    edge_x = g.origin_x_m + inside[1] * SHARD_PX * RES  # the corridor's west edge of that block
    edge_y = g.origin_y_m - (inside[0] + 0.5) * SHARD_PX * RES
    if (inside[0], inside[1] - 1) not in part.coverage and inside[1] > 0:
        with pytest.raises(UvilarError):
            part.crop(edge_x, edge_y, 0.0, 20.0)
        mask = part.crop_valid(edge_x, edge_y, 0.0, 20.0)
        assert mask.any() and not mask.all()


def test_a_sample_set_gives_its_poses_and_priors(tmp_path: Path, stores: tuple[TileStore, TileStore, Path]) -> None:
    _, part, _ = stores
    set_dir = tmp_path / "set"
    xy = _drive_xy(part)
    # the minimal set files read_sample_set checks: a manifest and its samples
    from uvilar.datasets.frames import Frame
    from uvilar.datasets.samples import Sample, write_sample_set

    samples = []
    for i, (x, y) in enumerate(xy):
        pose = np.eye(4)
        pose[:2, 3] = (x, y)
        frame = Frame(f"f{i}", "test", [], pose, float(i), "drive", "berlin", {})
        samples.append(Sample(frame, np.array([x + 5.0, y, 0.0]), "all", "default", None, None))
    write_sample_set(
        set_dir,
        samples,
        stores={"default": part.path},
        noise={"name": "fine", "seed": 0, "params": {}},
        crop_size_m=40.0,
        search_radius_m=5.0,
        search_yaw_deg=5.0,
    )
    pts, record = around_poses(set_dir, part.crs)
    assert record["kind"] == "sample_set" and record["poses"] == 2 * len(xy)
    assert np.allclose(np.sort(pts[:, 0]), np.sort(np.concatenate([xy[:, 0], xy[:, 0] + 5.0])))
    # another CRS: the same points, moved
    utm, _ = around_poses(set_dir, "EPSG:32633")
    assert np.all(np.abs(utm[:, 0] - 390_000) < 20_000)


def test_csv_of_store_metres(tmp_path: Path) -> None:
    p = tmp_path / "xy.csv"
    p.write_text("x,y\n10.5,-3\n\n700,800\n")
    pts, record = around_poses(p, "EPSG:32633")
    assert pts.tolist() == [[10.5, -3.0], [700.0, 800.0]] and record["kind"] == "csv"
    corridor = Corridor.around(pts, 50.0, 512.0)
    # (10.5, −3) is 3 m from the blocks north of it and 10.5 m from those west of it; (700, 800) far from edges
    assert corridor.blocks == {(0, 0), (-1, 0), (0, -1), (-1, -1), (-2, 1)}


def test_corridor_is_part_of_the_build_key(tmp_path: Path, data_dir: Path) -> None:
    extract = data_dir / "osm" / "berlin-siegessaeule.osm.gz"
    src = OsmSource(extract)
    a = corridor_around(_csv(tmp_path / "a.csv", DRIVE[:2]), 30.0, src.crs, 0.25)
    b = corridor_around(_csv(tmp_path / "b.csv", DRIVE[:2]), 600.0, src.crs, 0.25)
    first = build_store(src, tmp_path / "s.zarr", quiet=True, around=a)
    again = build_store(src, tmp_path / "s.zarr", quiet=True, around=a)
    assert again.reused
    wider = build_store(src, tmp_path / "s.zarr", quiet=True, around=b, force=True)
    assert not wider.reused and len(wider.metadata.stats["coverage_blocks"]) >= len(
        first.metadata.stats["coverage_blocks"]
    )
    meta = json.loads((tmp_path / "s.zarr" / "zarr.json").read_text())["attributes"]["uvilar"]
    assert meta["options"]["around"]["radius_m"] == 600.0


def test_a_kitti_drive_gives_its_oxts_positions(tmp_path: Path, load_generator, data_dir: Path) -> None:  # type: ignore[no-untyped-def]
    from pyproj import Transformer

    root = load_generator("kitti").generate(tmp_path / "kitti", data_dir, num_frames=6, corrupt_packets=[2])
    crs = "EPSG:32632"
    pts, record = around_poses(root, crs)
    assert record["kind"] == "kitti_oxts" and record["poses"] == 5  # the NaN packet is left out
    first = sorted(root.glob("**/oxts/data/*.txt"))[0].read_text().split()
    x, y = Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(float(first[1]), float(first[0]))
    assert np.allclose(pts[0], (x, y))
    assert np.all(np.hypot(*(pts - pts[0]).T) < 100)  # a short drive: 10 m/s for half a second


def test_maps_info_says_a_store_is_a_corridor(stores: tuple[TileStore, TileStore, Path]) -> None:
    from uvilar.maps.info import format_info, store_info

    full, part, _ = stores
    info = store_info(part)
    assert info["corridor_blocks"] == len(part.coverage or ()) and store_info(full)["corridor_blocks"] is None
    assert f"corridor     built only around the drives: {info['corridor_blocks']} of" in format_info(info)
    assert "corridor" not in format_info(store_info(full))
