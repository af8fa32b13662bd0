"""`uvilar maps build --nuscenes DATAROOT --map NAME|all`, then `maps info`, through uvilar.cli.main."""

from __future__ import annotations

import json
from pathlib import Path
from types import ModuleType

import pytest
from shapely.geometry import box
from uvilar.cli.main import main

from uvilar.maps.nuscenes.crs import MAP_NAMES, MapFrame, map_crs
from uvilar.maps.store import open_store

from .conftest import MAP


def test_build_info_and_reuse(tmp_path: Path, generator: ModuleType, capsys: pytest.CaptureFixture[str]) -> None:
    generator.generate(tmp_path / "root", MAP, size_m=100.0)
    out = tmp_path / "onenorth.zarr"
    argv = ["maps", "build", "--nuscenes", str(tmp_path / "root"), "--map", MAP, "--out", str(out), "-q"]
    assert main(argv) == 0
    assert "built in" in capsys.readouterr().out
    store = open_store(out)
    assert store.crs == map_crs(MAP) and "lane_centreline" in store.class_names
    assert main(argv) == 0
    assert "reused existing" in capsys.readouterr().out
    assert main(["maps", "info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "nuscenes" in info and "road_boundary" in info
    # the map frame is a real CRS: a window centred by lon/lat renders
    lon, lat = MapFrame(MAP).to_wgs84(200.0, 200.0)
    png = tmp_path / "view.png"
    assert main(["maps", "render", str(out), "-o", str(png), "--center-lonlat", f"{lon},{lat}", "--size", "80"]) == 0
    assert png.stat().st_size > 1000


def test_all_builds_one_store_per_map(tmp_path: Path, generator: ModuleType) -> None:
    for name in MAP_NAMES:
        generator.generate(tmp_path / "root", name, size_m=100.0, seed=len(name))
    assert (
        main(
            [
                "maps",
                "build",
                "--nuscenes",
                str(tmp_path / "root"),
                "--map",
                "all",
                "--out",
                str(tmp_path / "stores"),
                "-q",
            ]
        )
        == 0
    )
    for name in MAP_NAMES:
        assert open_store(tmp_path / "stores" / f"{name}.zarr").crs == map_crs(name)


def test_bad_input_exits_with_a_message_and_writes_nothing(
    tmp_path: Path, generator: ModuleType, capsys: pytest.CaptureFixture[str]
) -> None:
    root, out = tmp_path / "root", tmp_path / "out.zarr"

    def build(*extra: str) -> int:
        return main(["maps", "build", "--nuscenes", str(root), "--out", str(out), "-q", *extra])

    assert build("--map", MAP) == 1
    assert "no map expansion file" in capsys.readouterr().err
    assert build("--map", "singapore-central") == 2
    assert "valid: singapore-onenorth, singapore-hollandvillage" in capsys.readouterr().err
    assert build() == 2
    assert "--nuscenes needs --map" in capsys.readouterr().err
    generator.write_expansion(root, MAP, [box(0, 0, 50, 50)], version="1.0")
    assert build("--map", MAP) == 1
    assert "older than version 1.3" in capsys.readouterr().err
    generator.write_expansion(root, MAP, [])
    assert build("--map", MAP) == 1
    assert "nothing to build" in capsys.readouterr().err
    assert build("--map", "all") == 1
    assert "boston-seaport.json" in capsys.readouterr().err
    assert main(["maps", "build", "some.osm.pbf", "--nuscenes", str(root), "--map", MAP]) == 2
    assert main(["maps", "build", "--nuscenes", str(root), "--map", MAP, "--bbox", "0,0,1,1"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["root"]  # no store, no .partial


def test_a_custom_taxonomy_merges_layers_into_one_channel(tmp_path: Path, generator: ModuleType) -> None:
    generator.generate(tmp_path / "root", MAP, size_m=100.0)
    taxonomy = tmp_path / "hd.json"
    taxonomy.write_text(
        json.dumps(
            {
                "name": "pedestrian",
                "version": 1,
                "classes": [
                    {
                        "name": "pedestrian",
                        "kind": "area",
                        "rules": {"extract": "polygons", "layers": ["walkway", "ped_crossing"]},
                    },
                    {
                        "name": "curb",
                        "kind": "line",
                        "rules": {"extract": "outline", "layers": ["drivable_area"], "width_m": 0.5},
                    },
                ],
            }
        )
    )
    out = tmp_path / "ped.zarr"
    assert (
        main(
            [
                "maps",
                "build",
                "--nuscenes",
                str(tmp_path / "root"),
                "--map",
                MAP,
                "--taxonomy",
                str(taxonomy),
                "--out",
                str(out),
                "-q",
            ]
        )
        == 0
    )
    store = open_store(out)
    assert store.class_names == ["pedestrian", "curb"]
    assert store.metadata.classes[0].rules["layers"] == ["walkway", "ped_crossing"]
    assert store.metadata.source["taxonomy"] == {"name": "pedestrian", "version": 1}
