"""nuScenes frames through the real devkit, checked against the real demo keyframe and map."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from uvilar.datasets.frames import AdapterFrames
from uvilar.datasets.nuscenes import nuscenes_frames, parse_cameras
from uvilar.datasets.prepare import PrepareOptions, nuscenes_to_store, prepare_sample_set
from uvilar.datasets.samples import read_sample_set
from uvilar.errors import UvilarError
from uvilar.maps.store import TileStore

from .conftest import DEMO

DEMO_TOKEN = "ca9a282c9e77460f8360f564131a8af5"


@pytest.fixture(scope="module")
def demo() -> dict:
    return json.loads(DEMO.read_text())


@pytest.fixture(scope="module")
def all_cams(nus_root: Path) -> AdapterFrames:
    return nuscenes_frames(nus_root, "v1.0-mini", cameras="all")


def test_real_devkit_loads_the_generated_tables(nus_root: Path) -> None:
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes("v1.0-mini", str(nus_root), verbose=False)
    sample = nusc.get("sample", DEMO_TOKEN)
    assert set(sample["data"]) == {*parse_cameras("all"), "LIDAR_TOP"}
    assert nusc.get("log", nusc.scene[0]["log_token"])["location"] == "singapore-onenorth"


def test_demo_frame_matches_real_calibration(all_cams: AdapterFrames, demo: dict) -> None:
    frames = all_cams.frames
    f = next(f for f in frames if f.frame_id == f"nuscenes/{DEMO_TOKEN}")
    np.testing.assert_allclose(f.vehicle_to_world, demo["ego2global"], atol=1e-6)
    assert [c.name for c in f.cameras] == list(parse_cameras("all"))
    for cam in f.cameras:
        real = demo["cameras"][cam.name]
        np.testing.assert_allclose(cam.intrinsics, real["intrinsics"], rtol=1e-12)
        assert Path(cam.image_path).name == Path(real["file"]).name and Path(cam.image_path).is_file()
        # the camera fired dt before/after the lidar keyframe; the generated car drives on at
        # 8 m/s along its horizontal heading, so the mount, seen from the keyframe, moves by that
        dt = real["timestamp_s"] - demo["timestamp_s"]
        r0 = np.array(demo["ego2global"])[:3, :3]
        heading = r0[:2, 0] / np.linalg.norm(r0[:2, 0])
        expected = np.array(real["cam2ego"])
        expected[:3, 3] += r0.T @ np.r_[heading * 8.0 * dt, 0.0]
        np.testing.assert_allclose(cam.cam_to_vehicle, expected, atol=2e-4)
    assert f.sequence == "scene-0061" and f.location == "singapore-onenorth"


def test_single_camera_reference_gives_exact_cam2ego(nus_root: Path, demo: dict) -> None:
    frames = nuscenes_frames(
        nus_root, cameras=["CAM_FRONT"], reference_sensor="CAM_FRONT", scenes=["scene-0061"]
    ).frames
    np.testing.assert_allclose(frames[0].cameras[0].cam_to_vehicle, demo["cameras"]["CAM_FRONT"]["cam2ego"], atol=1e-6)


def test_demo_pose_lies_on_real_drivable_area(
    semantic_prior: np.ndarray, all_cams: AdapterFrames, onenorth_store: TileStore
) -> None:
    frames = all_cams.frames
    x, y, yaw = frames[0].pose
    h = semantic_prior.shape[0]
    assert semantic_prior.shape == (20250, 15856)
    # README: pixel row = H − 10·y, column = 10·x
    assert semantic_prior[int(h - 10 * y), int(10 * x)] == 255
    # and the store cut from it agrees, through the crop conventions
    crop = onenorth_store.crop(x, y, yaw, 20.0)[0]
    assert crop[38:42, 38:42].min() == 255
    # the car faces along the road: more drivable area 15 m ahead/behind than 15 m to the sides
    ahead = crop[0:4, 38:42].mean() + crop[-4:, 38:42].mean()
    sides = crop[38:42, 0:4].mean() + crop[38:42, -4:].mean()
    assert ahead > sides


def test_splits_and_skips_are_reported(all_cams: AdapterFrames, nus_root: Path) -> None:
    frames, skipped, split_of = all_cams.frames, all_cams.skipped, all_cams.split_of
    assert {split_of[f.frame_id] for f in frames if f.sequence == "scene-0061"} == {"mini_train"}
    assert {split_of[f.frame_id] for f in frames if f.sequence == "scene-0916"} == {"mini_val"}
    reasons = {s.reason: s.detail for s in skipped}
    assert set(reasons) == {"missing_image", "invalid_pose"}
    assert "CAM_FRONT image" in reasons["missing_image"] and "does not exist" in reasons["missing_image"]
    kept_val = nuscenes_frames(nus_root, splits=["mini_val"]).frames
    assert {f.sequence for f in kept_val} == {"scene-0916"}


def test_bad_arguments_name_the_fix(nus_root: Path, tmp_path: Path) -> None:
    with pytest.raises(UvilarError, match=r"no nuScenes tables for version 'v1\.0-trainval'"):
        nuscenes_frames(nus_root, "v1.0-trainval")
    with pytest.raises(UvilarError, match=r"split\(s\) \['train'\] do not exist for v1\.0-mini"):
        nuscenes_frames(nus_root, splits=["train"])
    with pytest.raises(UvilarError, match="unknown nuScenes camera"):
        parse_cameras("CAM_TOP")


def test_prepare_counts_frames_outside_the_map(
    all_cams: AdapterFrames, onenorth_store: TileStore, tmp_path: Path
) -> None:
    path, all_skipped = prepare_sample_set(
        tmp_path / "set",
        all_cams,
        {"singapore-onenorth": onenorth_store.path},
        PrepareOptions(noise="fine", seed=3, to_store=nuscenes_to_store, quiet=True),
    )
    ss = read_sample_set(path)
    assert ss.manifest["skipped"] == {
        "total": 3,
        "by_reason": {"invalid_pose": 1, "missing_image": 1, "outside_map": 1},
    }
    assert ss.splits == {"mini_train": 4, "mini_val": 1}
    outside = next(s for s in all_skipped if s.reason == "outside_map")
    assert "outside store 'singapore-onenorth' bounds" in outside.detail
    assert ss.crop_size_m == 120.0 and ss.noise["name"] == "fine"


def test_frames_reproject_into_an_osm_style_store(all_cams: AdapterFrames, store_factory) -> None:  # type: ignore[no-untyped-def]
    from pyproj import Transformer

    from uvilar.maps.nuscenes.crs import map_crs

    frame = all_cams.frames[0]
    x, y, yaw = frame.pose
    to_utm = Transformer.from_crs(map_crs("singapore-onenorth"), "EPSG:32648", always_xy=True)
    ux, uy = to_utm.transform(x, y)
    store = store_factory("EPSG:32648", (ux - 100, uy - 100, ux + 100, uy + 100), 1.0, 1)
    moved = nuscenes_to_store(frame, store)
    np.testing.assert_allclose(moved.pose[:2], (ux, uy), atol=1e-6)
    ax, ay = to_utm.transform(x + 50 * np.cos(yaw), y + 50 * np.sin(yaw))
    assert moved.pose[2] == pytest.approx(np.arctan2(ay - uy, ax - ux), abs=1e-5)
    assert abs(moved.pose[2] - yaw) > 1e-4  # the map frame's north is not UTM grid north
    # a store built from the nuScenes map itself shares the frame: no change at all
    assert (
        nuscenes_to_store(
            frame,
            store_factory(
                "EPSG:32648", (0, 0, 10, 10), 1.0, 1, source={"kind": "nuscenes", "map_name": "singapore-onenorth"}
            ),
        )
        is frame
    )


def test_a_table_naming_a_file_outside_the_dataroot_is_refused_before_it_is_read(
    nus_root: Path, onenorth_store: TileStore, tmp_path: Path
) -> None:
    import json
    import shutil

    root = tmp_path / "nuscenes"
    shutil.copytree(nus_root, root)
    table = root / "v1.0-mini" / "sample_data.json"
    rows = json.loads(table.read_text())
    cam = next(r for r in rows if r["filename"].startswith("samples/CAM_FRONT/"))
    cam["filename"] = "../../../../../../../etc/hostname"
    table.write_text(json.dumps(rows))
    read = nuscenes_frames(root, "v1.0-mini", cameras="CAM_FRONT")
    with pytest.raises(UvilarError, match="lies outside the data root"):
        prepare_sample_set(
            tmp_path / "set",
            read,
            {"singapore-onenorth": onenorth_store.path},
            PrepareOptions(to_store=nuscenes_to_store, quiet=True, data_root=root),
        )
    assert not (tmp_path / "set").exists()


def test_a_table_that_is_a_fifo_is_refused_without_blocking(nus_root: Path, tmp_path: Path) -> None:
    import os
    import shutil

    root = tmp_path / "nuscenes"
    shutil.copytree(nus_root, root)
    (root / "v1.0-mini" / "log.json").unlink()
    os.mkfifo(root / "v1.0-mini" / "log.json")
    with pytest.raises(UvilarError, match=r"log\.json is a FIFO"):
        nuscenes_frames(root, "v1.0-mini")
