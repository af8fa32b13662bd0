"""The torch loader: the batch contract, geometry of crops and intrinsics, determinism, workers."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from uvilar.batch import REQUIRED_KEYS
from uvilar.datasets.kitti import kitti_frames
from uvilar.datasets.loader import LocalizationDataset, collate, resize_intrinsics
from uvilar.datasets.nuscenes import nuscenes_frames
from uvilar.datasets.prepare import PrepareOptions, nuscenes_to_store, prepare_sample_set
from uvilar.errors import UvilarError
from uvilar.geometry import relative
from uvilar.maps.grid import vehicle_to_crop_pixel
from uvilar.maps.store import TileStore

from .conftest import UTM32


@pytest.fixture(scope="module")
def kitti_set(tmp_path_factory: pytest.TempPathFactory, kitti_root: Path, kitti_store: TileStore) -> Path:
    path, _ = prepare_sample_set(
        tmp_path_factory.mktemp("sets") / "kitti",
        kitti_frames(kitti_root, UTM32),
        {"default": kitti_store.path},
        PrepareOptions(noise="reloc", seed=1, quiet=True, data_root=kitti_root),
    )
    return path


@pytest.fixture(scope="module")
def nus_sets(tmp_path_factory: pytest.TempPathFactory, nus_root: Path, onenorth_store: TileStore) -> dict[str, Path]:
    out = {}
    for cams in ("all", "CAM_FRONT"):
        out[cams], _ = prepare_sample_set(
            tmp_path_factory.mktemp("sets") / f"nus_{cams}",
            nuscenes_frames(nus_root, cameras=cams),
            {"singapore-onenorth": onenorth_store.path},
            PrepareOptions(noise="fine", seed=2, to_store=nuscenes_to_store, quiet=True, data_root=nus_root),
        )
    return out


def test_items_follow_the_batch_contract(kitti_set: Path) -> None:
    ds = LocalizationDataset(kitti_set, image_size=(96, 320))
    batch = collate([ds[0], ds[1], ds[2]])
    assert set(REQUIRED_KEYS) <= set(batch)
    s = round(128.0 / 0.5)
    expect = {
        "images": ((3, 1, 3, 96, 320), torch.float32),
        "intrinsics": ((3, 1, 3, 3), torch.float32),
        "cam_to_vehicle": ((3, 1, 4, 4), torch.float32),
        "camera_valid": ((3, 1), torch.bool),
        "map": ((3, 3, s, s), torch.float32),
        "map_valid": ((3, s, s), torch.bool),
        "map_resolution_m": ((3,), torch.float32),
        "gt_pose_in_crop": ((3, 3), torch.float32),
        "prior_pose": ((3, 3), torch.float64),
        "gt_pose": ((3, 3), torch.float64),
        "search_radius_m": ((3,), torch.float32),
        "search_yaw_rad": ((3,), torch.float32),
    }
    for key, (shape, dtype) in expect.items():
        assert tuple(batch[key].shape) == shape and batch[key].dtype == dtype, key
    assert batch["frame_id"][0].startswith("kitti/2011_09_26_drive_0001_sync/")
    assert float(batch["map"].max()) <= 1.0 and float(batch["map"].min()) >= 0.0
    assert batch["search_radius_m"][0] == 30.0
    assert batch["search_yaw_rad"][0] == pytest.approx(np.deg2rad(30.0))
    # normalized images: roughly zero-mean, unit-scale
    assert abs(float(batch["images"].mean())) < 1.5


def test_map_crop_and_pose_are_in_the_prior_frame(kitti_set: Path, kitti_store: TileStore) -> None:
    ds = LocalizationDataset(kitti_set, image_size=(64, 128), map_resolution_m=1.0)
    item = ds[4]
    prior, gt = item["prior_pose"].numpy(), item["gt_pose"].numpy()
    np.testing.assert_allclose(item["gt_pose_in_crop"].numpy(), relative(prior, gt), atol=1e-5)
    crop = kitti_store.crop(*prior, 128.0, resolution_m=1.0)
    np.testing.assert_allclose(item["map"].numpy(), crop / 255.0, atol=1e-6)
    np.testing.assert_array_equal(item["map_valid"].numpy(), kitti_store.crop_valid(*prior, 128.0, resolution_m=1.0))
    assert item["map"].shape[-1] == 128 and float(item["map_resolution_m"]) == 1.0


def test_ground_truth_in_the_crop_lands_on_real_drivable_area(nus_sets: dict[str, Path]) -> None:
    ds = LocalizationDataset(nus_sets["CAM_FRONT"], split="mini_train", image_size=(45, 80))
    for i in range(len(ds)):
        item = ds[i]
        x, y, _ = item["gt_pose_in_crop"].numpy()
        s = item["map"].shape[-1]
        r, c = vehicle_to_crop_pixel(x, y, s, float(item["map_resolution_m"]))
        # the crop is around the (noisy) prior; the GT, mapped through the crop frame, is on the road
        assert item["map"][0, int(r), int(c)] == pytest.approx(1.0), item["frame_id"]
        assert abs(x) <= 2 * 2**0.5 and abs(y) <= 2 * 2**0.5


def test_resized_intrinsics_project_consistently(nus_sets: dict[str, Path]) -> None:
    ds = LocalizationDataset(nus_sets["all"], image_size=(450, 400))
    item = ds[0]
    cam = ds.samples[0].frame.cameras[0]
    k0 = cam.intrinsics
    k1 = item["intrinsics"][0].double().numpy()
    p = np.array([1.5, -0.7, 12.0])
    u0 = (k0 @ p)[:2] / p[2]
    u1 = (k1 @ p)[:2] / p[2]
    # a point's position relative to the image edges is unchanged (pixel centres at +0.5)
    np.testing.assert_allclose((u1 + 0.5) / [400, 450], (u0 + 0.5) / [cam.width_px, cam.height_px], atol=1e-6)
    np.testing.assert_allclose(resize_intrinsics(k0, 1.0, 1.0), k0)
    assert item["images"].shape == (6, 3, 450, 400)


def test_collate_pads_cameras(nus_sets: dict[str, Path]) -> None:
    six = LocalizationDataset(nus_sets["all"], image_size=(32, 56))[0]
    one = LocalizationDataset(nus_sets["CAM_FRONT"], image_size=(32, 56))[1]
    batch = collate([one, six])
    assert batch["images"].shape == (2, 6, 3, 32, 56)
    assert batch["camera_valid"].tolist() == [[True] + [False] * 5, [True] * 6]
    assert torch.all(batch["images"][0, 1:] == 0)
    assert torch.equal(batch["intrinsics"][0, 3], torch.eye(3)) and torch.equal(
        batch["cam_to_vehicle"][0, 5], torch.eye(4)
    )


def test_augmentation_is_seeded_and_photometric_only(kitti_set: Path) -> None:
    plain = LocalizationDataset(kitti_set, image_size=(48, 160))
    aug = LocalizationDataset(kitti_set, image_size=(48, 160), train_augment=True, seed=5)
    a, b = aug[2], LocalizationDataset(kitti_set, image_size=(48, 160), train_augment=True, seed=5)[2]
    assert torch.equal(a["images"], b["images"])
    assert not torch.equal(a["images"], plain[2]["images"])
    assert not torch.equal(
        a["images"], LocalizationDataset(kitti_set, image_size=(48, 160), train_augment=True, seed=6)[2]["images"]
    )
    for key in ("intrinsics", "cam_to_vehicle", "map", "gt_pose_in_crop", "prior_pose", "gt_pose"):
        assert torch.equal(a[key], plain[2][key]), key
    aug.set_epoch(1)
    assert not torch.equal(aug[2]["images"], a["images"])


def test_workers_give_the_same_batches(kitti_set: Path) -> None:
    ds = LocalizationDataset(kitti_set, image_size=(48, 160), train_augment=True, seed=3)
    serial = list(DataLoader(ds, batch_size=3, collate_fn=collate, num_workers=0))
    parallel = list(DataLoader(ds, batch_size=3, collate_fn=collate, num_workers=2))
    assert len(serial) == len(parallel) == 4
    for s, p in zip(serial, parallel, strict=True):
        assert s["frame_id"] == p["frame_id"]
        for key in ("images", "map", "gt_pose_in_crop", "prior_pose"):
            assert torch.equal(s[key], p[key]), key


def test_missing_files_at_load_time_say_what_to_do(kitti_set: Path, tmp_path: Path, kitti_store: TileStore) -> None:
    moved = tmp_path / "set"
    shutil.copytree(kitti_set, moved)
    ds = LocalizationDataset(moved, data_root=tmp_path / "nowhere", image_size=(32, 32))
    with pytest.raises(UvilarError, match=r"cannot read image .* pass data_root="):
        ds[0]
    with pytest.raises(UvilarError, match=r"store 'default' of sample set .* is missing at .* pass stores="):
        LocalizationDataset(moved, stores={"default": tmp_path / "gone.zarr"})
    with pytest.raises(UvilarError, match="image_size must be"):
        LocalizationDataset(moved, image_size=(0, 10))


def test_fast_validity_mask_equals_the_store_mask(kitti_store: TileStore) -> None:
    from uvilar.datasets.loader import crop_valid

    x0, y0, x1, y1 = kitti_store.grid.bounds_m
    rng = np.random.default_rng(0)
    inside_seen = edge_seen = False
    for _ in range(40):
        x, y = rng.uniform(x0 - 40, x1 + 40), rng.uniform(y0 - 40, y1 + 40)
        yaw = rng.uniform(-np.pi, np.pi)
        fast = crop_valid(kitti_store, x, y, yaw, 64.0, 1.0)
        np.testing.assert_array_equal(fast, kitti_store.crop_valid(x, y, yaw, 64.0, resolution_m=1.0))
        inside_seen |= bool(fast.all())
        edge_seen |= bool(fast.any() and not fast.all())
    assert inside_seen and edge_seen


def test_images_are_rgb_and_imagenet_normalized(kitti_set: Path) -> None:
    import cv2

    from uvilar.batch import IMAGENET_MEAN, IMAGENET_STD

    ds = LocalizationDataset(kitti_set, image_size=(375, 1242))  # native size: no resampling
    path = ds.sample_set.image_path(ds.samples[0].frame.cameras[0])
    rgb = cv2.imread(str(path))[:, :, ::-1].astype(np.float32) / 255.0
    expected = ((rgb - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)).transpose(2, 0, 1)
    np.testing.assert_allclose(ds[0]["images"][0].numpy(), expected, atol=1e-5)
    np.testing.assert_allclose(ds[0]["intrinsics"][0].numpy(), ds.samples[0].frame.cameras[0].intrinsics, rtol=1e-6)


def test_a_store_given_as_a_file_url_works_in_sets_the_loader_and_its_workers(
    tmp_path: Path, kitti_root: Path, kitti_store: TileStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A set whose manifest records a URL store opens it only when remote stores are allowed."""
    from uvilar.datasets.samples import ALLOW_REMOTE_ENV, read_sample_set

    read = kitti_frames(kitti_root, UTM32)
    url = f"file://{kitti_store.path.resolve()}"
    options = PrepareOptions(noise="reloc", seed=1, quiet=True, data_root=kitti_root)
    monkeypatch.setenv(ALLOW_REMOTE_ENV, "1")
    path, _ = prepare_sample_set(tmp_path / "url", read, {"default": url}, options)
    monkeypatch.delenv(ALLOW_REMOTE_ENV)
    with pytest.raises(UvilarError, match=f"is a URL .*set {ALLOW_REMOTE_ENV}=1, or pass --store default=PATH"):
        read_sample_set(path)
    monkeypatch.setenv(ALLOW_REMOTE_ENV, "1")
    ss = read_sample_set(path)
    assert ss.manifest["stores"]["default"]["path"] == url and ss.stores["default"] == url
    local, _ = prepare_sample_set(tmp_path / "local", read, {"default": kitti_store.path}, options)
    a = LocalizationDataset(path, image_size=(32, 64), map_resolution_m=0.5)
    b = LocalizationDataset(local, image_size=(32, 64), map_resolution_m=0.5)
    assert a.store("default").local is False
    for i in (0, len(a) - 1):
        assert torch.equal(a[i]["map"], b[i]["map"]) and torch.equal(a[i]["map_valid"], b[i]["map_valid"])
    # DataLoader workers reopen the URL store in their own process
    batch = next(iter(DataLoader(a, batch_size=2, num_workers=1, collate_fn=collate)))
    assert torch.equal(batch["map"][0], b[0]["map"])
    # the set's URL can be overridden like a path, and a bad one fails with the fix
    with pytest.raises(UvilarError, match="cannot be opened"):
        LocalizationDataset(path, stores={"default": f"file://{tmp_path}/nothing.zarr"})


def test_class_names_are_the_stores_channel_order(kitti_set: Path, kitti_store: TileStore) -> None:
    ds = LocalizationDataset(kitti_set, image_size=(96, 320))
    assert ds.class_names == list(kitti_store.class_names)
    assert len(ds.class_names) == ds[0]["map"].shape[0]
