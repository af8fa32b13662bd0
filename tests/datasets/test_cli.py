"""`uvilar datasets prepare|info` end to end, through the real entry point."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
import uvilar.cli.main

from uvilar.datasets.samples import read_sample_set
from uvilar.maps.store import TileStore


@pytest.fixture(autouse=True)
def only_datasets_group(monkeypatch: pytest.MonkeyPatch) -> None:
    # other command groups are tested with their own packages
    monkeypatch.setattr(uvilar.cli.main, "GROUPS", ("datasets",))


def test_prepare_nuscenes_and_info(
    nus_root: Path, onenorth_store: TileStore, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "nus"
    rc = uvilar.cli.main.main(
        [
            "datasets",
            "prepare",
            "nuscenes",
            "--dataroot",
            str(nus_root),
            "--cameras",
            "all",
            "--store",
            f"singapore-onenorth={onenorth_store.path}",
            "--noise",
            "reloc",
            "--seed",
            "4",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0
    assert "5 samples from 8 frames" in text and "invalid_pose 1, missing_image 1, outside_map 1" in text
    ss = read_sample_set(out)
    assert ss.noise["name"] == "reloc" and ss.noise["seed"] == 4 and ss.crop_size_m == 128.0
    assert ss.manifest["options"]["cameras"] == "all" and ss.manifest["data_root"] == str(nus_root.absolute())
    assert not Path(ss.samples[0].frame.cameras[0].image_path).is_absolute()

    plot = tmp_path / "plot.png"
    assert uvilar.cli.main.main(["datasets", "info", str(out), "--plot", str(plot)]) == 0
    text = capsys.readouterr().out
    assert "5 in 2 sequences; splits {'mini_train': 4, 'mini_val': 1}" in text
    assert "noise       reloc seed 4" in text and plot.stat().st_size > 10_000
    assert uvilar.cli.main.main(["datasets", "info", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["cameras_per_frame"] == [6]


def test_prepare_kitti_with_split_file(
    kitti_root: Path, kitti_store: TileStore, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "kitti"
    rc = uvilar.cli.main.main(
        [
            "datasets",
            "prepare",
            "kitti",
            "--root",
            str(kitti_root),
            "--store",
            str(kitti_store.path),
            "--split-file",
            str(kitti_root / "split.txt"),
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    ss = read_sample_set(out)
    assert ss.splits == {"split": 10} and ss.noise["name"] == "fixed"
    assert ss.noise["params"]["max_shift_m"] == 20.0 and ss.crop_size_m >= 2 * 20.0 * 2**0.5
    # rerunning without --overwrite is refused with exit status 1 and a hint
    rc = uvilar.cli.main.main(
        [
            "datasets",
            "prepare",
            "kitti",
            "--root",
            str(kitti_root),
            "--store",
            str(kitti_store.path),
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 1 and "pass --overwrite" in capsys.readouterr().err


def test_prepare_custom_and_usage_errors(
    tmp_path: Path, kitti_store: TileStore, capsys: pytest.CaptureFixture[str]
) -> None:
    import cv2
    import numpy as np

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((40, 60, 3), np.uint8))
    (tmp_path / "t.csv").write_text(
        "image_path,fx,fy,cx,cy,x_m,y_m,yaw_deg\na.png,50,50,30,20,458600,5429200,10\na.png,50,50,30,20,0,0,10\n"
    )
    rc = uvilar.cli.main.main(
        [
            "datasets",
            "prepare",
            "custom",
            "--table",
            str(tmp_path / "t.csv"),
            "--store",
            str(kitti_store.path),
            "--noise",
            "gaussian",
            "--noise-param",
            "sigma_m=1",
            "--out",
            str(tmp_path / "set"),
            "--quiet",
        ]
    )
    assert rc == 0 and "skipped 1 frames: outside_map 1" in capsys.readouterr().out
    assert read_sample_set(tmp_path / "set").noise["params"]["sigma_m"] == 1.0
    rc = uvilar.cli.main.main(
        [
            "datasets",
            "prepare",
            "custom",
            "--table",
            str(tmp_path / "t.csv"),
            "--store",
            str(kitti_store.path),
            "--noise",
            "gaussian",
            "--noise-param",
            "sigma=1",
            "--out",
            str(tmp_path / "set2"),
            "--quiet",
        ]
    )
    assert rc == 1 and "unknown gaussian parameter(s) ['sigma']" in capsys.readouterr().err
    rc = uvilar.cli.main.main(
        [
            "datasets",
            "prepare",
            "custom",
            "--table",
            str(tmp_path / "t.csv"),
            "--out",
            str(tmp_path / "set3"),
            "--quiet",
        ]
    )
    assert rc == 2 and "pass at least one --store" in capsys.readouterr().err
    assert not (tmp_path / "set2").exists() and not (tmp_path / "set3").exists()


def test_stores_in_two_crss_are_refused(
    kitti_root: Path,
    kitti_store: TileStore,
    store_factory: Callable[..., TileStore],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """KITTI and custom data are projected into their stores' one CRS: stores in two are a usage error."""
    other = store_factory("EPSG:25832", (458400.0, 5429050.0, 458850.0, 5429500.0), 0.5, 3)
    stores = ["--store", f"2011_09_26={kitti_store.path}", "--store", f"elsewhere={other.path}"]
    (tmp_path / "t.csv").write_text("image_path,fx,fy,cx,cy,x_m,y_m,yaw_deg\na.png,50,50,30,20,458600,5429200,10\n")
    for source, what, args in (
        ("kitti", "KITTI", ["--root", str(kitti_root)]),
        ("custom", "custom-data", ["--table", str(tmp_path / "t.csv")]),
    ):
        rc = uvilar.cli.main.main(
            ["datasets", "prepare", source, *args, *stores, "--out", str(tmp_path / source), "--quiet"]
        )
        assert rc == 2
        assert f"{what} stores must share one CRS, got ['EPSG:25832', 'EPSG:32632']" in capsys.readouterr().err
        assert not (tmp_path / source).exists()
