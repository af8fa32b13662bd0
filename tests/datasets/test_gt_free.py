"""Your own drive with a GNSS log and no ground truth: a table of images and recorded priors →
a GT-free sample set → `uvilar infer` (poses + σ per frame) → `uvilar evaluate` says there is
nothing to score. Real store and set formats; a tiny checkpoint trained for one step."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch
import yaml
from pyproj import Transformer
from uvilar.cli.main import main

from uvilar.datasets.custom import custom_frames, recorded_prior_summary
from uvilar.datasets.loader import LocalizationDataset, collate, require_ground_truth
from uvilar.datasets.samples import read_sample_set
from uvilar.errors import UvilarError
from uvilar.maps.store import TileStore

from .conftest import UTM32

TO_WGS84 = Transformer.from_crs(UTM32, "EPSG:4326", always_xy=True)
TO_UTM = Transformer.from_crs("EPSG:4326", UTM32, always_xy=True)
# a drive east along a street of the kitti_store (UTM 32N, Karlsruhe), 5 m between frames
EAST = [458600.0 + 5.0 * k for k in range(4)]
NORTH = 5429250.0
CAMERA = "fx,fy,cx,cy,cam_x_m,cam_z_m"
INTRINSICS = "60,60,47.5,23.5,1.5,1.6"


def write_images(folder: Path, n: int) -> None:
    rng = np.random.default_rng(3)
    for k in range(n):
        cv2.imwrite(str(folder / f"img{k}.png"), rng.integers(0, 256, (48, 96, 3), dtype=np.uint8))


def gnss_table(folder: Path, gt_frames: tuple[int, ...] = ()) -> Path:
    """A GNSS log: recorded lat/lon, compass heading and σ per frame (frame 3 without a σ); the
    frames in ``gt_frames`` also have a ground-truth pose 0.8 m north of the fix."""
    rows = []
    for k, east in enumerate(EAST):
        lon, lat = TO_WGS84.transform(east, NORTH)
        sigma = ("0.2", "5.0", "1.5", "")[k]
        sigma_deg = ("0.1", "3.0", "", "")[k]
        gt = f"{east},{NORTH + 0.8},1.0" if k in gt_frames else ",,"
        rows.append(f"f{k},drive1,img{k}.png,{INTRINSICS},{k * 0.5},{lat!r},{lon!r},91.5,{sigma},{sigma_deg},{gt}\n")
    path = folder / "gnss.csv"
    path.write_text(
        f"frame_id,sequence,image_path,{CAMERA},timestamp_s,prior_lat_deg,prior_lon_deg,"
        "prior_heading_deg,prior_sigma_m,prior_sigma_deg,x_m,y_m,yaw_deg\n" + "".join(rows)
    )
    return path


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("drive")
    write_images(folder, len(EAST))
    return folder


@pytest.fixture(scope="module")
def drive_set(drive: Path, kitti_store: TileStore) -> Path:
    out = drive / "set"
    assert (
        main(
            [
                "datasets",
                "prepare",
                "custom",
                "--table",
                str(gnss_table(drive)),
                "--store",
                str(kitti_store.path),
                "--crop-size-m",
                "32",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    return out


@pytest.fixture(scope="module")
def checkpoint(
    tmp_path_factory: pytest.TempPathFactory, kitti_store: TileStore, tiny_run_config: Callable[..., dict[str, Any]]
) -> Path:
    """One training step on a table with ground truth (the classic custom table), same store."""
    folder = tmp_path_factory.mktemp("annotated")
    write_images(folder, len(EAST))
    (folder / "gt.csv").write_text(
        f"frame_id,image_path,{CAMERA},x_m,y_m,yaw_deg\n"
        + "".join(f"g{k},img{k}.png,{INTRINSICS},{east},{NORTH},2.0\n" for k, east in enumerate(EAST))
    )
    assert (
        main(
            [
                "datasets",
                "prepare",
                "custom",
                "--table",
                str(folder / "gt.csv"),
                "--store",
                str(kitti_store.path),
                "--crop-size-m",
                "32",
                "--split-name",
                "train",
                "--out",
                str(folder / "set"),
                "--quiet",
            ]
        )
        == 0
    )
    (folder / "tiny.yaml").write_text(yaml.safe_dump(tiny_run_config()))
    torch.set_num_threads(1)
    assert (
        main(
            [
                "train",
                "--data",
                str(folder / "set"),
                "--config",
                str(folder / "tiny.yaml"),
                "--out",
                str(folder / "run"),
                "--max-steps",
                "1",
                "--no-val",
                "-q",
            ]
        )
        == 0
    )
    return folder / "run" / "checkpoints" / "last.pt"


def read_rows(pred: Path) -> list[dict]:
    return [json.loads(line) for line in (pred / "predictions.jsonl").read_text().splitlines()]


def test_gnss_log_to_infer_gives_a_pose_and_sigma_for_every_frame(
    drive_set: Path, checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pred = tmp_path / "pred"
    assert (
        main(
            [
                "infer",
                "--checkpoint",
                str(checkpoint),
                "--data",
                str(drive_set),
                "--split",
                "all",
                "--out",
                str(pred),
                "-q",
            ]
        )
        == 0
    )
    rows = read_rows(pred)
    assert [r["frame_id"] for r in rows] == [f"custom/f{k}" for k in range(len(EAST))]
    for r in rows:
        assert r["has_gt"] is False and r["gt_pose_world"] is None and r["gt_pose_in_crop"] is None
        assert np.all(np.isfinite(r["pose_world"])) and np.all(np.isfinite(r["sigma"]))
        assert all(s > 0 for s in r["sigma"])
        # the pose is near its prior (within the 32 m crop), and its WGS84 fix is the same pose
        assert np.hypot(*np.subtract(r["pose_world"][:2], r["prior_pose"][:2])) < 16.0
        x, y = TO_UTM.transform(r["lon_deg"], r["lat_deg"])
        np.testing.assert_allclose((x, y), r["pose_world"][:2], atol=1e-3)
        # compass heading vs yaw CCW from grid east: 90° − yaw, up to UTM's ≈0.43° convergence here
        yaw_deg = np.rad2deg(r["pose_world"][2])
        assert abs((90.0 - yaw_deg - r["heading_deg"] + 180.0) % 360.0 - 180.0) < 0.6

    # evaluate: nothing to score, in one line that names what the result is; exit status 1
    capsys.readouterr()
    assert main(["evaluate", str(pred)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "nothing to score: none of the 4 frames" in err and "has ground truth" in err
    assert str(pred / "predictions.jsonl") in err and "`uvilar infer`" in err
    assert not (pred / "evaluation.json").exists()


def test_the_recorded_prior_is_the_prior_and_the_crop_is_centred_on_it(
    drive: Path, drive_set: Path, kitti_store: TileStore
) -> None:
    ss = read_sample_set(drive_set)
    assert ss.noise["name"] == "recorded" and ss.num_with_gt == 0 and not ss.has_ground_truth
    assert ss.manifest["format_version"] == 3
    line = json.loads((drive_set / "samples.jsonl").read_text().splitlines()[0])
    assert line["frame"]["vehicle_to_world"] is None and line["frame"]["pose"] is None
    ds = LocalizationDataset(drive_set, image_size=(32, 64))
    for k, east in enumerate(EAST):
        item = ds[k]
        lon, lat = TO_WGS84.transform(east, NORTH)
        np.testing.assert_allclose(item["prior_pose"][:2].numpy(), TO_UTM.transform(lon, lat), atol=1e-6)
        # compass 91.5° is 1.5° south of grid east, minus the convergence
        assert float(item["prior_pose"][2]) == pytest.approx(np.deg2rad(-1.5 - 0.427), abs=2e-3)
        x, y, yaw = (float(v) for v in item["prior_pose"])
        crop = np.round(item["map"].numpy() * 255.0).astype(np.uint8)
        np.testing.assert_array_equal(crop, kitti_store.crop(x, y, yaw, 32.0))
        assert not bool(item["has_gt"])
        assert torch.isnan(item["gt_pose"]).all() and torch.isnan(item["gt_pose_in_crop"]).all()
    # a prior given in the store's CRS is taken bit for bit
    table = drive / "xy.csv"
    table.write_text(
        f"frame_id,image_path,{CAMERA},prior_x_m,prior_y_m,prior_yaw_deg\n"
        f"a,img0.png,{INTRINSICS},458612.345678901,5429251.5,33.3\n"
    )
    assert (
        main(
            [
                "datasets",
                "prepare",
                "custom",
                "--table",
                str(table),
                "--store",
                str(kitti_store.path),
                "--crop-size-m",
                "32",
                "--out",
                str(drive / "xy"),
                "--quiet",
            ]
        )
        == 0
    )
    prior = LocalizationDataset(drive / "xy", image_size=(32, 64))[0]["prior_pose"]
    assert prior.tolist() == [458612.345678901, 5429251.5, np.deg2rad(33.3)]


def test_search_region_is_three_sigma_within_the_preset(
    drive_set: Path, kitti_store: TileStore, drive: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ds = LocalizationDataset(drive_set, image_size=(32, 64))
    batch = collate([item for item in ds])
    # σ 0.2 m / 0.1° → the 1 m / 1° floor; 5 m / 3° → the fine preset's ±2 m / ±2°; 1.5 m, no σ_yaw → 2 m / 2°;
    # no σ at all → the preset's
    np.testing.assert_allclose(batch["search_radius_m"].numpy(), [1.0, 2.0, 2.0, 2.0])
    np.testing.assert_allclose(np.rad2deg(batch["search_yaw_rad"].numpy()), [1.0, 2.0, 2.0, 2.0], rtol=1e-6)
    assert batch["has_gt"].tolist() == [False] * 4
    # another prior (a tracking filter's prediction) is not described by the log's σ: the set's region
    other = ds.item(0, prior_pose=[EAST[0] + 1.0, NORTH, 0.0])
    assert float(other["search_radius_m"]) == 2.0 and float(other["prior_pose"][0]) == EAST[0] + 1.0
    # a wider preset keeps the 3σ of a poor fix
    assert (
        main(
            [
                "datasets",
                "prepare",
                "custom",
                "--table",
                str(gnss_table(drive)),
                "--store",
                str(kitti_store.path),
                "--noise",
                "reloc",
                "--crop-size-m",
                "64",
                "--out",
                str(drive / "reloc"),
                "--quiet",
            ]
        )
        == 0
    )
    assert "search region 3σ within ±30 m / ±30°" in capsys.readouterr().out
    wide = collate([item for item in LocalizationDataset(drive / "reloc", image_size=(32, 64))])
    np.testing.assert_allclose(wide["search_radius_m"].numpy(), [1.0, 15.0, 4.5, 30.0], rtol=1e-6)
    np.testing.assert_allclose(np.rad2deg(wide["search_yaw_rad"].numpy()), [1.0, 9.0, 30.0, 30.0], rtol=1e-6)


def test_the_report_says_how_the_sigmas_set_the_search_regions(
    drive: Path, drive_set: Path, kitti_store: TileStore, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # σ 5 m / 3° and 1.5 m: their 3σ is wider than the fine preset's ±2 m / ±2° (cut to it); frame 3 has no σ
    s = recorded_prior_summary(drive_set)
    assert (s.num_samples, s.with_sigma, s.cut_to_bounds, s.num_with_gt) == (4, 3, 2, 0)
    assert (s.search_radius_m, s.search_yaw_deg, s.bounds_from) == (2.0, 2.0, "fine")
    assert (
        main(
            [
                "datasets",
                "prepare",
                "custom",
                "--table",
                str(gnss_table(drive)),
                "--store",
                str(kitti_store.path),
                "--crop-size-m",
                "32",
                "--out",
                str(tmp_path / "set"),
                "--quiet",
            ]
        )
        == 0
    )
    lines = capsys.readouterr().out.splitlines()
    assert lines[1:] == [
        "priors: recorded (GNSS log) for all 4 samples, 3 with a σ; search region 3σ within ±2 m / ±2° (the 'fine' "
        "preset); 2 frames' 3σ is wider and was cut to it (a wider preset: --noise reloc)",
        "ground truth: 0 of 4 samples (`uvilar infer` predicts all; `uvilar evaluate` scores only those with ground "
        "truth; training needs it for every sample)",
    ]


def test_a_mixed_set_scores_only_the_frames_with_ground_truth(
    tmp_path: Path, kitti_store: TileStore, checkpoint: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_images(tmp_path, len(EAST))
    assert (
        main(
            [
                "datasets",
                "prepare",
                "custom",
                "--table",
                str(gnss_table(tmp_path, gt_frames=(1, 2))),
                "--store",
                str(kitti_store.path),
                "--crop-size-m",
                "32",
                "--out",
                str(tmp_path / "set"),
                "--quiet",
            ]
        )
        == 0
    )
    assert "ground truth: 2 of 4 samples" in capsys.readouterr().out
    pred = tmp_path / "pred"
    assert (
        main(
            [
                "evaluate",
                "--checkpoint",
                str(checkpoint),
                "--data",
                str(tmp_path / "set"),
                "--split",
                "all",
                "--out",
                str(pred),
                "-q",
            ]
        )
        == 0
    )
    assert "not scored: 2 frames without ground truth" in capsys.readouterr().out
    rows = read_rows(pred)
    assert [r["has_gt"] for r in rows] == [False, True, True, False]
    np.testing.assert_allclose(rows[1]["gt_pose_world"], [EAST[1], NORTH + 0.8, np.deg2rad(1.0)])
    summary = json.loads((pred / "evaluation.json").read_text())["summary"]
    assert summary["num_frames"] == 2 and summary["num_without_gt"] == 2
    per_frame = (pred / "per_frame.csv").read_text().splitlines()[1:]
    assert [line.split(",")[0] for line in per_frame] == ["custom/f1", "custom/f2"]


def test_training_on_a_set_without_ground_truth_is_refused(drive_set: Path) -> None:
    ds = LocalizationDataset(drive_set, image_size=(32, 64))
    assert ds.num_without_gt == 4 and not ds.has_ground_truth
    with pytest.raises(
        UvilarError,
        match=r"training needs ground truth, but 4 of 4 samples of .* have none.*"
        r"train on a set prepared with ground-truth poses, and use `uvilar infer`",
    ):
        require_ground_truth(ds)


def test_uvilar_train_refuses_a_set_without_ground_truth(
    drive_set: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], tiny_run_config: Callable[..., dict[str, Any]]
) -> None:
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(tiny_run_config()))
    assert (
        main(
            [
                "train",
                "--data",
                str(drive_set),
                "--config",
                str(tmp_path / "tiny.yaml"),
                "--train-split",
                "all",
                "--out",
                str(tmp_path / "run"),
                "--max-steps",
                "1",
                "--no-val",
                "-q",
            ]
        )
        == 1
    )
    assert "training needs ground truth" in capsys.readouterr().err


def test_gnss_rows_without_a_prior_are_skipped_and_ground_truth_stays_optional(drive: Path) -> None:
    (drive / "partial.csv").write_text(
        f"frame_id,image_path,{CAMERA},prior_x_m,prior_y_m,prior_heading_deg,prior_sigma_m,x_m,y_m,yaw_deg\n"
        f"a,img0.png,{INTRINSICS},458600,5429250,90,1.0,,,\n"  # prior only: no ground truth
        f"b,img1.png,{INTRINSICS},458605,5429250,90,,458605.5,5429250.2,1.0\n"  # prior and ground truth
        f"c,img2.png,{INTRINSICS},,,,,458610,5429250,0\n"  # ground truth only: no prior in a GNSS log
        f"d,img3.png,{INTRINSICS},458615,5429250,90,-1,,,\n"
    )  # a negative σ
    t = custom_frames(drive / "partial.csv", UTM32)
    assert [(f.frame_id, f.has_gt) for f in t.frames] == [("custom/a", False), ("custom/b", True)]
    assert [(s.frame_id, s.reason) for s in t.skipped] == [("custom/c", "missing_value"), ("custom/d", "invalid_prior")]
    assert "row 3: no prior_yaw_deg or prior_heading_deg" in t.skipped[0].detail
    assert "prior_sigma_m" in t.skipped[1].detail
    assert t.priors is not None and t.priors["custom/a"].tolist() == [458600.0, 5429250.0, 0.0]
    np.testing.assert_allclose(t.frames[1].pose, [458605.5, 5429250.2, np.deg2rad(1.0)])
    assert t.prior_sigmas["custom/a"][0] == 1.0 and np.isnan(t.prior_sigmas["custom/a"][1])
    assert "custom/b" not in t.prior_sigmas
    with pytest.raises(UvilarError, match="frame custom/a has no ground-truth pose"):
        _ = t.frames[0].pose


def test_a_gnss_log_with_wheel_and_gyro_rates_gets_odometry(
    drive: Path, drive_set: Path, kitti_store: TileStore
) -> None:
    # without rates there is no motion to derive odometry from (no ground truth)
    ss = read_sample_set(drive_set)
    assert ss.manifest["odometry"]["sources"] == {"rates": 0, "poses": 0, "unordered": 0, "no_gt": 1}
    assert all(s.odometry is None for s in ss.samples)
    lines = gnss_table(drive).read_text().splitlines()
    table = drive / "rates.csv"
    table.write_text("\n".join([lines[0] + ",speed_mps,yaw_rate_rps"] + [f"{r},10.0,0.0" for r in lines[1:]]) + "\n")
    assert (
        main(
            [
                "datasets",
                "prepare",
                "custom",
                "--table",
                str(table),
                "--store",
                str(kitti_store.path),
                "--crop-size-m",
                "32",
                "--out",
                str(drive / "rates"),
                "--quiet",
            ]
        )
        == 0
    )
    odo = [s.odometry for s in read_sample_set(drive / "rates").samples]
    assert odo[0] is None and all(o is not None and o[0] == pytest.approx(5.0) and o[3] == 0.5 for o in odo[1:])


def test_uvilar_track_follows_a_gnss_log_without_ground_truth(
    drive: Path, checkpoint: Path, kitti_store: TileStore, tmp_path: Path
) -> None:
    lines = gnss_table(drive).read_text().splitlines()
    table = drive / "rates_track.csv"
    table.write_text("\n".join([lines[0] + ",speed_mps,yaw_rate_rps"] + [f"{r},10.0,0.0" for r in lines[1:]]) + "\n")
    assert (
        main(
            [
                "datasets",
                "prepare",
                "custom",
                "--table",
                str(table),
                "--store",
                str(kitti_store.path),
                "--crop-size-m",
                "32",
                "--out",
                str(tmp_path / "set"),
                "--quiet",
            ]
        )
        == 0
    )
    out = tmp_path / "track"
    assert (
        main(
            [
                "track",
                "--checkpoint",
                str(checkpoint),
                "--data",
                str(tmp_path / "set"),
                "--split",
                "all",
                "--out",
                str(out),
                "-q",
            ]
        )
        == 0
    )
    rows = read_rows(out)
    assert len(rows) == len(EAST)
    assert all(r["has_gt"] is False and r["gt_pose_world"] is None for r in rows)
    assert all(np.all(np.isfinite(r["pose_world"])) and np.all(np.isfinite(r["sigma"])) for r in rows)
    summary = json.loads((out / "tracking.json").read_text())
    assert summary == {"num_frames": len(EAST), "num_without_gt": len(EAST), "scored": False, "calibration": None}
    assert "nothing to score" in (out / "tracking.md").read_text()


def test_info_plots_a_set_without_ground_truth_by_its_priors(
    drive_set: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plot = tmp_path / "plot.png"
    assert main(["datasets", "info", str(drive_set), "--plot", str(plot)]) == 0
    assert plot.stat().st_size > 10_000
