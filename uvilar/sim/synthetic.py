"""A seeded synthetic localization set that follows the batch contract exactly.

A random road network is painted into a world raster (classes road, lane line, crossing,
building footprint); each sample draws a ground-truth pose on a road, a prior pose by
uniform noise within the search region, crops the map around the prior with the tile
store's own crop transform (:func:`uvilar.maps.grid.crop_affine`) and renders pinhole
camera images of the painted ground plane as seen from the ground-truth pose. Image and
map are therefore geometrically consistent, so a model can really learn (and overfit) it.
Used by the tests, the benchmark, and ``uvilar train --data synthetic:N``.

It shares the simulator's camera model: rays and their ground-plane hits come from
:func:`uvilar.sim.camera.ground_rays`, the camera mount from
:func:`uvilar.datasets.frames.camera_mount`; items are batched by the loader's
:func:`uvilar.datasets.loader.collate`, like a real sample set's. What it keeps of its own
is the flat look (one colour per class, nearest cell, no occluders), which is all a smoke
test and a learning test need and costs a fraction of :func:`uvilar.sim.camera.render`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset

from uvilar.batch import IMAGENET_MEAN, IMAGENET_STD
from uvilar.datasets.frames import camera_mount
from uvilar.geometry import compose, pose_to_se3, relative
from uvilar.io import write_image
from uvilar.maps.grid import Grid, crop_affine, crop_size_px
from uvilar.sim.camera import ground_rays

CLASS_NAMES = ("road", "lane_line", "crossing", "building")
CLASS_COLOURS = np.array([[0.25, 0.25, 0.27], [0.95, 0.95, 0.9], [0.9, 0.85, 0.2], [0.7, 0.3, 0.25]])
GROUND, SKY = np.array([0.45, 0.55, 0.35]), np.array([0.6, 0.75, 0.95])
# nuScenes-like rig: front, front-left, back-left, back, back-right, front-right
SIX_CAMERA_YAWS_DEG = (0.0, 55.0, 110.0, 180.0, -110.0, -55.0)


@dataclass(frozen=True)
class SyntheticConfig:
    num_samples: int = 16
    seed: int = 0
    num_cameras: int = 1
    image_hw: tuple[int, int] = (64, 128)
    fov_deg: float = 90.0
    camera_height_m: float = 1.6
    crop_size_m: float = 64.0
    map_resolution_m: float = 0.5
    search_radius_m: float = 4.0
    search_yaw_deg: float = 4.0
    world_size_m: float = 400.0


def paint_world(size_m: float, resolution_m: float, rng: np.random.Generator) -> tuple[Grid, NDArray[np.uint8]]:
    """A random road network → (grid, uint8 [4, H, W] coverage 0/255) and road centre samples."""
    grid = Grid(0.0, size_m, resolution_m, round(size_m / resolution_m), round(size_m / resolution_m))
    h, w = grid.height_px, grid.width_px
    layers = np.zeros((len(CLASS_NAMES), h, w), np.uint8)
    for _ in range(14):
        x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
        ang = rng.uniform(0, math.pi)
        d = np.array([math.cos(ang), math.sin(ang)]) * 2 * w
        p0 = (int(x0 - d[0]), int(y0 - d[1]))
        p1 = (int(x0 + d[0]), int(y0 + d[1]))
        width_px = int(rng.uniform(6, 12) / resolution_m)
        cv2.line(layers[0], p0, p1, (255,), width_px)
        cv2.line(layers[1], p0, p1, (255,), max(1, int(0.3 / resolution_m)))
    for _ in range(60):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        cw, ch = (rng.uniform(4, 14, 2) / resolution_m).astype(int)
        cv2.rectangle(layers[2], (int(cx), int(cy)), (int(cx + cw / 3), int(cy + ch / 3)), (255,), -1)
    layers[2] &= layers[0]
    for _ in range(250):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        cw, ch = (rng.uniform(6, 20, 2) / resolution_m).astype(int)
        cv2.rectangle(layers[3], (int(cx), int(cy)), (int(cx + cw), int(cy + ch)), (255,), -1)
    layers[3] &= ~layers[0]
    return grid, layers


class SyntheticLocalizationDataset(Dataset[dict[str, Any]]):
    """Samples of the batch contract (unbatched; batch them with :func:`uvilar.datasets.loader.collate`)."""

    class_names = CLASS_NAMES

    def __init__(self, config: SyntheticConfig | None = None, **overrides: Any) -> None:
        self.config = config or SyntheticConfig(**overrides)
        self._world: tuple[Grid, NDArray[np.uint8]] | None = None

    @property
    def in_channels(self) -> int:
        return len(CLASS_NAMES)

    def __len__(self) -> int:
        return self.config.num_samples

    def world(self) -> tuple[Grid, NDArray[np.uint8]]:
        if self._world is None:  # painted on first use, not at construction
            self._world = paint_world(self.config.world_size_m, 0.25, np.random.default_rng(self.config.seed))
        return self._world

    def _gt_pose(self, rng: np.random.Generator) -> NDArray[np.float64]:
        grid, layers = self.world()
        margin = int(self.config.crop_size_m / grid.resolution_m)
        for _ in range(1000):
            r = rng.integers(margin, grid.height_px - margin)
            c = rng.integers(margin, grid.width_px - margin)
            if layers[0, r, c]:
                break
        x, y = grid.pixel_to_world(c + 0.5, r + 0.5)
        return np.array([float(x), float(y), rng.uniform(-math.pi, math.pi)])

    def render(
        self,
        pose: NDArray[np.float64],
        cam_to_vehicle: NDArray[np.float64],
        k: NDArray[np.float64],
        rng: np.random.Generator,
    ) -> NDArray[np.float32]:
        """Pinhole view of the painted ground plane from world ``pose`` → float32 [3, H, W] in [0, 1]."""
        grid, layers = self.world()
        hgt, wid = self.config.image_hw
        d, o, t = ground_rays(cam_to_vehicle, k, wid, hgt)
        ground = (d[:, 2] < -1e-6) & (t < 200)
        pts = o[:2] + d[:, :2] * np.where(ground, t, 0.0)[:, None]
        world = compose(pose, np.stack([pts[:, 0], pts[:, 1], np.zeros(len(pts))], -1))
        col, row = grid.cell_index(world[:, 0], world[:, 1])
        inside = ground & (col >= 0) & (col < grid.width_px) & (row >= 0) & (row < grid.height_px)
        ci = np.clip(col, 0, grid.width_px - 1)
        ri = np.clip(row, 0, grid.height_px - 1)
        img = np.where(ground[:, None], GROUND, SKY)
        for cls in range(len(CLASS_NAMES)):
            hit = inside & (layers[cls, ri, ci] > 0)
            img[hit] = CLASS_COLOURS[cls]
        img = img + rng.normal(0, 0.02, img.shape)
        result: NDArray[np.float32] = np.clip(img.T.reshape(3, hgt, wid), 0, 1).astype(np.float32)
        return result

    def frame_id(self, index: int) -> str:
        """The frame id of item ``index``."""
        return f"synthetic-{self.config.seed}-{index:06d}"

    def ground_truth(self, index: int) -> NDArray[np.float64]:
        """The ground-truth pose (x_m, y_m, yaw_rad) of item ``index`` (its ``gt_pose``), without rendering it."""
        return self._gt_pose(np.random.default_rng([self.config.seed, index]))

    def __getitem__(self, index: int) -> dict[str, Any]:
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, index])
        grid, layers = self.world()
        gt = self._gt_pose(rng)
        yaw_r = math.radians(cfg.search_yaw_deg)
        noise = np.array(
            [
                rng.uniform(-cfg.search_radius_m, cfg.search_radius_m),
                rng.uniform(-cfg.search_radius_m, cfg.search_radius_m),
                rng.uniform(-yaw_r, yaw_r),
            ]
        )
        prior = compose(gt, noise)
        s = crop_size_px(cfg.crop_size_m, cfg.map_resolution_m)
        aff = crop_affine(grid, prior[0], prior[1], prior[2], s, cfg.map_resolution_m)
        crop = (
            np.stack(
                [cv2.warpAffine(layer, aff, (s, s), flags=cv2.INTER_AREA | cv2.WARP_INVERSE_MAP) for layer in layers]
            ).astype(np.float32)
            / 255.0
        )
        hgt, wid = cfg.image_hw
        f = wid / 2 / math.tan(math.radians(cfg.fov_deg) / 2)
        k = np.array([[f, 0, wid / 2 - 0.5], [0, f, hgt / 2 - 0.5], [0, 0, 1.0]])
        yaws = SIX_CAMERA_YAWS_DEG[: cfg.num_cameras] if cfg.num_cameras <= 6 else (0.0,) * cfg.num_cameras
        extr = [camera_mount(0.0, 0.0, math.radians(a), (0.0, 0.0, cfg.camera_height_m)) for a in yaws]
        mean = np.array(IMAGENET_MEAN, np.float32).reshape(3, 1, 1)
        std = np.array(IMAGENET_STD, np.float32).reshape(3, 1, 1)
        imgs = np.stack([(self.render(gt, e, k, rng) - mean) / std for e in extr])
        return {
            "images": torch.from_numpy(imgs),
            "intrinsics": torch.from_numpy(np.stack([k] * len(extr)).astype(np.float32)),
            "cam_to_vehicle": torch.from_numpy(np.stack(extr).astype(np.float32)),
            "camera_valid": torch.ones(len(extr), dtype=torch.bool),
            "map": torch.from_numpy(crop),
            "map_valid": torch.ones(s, s, dtype=torch.bool),
            "map_resolution_m": torch.tensor(cfg.map_resolution_m, dtype=torch.float32),
            "gt_pose_in_crop": torch.from_numpy(relative(prior, gt).astype(np.float32)),
            "prior_pose": torch.from_numpy(prior),
            "gt_pose": torch.from_numpy(gt),
            "search_radius_m": torch.tensor(cfg.search_radius_m, dtype=torch.float32),
            "search_yaw_rad": torch.tensor(yaw_r, dtype=torch.float32),
            "frame_id": self.frame_id(index),
        }


def export_sample_set(dataset: SyntheticLocalizationDataset, out_dir: str | Path, splits: dict[str, range]) -> Path:
    """Write the synthetic world as a real tile store and its frames as a real sample set.

    ``splits``: split name → sample indices. Images are PNG files under ``out_dir/images``;
    the store is ``out_dir/world.zarr``; the set is ``out_dir/set`` (the returned path),
    readable by :class:`uvilar.datasets.loader.LocalizationDataset`.
    """
    from uvilar.datasets.frames import Camera, Frame
    from uvilar.datasets.samples import Sample, write_sample_set
    from uvilar.maps.store import StoreMetadata, write_store
    from uvilar.maps.taxonomy import ClassInfo

    root = Path(out_dir)
    grid, layers = dataset.world()
    meta = StoreMetadata(
        crs="EPSG:32632",
        grid=grid,
        classes=tuple(ClassInfo(n, "area") for n in CLASS_NAMES),
        source={"kind": "synthetic", "seed": dataset.config.seed},
        builder_version="synthetic",
        build_time="2026-01-01T00:00:00",
        options={},
    )
    store = write_store(root / "world.zarr", np.ascontiguousarray(layers), meta)
    mean = np.array(IMAGENET_MEAN, np.float32).reshape(3, 1, 1)
    std = np.array(IMAGENET_STD, np.float32).reshape(3, 1, 1)
    samples = []
    (root / "images").mkdir(parents=True, exist_ok=True)
    for split, indices in splits.items():
        for idx in indices:
            item = dataset[idx]
            cams = []
            for c in range(item["images"].shape[0]):
                rgb = (item["images"][c].numpy() * std + mean).clip(0, 1)
                path = root / "images" / f"{idx:06d}_{c}.png"
                write_image(path, (rgb.transpose(1, 2, 0)[:, :, ::-1] * 255).round().astype(np.uint8))
                h, w = rgb.shape[1:]
                cams.append(
                    Camera(
                        f"cam{c}",
                        str(path),
                        item["intrinsics"][c].double().numpy(),
                        item["cam_to_vehicle"][c].double().numpy(),
                        w,
                        h,
                    )
                )
            v2w = pose_to_se3(item["gt_pose"].numpy())
            frame = Frame(f"synthetic/{idx:06d}", "synthetic", tuple(cams), v2w, float(idx), "synthetic", "world")
            samples.append(Sample(frame, item["prior_pose"].numpy(), split, "world"))
    return write_sample_set(
        root / "set",
        samples,
        stores={"world": store.path},
        noise={
            "name": "uniform",
            "seed": dataset.config.seed,
            "params": {"radius_m": dataset.config.search_radius_m, "yaw_deg": dataset.config.search_yaw_deg},
        },
        crop_size_m=dataset.config.crop_size_m,
        search_radius_m=dataset.config.search_radius_m,
        search_yaw_deg=dataset.config.search_yaw_deg,
        source={"kind": "synthetic"},
        data_root=root,
    )
