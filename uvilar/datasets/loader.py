"""The PyTorch loader over a sample set and its tile stores, following :mod:`uvilar.batch`.

Per item (the batch contract without the B dimension): images resized to
``image_size`` and normalized, intrinsics adjusted to the resized images, camera →
vehicle transforms, the map crop around the *prior* pose (from the store's ``crop``),
its validity mask, the ground-truth pose relative to the crop, world poses and the
search region. :func:`collate` pads to the largest camera count with
``camera_valid = False``.

Frames without ground truth (GT-free sets from a GNSS log, :mod:`uvilar.datasets.custom`)
give ``has_gt`` False with ``gt_pose`` / ``gt_pose_in_crop`` NaN: fine for inference, which
never reads them; training must refuse such sets (:func:`require_ground_truth`). A sample's
``search_radius_m`` / ``search_yaw_rad`` come from its recorded prior σ where it has one
(:func:`uvilar.datasets.samples.search_region`), else from the set.

Augmentation (``train_augment=True``) is photometric only — brightness, contrast and
saturation jitter, drawn per camera — so geometry (intrinsics, extrinsics, map, poses)
is untouched by construction. Geometric augmentations are deliberately left out: a
flip must mirror the map, the extrinsics and the camera order together, and the
prior noise already randomizes the pose. Every random draw comes from a generator
seeded by ``(seed, epoch, frame id)``: items are identical for any ``num_workers`` and
any sampling order; call :meth:`LocalizationDataset.set_epoch` to vary them per epoch.

Fresh priors (:meth:`LocalizationDataset.set_fresh_priors`, what training turns on for its
training split): each item's prior is drawn afresh from the set's recorded noise model, seeded
by ``(run seed, epoch, item index)`` (:class:`uvilar.datasets.noise.FreshPriors`), and the crop is
cut around it. Without that call (validation, test, inference) items keep the stored priors.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset

from uvilar.batch import IMAGENET_MEAN, IMAGENET_STD, Batch
from uvilar.datasets.noise import FreshPriors, recorded_noise_model, stable_hash
from uvilar.datasets.samples import Sample, SampleSet, read_sample_set, search_region
from uvilar.errors import UvilarError
from uvilar.geometry import relative
from uvilar.io import read_image
from uvilar.maps.grid import crop_affine, crop_size_px
from uvilar.maps.store import TileStore

_REDUCED_FLAGS = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def resize_intrinsics(k: NDArray[np.float64], scale_x: float, scale_y: float) -> NDArray[np.float64]:
    """Intrinsics after resizing an image by (scale_x, scale_y), pixel centres at +0.5."""
    out = np.array(k, dtype=np.float64)
    out[0, 0] *= scale_x
    out[0, 1] *= scale_x
    out[1, 1] *= scale_y
    out[0, 2] = (k[0, 2] + 0.5) * scale_x - 0.5
    out[1, 2] = (k[1, 2] + 0.5) * scale_y - 0.5
    return out


def load_image(path: Path, size_hw: tuple[int, int], hint_wh: tuple[int, int]) -> NDArray[np.uint8]:
    """Read an RGB image resized to ``size_hw`` → uint8[H, W, 3].

    JPEGs are decoded at 1/2, 1/4 or 1/8 scale when that still exceeds the target size
    (``hint_wh``: the recorded image size), which is several times faster.
    """
    h, w = size_hw
    flag = cv2.IMREAD_COLOR
    for r in (8, 4, 2):
        if hint_wh[0] // r >= w and hint_wh[1] // r >= h:
            flag = _REDUCED_FLAGS[r]
            break
    try:
        decoded = read_image(path, flag)  # a FIFO, a device, a folder, a huge file: refused, not read
    except UvilarError:
        if Path(path).exists():
            raise
        decoded = None
    if decoded is None:
        raise UvilarError(
            f"cannot read image {path}; check that the dataset is in place "
            "(or pass data_root= with where it is now to LocalizationDataset)"
        )
    img: NDArray[Any] = decoded
    if img.shape[:2] != (h, w):
        shrink = img.shape[0] > h or img.shape[1] > w
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    rgb: NDArray[np.uint8] = np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    return rgb


def photometric_jitter(img: NDArray[np.float32], rng: np.random.Generator, strength: float) -> NDArray[np.float32]:
    """Brightness, contrast and saturation jitter of a float RGB image in [0, 1]."""
    b, c, s = rng.uniform(1 - strength, 1 + strength, size=3)
    img = img * b
    mean = img.mean()
    img = (img - mean) * c + mean
    grey = img @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    img = (img - grey[..., None]) * s + grey[..., None]
    result: NDArray[np.float32] = np.clip(img, 0.0, 1.0).astype(np.float32)
    return result


def crop_valid(
    store: TileStore, x_m: float, y_m: float, yaw_rad: float, size_m: float, resolution_m: float
) -> NDArray[np.bool_]:
    """``store.crop_valid``, short-cut when all four corner pixels lie inside a whole-grid store.

    The common case (a crop well inside the map) then costs four points instead of S²;
    validity is convex in the crop, so inside corners mean an all-True mask.
    """
    if store.coverage is not None:  # a corridor store: inside the grid is not inside what was built
        return store.crop_valid(x_m, y_m, yaw_rad, size_m, resolution_m=resolution_m)
    size_px = crop_size_px(size_m, resolution_m)
    m = crop_affine(store.grid, x_m, y_m, yaw_rad, size_px, resolution_m)
    last = size_px - 1
    corners = np.array([[0, 0, 1], [last, 0, 1], [0, last, 1], [last, last, 1]], dtype=np.float64) @ m.T
    g = store.grid
    if np.all(
        (corners[:, 0] >= -0.5)
        & (corners[:, 0] <= g.width_px - 0.5)
        & (corners[:, 1] >= -0.5)
        & (corners[:, 1] <= g.height_px - 0.5)
    ):
        return np.ones((size_px, size_px), dtype=bool)
    return store.crop_valid(x_m, y_m, yaw_rad, size_m, resolution_m=resolution_m)


class LocalizationDataset(Dataset[dict[str, Any]]):
    """A torch ``Dataset`` over a prepared sample set; items follow :mod:`uvilar.batch`.

    Args:
        set_dir: a sample set written by ``uvilar datasets prepare`` / ``write_sample_set``.
        split: a split name (``"mini_train"``, ``"test"`` …), a list of them, or None (all).
        image_size: (H, W) of the images handed to the model; images are resized to it
            (aspect ratio not kept; ``intrinsics`` are adjusted for each axis).
        map_resolution_m: metres per crop pixel (default: the store's resolution); the
            crop side is the set's ``crop_size_m`` (120 m ``fine``, 128 m ``reloc``).
        train_augment: photometric jitter of the images (geometry untouched).
        augment_strength: relative range of brightness / contrast / saturation jitter.
        seed: seeds the augmentation (together with the epoch and frame id).
        store_cache_mb: decoded-chunk cache of each opened tile store (per worker).
        stores, data_root: override the store paths / image root recorded in the set.
        max_cameras: keep at most this many cameras per frame (in recorded order).

    Items: ``images`` float32[N, 3, H, W], ``intrinsics`` float32[N, 3, 3],
    ``cam_to_vehicle`` float32[N, 4, 4], ``camera_valid`` bool[N], ``map``
    float32[C, S, S] in [0, 1], ``map_valid`` bool[S, S], ``map_resolution_m``,
    ``search_radius_m``, ``search_yaw_rad`` float32 scalars, ``gt_pose_in_crop``
    float32[3], ``prior_pose`` / ``gt_pose`` float64[3] (the gt ones NaN without ground
    truth), ``has_gt`` bool scalar, ``frame_id`` str.
    """

    def __init__(
        self,
        set_dir: str | Path,
        split: str | Sequence[str] | None = None,
        *,
        image_size: tuple[int, int] = (256, 448),
        map_resolution_m: float | None = None,
        train_augment: bool = False,
        augment_strength: float = 0.3,
        seed: int = 0,
        store_cache_mb: float = 256.0,
        stores: Mapping[str, str | Path] | None = None,
        data_root: str | Path | None = None,
        max_cameras: int | None = None,
    ) -> None:
        if len(image_size) != 2 or min(image_size) <= 0:
            raise UvilarError(f"image_size must be (H, W) with positive sides, got {image_size}")
        if map_resolution_m is not None and not map_resolution_m > 0:
            raise UvilarError(f"map_resolution_m must be > 0, got {map_resolution_m}")
        if not 0 <= augment_strength < 1:
            raise UvilarError(f"augment_strength must be in [0, 1), got {augment_strength}")
        self.sample_set: SampleSet = read_sample_set(set_dir, stores=stores, data_root=data_root)
        self.samples: list[Sample] = self.sample_set.select(split)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.map_resolution_m = map_resolution_m
        self.train_augment = train_augment
        self.augment_strength = float(augment_strength)
        self.seed = int(seed)
        self.epoch = 0
        self.store_cache_mb = store_cache_mb
        self.max_cameras = max_cameras
        from uvilar.maps.store import is_url, read_metadata

        for key, path in self.sample_set.stores.items():
            if is_url(path):
                try:
                    read_metadata(path)
                except UvilarError as e:
                    raise UvilarError(
                        f"store {key!r} of sample set {set_dir} cannot be opened at {path} ({e}); "
                        "pass stores={key: url_or_path} (or --store KEY=PATH) with its location"
                    ) from None
            elif not (Path(path) / "zarr.json").is_file():
                raise UvilarError(
                    f"store {key!r} of sample set {set_dir} is missing at {path}; "
                    "pass stores={key: path} (or --store KEY=PATH) with its new location"
                )
        self._stores: dict[str, TileStore] = {}
        self._class_names: list[str] | None = None
        self._fresh: FreshPriors | None = None

    @property
    def class_names(self) -> list[str]:
        """The map channels' class names, in channel order, read from the stores the set uses
        (after any ``stores=`` override). Stores whose classes differ cannot feed one model."""
        if self._class_names is None:
            from uvilar.maps.store import read_metadata

            used = sorted({s.store for s in self.samples}) or sorted(self.sample_set.stores)
            names: dict[str, list[str]] = {k: list(read_metadata(self.sample_set.stores[k]).class_names) for k in used}
            distinct = {tuple(v) for v in names.values()}
            if len(distinct) > 1:
                detail = "; ".join(f"{k}: {', '.join(v)}" for k, v in names.items())
                raise UvilarError(
                    f"the stores of {self.sample_set.path} have different classes ({detail}); "
                    "build them with one taxonomy (--taxonomy) so that one model can read them"
                )
            self._class_names = next(iter(names.values()), [])
        return list(self._class_names)

    @property
    def num_without_gt(self) -> int:
        """How many of the selected samples have no ground-truth pose."""
        return sum(not s.frame.has_gt for s in self.samples)

    @property
    def has_ground_truth(self) -> bool:
        """True when every selected sample has a ground-truth pose (training and validation need it)."""
        return self.num_without_gt == 0

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draws (and fresh priors) deterministically for a new epoch."""
        self.epoch = int(epoch)

    @property
    def fresh_priors(self) -> bool:
        """True when items draw their priors afresh per epoch (:meth:`set_fresh_priors`)."""
        return self._fresh is not None

    def set_fresh_priors(self, enabled: bool, seed: int = 0) -> str:
        """Draw every item's prior afresh per epoch (``enabled``) or keep the stored ones; returns a
        line saying which is in effect and why (for a log, once per run).

        The prior of item ``index`` in epoch ``e`` (:meth:`set_epoch`) comes from the set's recorded
        noise model with its parameters and bounds, seeded by ``(seed, e, index)``
        (:class:`uvilar.datasets.noise.FreshPriors`). A set without a noise model to redraw from
        (``recorded`` GNSS fixes, ``fixed`` split-file priors, none) keeps its stored priors, and the
        line says so."""
        where = self.sample_set.path
        if not enabled:
            self._fresh = None
            return f"training on the stored priors of {where} (data.fresh_priors: false)"
        model, why = recorded_noise_model(
            self.sample_set.manifest.get("noise"), self.sample_set.search_radius_m, self.sample_set.search_yaw_deg
        )
        if model is None:
            self._fresh = None
            return f"training keeps the stored priors of {where}: {why}"
        self._fresh = FreshPriors(model, [s.frame for s in self.samples], seed)
        return f"training draws fresh priors for {where} each epoch: {why}, seed {seed}"

    def store(self, key: str) -> TileStore:
        """The opened store ``key`` (opened lazily, once per process)."""
        if key not in self._stores:
            self._stores[key] = TileStore(self.sample_set.stores[key], cache_mb=self.store_cache_mb)
        return self._stores[key]

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_stores"] = {}  # each worker opens its own handles
        return state

    def map_crop(self, sample: Sample) -> tuple[NDArray[np.float32], NDArray[np.bool_], float]:
        """(map float32[C, S, S] in [0, 1], map_valid bool[S, S], resolution_m) around the prior."""
        store = self.store(sample.store)
        res = store.resolution_m if self.map_resolution_m is None else float(self.map_resolution_m)
        x, y, yaw = (float(v) for v in sample.prior_pose)
        size = self.sample_set.crop_size_m
        crop = store.crop(x, y, yaw, size, resolution_m=res)
        return crop.astype(np.float32) * np.float32(1.0 / 255.0), crop_valid(store, x, y, yaw, size, res), res

    def __getitem__(self, index: int) -> dict[str, Any]:
        if self._fresh is not None:
            return self.item(index, prior_pose=self.prior_at(index))
        return self.item(index)

    def prior_at(self, index: int, epoch: int | None = None) -> NDArray[np.float64]:
        """The prior item ``index`` is cropped around in ``epoch`` (default: the current one): a fresh
        draw (:meth:`set_fresh_priors`) or the stored prior."""
        i = int(index) + len(self) if int(index) < 0 else int(index)
        if self._fresh is None:
            return np.array(self.samples[i].prior_pose, dtype=np.float64)
        return self._fresh.prior(self.epoch if epoch is None else int(epoch), i)

    def item(self, index: int, prior_pose: Any = None) -> dict[str, Any]:
        """Item ``index``; ``prior_pose`` (x_m, y_m, yaw_rad) replaces the recorded prior — the crop is
        cut around it, ``gt_pose_in_crop`` is relative to it and the search region is the set's
        (closed-loop tracking: the prior of a frame is the filter's prediction)."""
        sample = self.samples[index]
        if prior_pose is not None:
            pose = np.asarray(prior_pose, dtype=np.float64).reshape(-1)
            if pose.shape != (3,) or not np.all(np.isfinite(pose)):
                raise UvilarError(f"prior_pose must be a finite (x_m, y_m, yaw_rad), got {pose.tolist()}")
            # a recorded σ describes the recorded prior, not this one: the set's search region
            sample = replace(sample, prior_pose=pose, prior_sigma=None)
        frame = sample.frame
        cams = frame.cameras if self.max_cameras is None else frame.cameras[: self.max_cameras]
        h, w = self.image_size
        rng = (
            np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, stable_hash(frame.frame_id)]))
            if self.train_augment
            else None
        )
        mean = np.asarray(IMAGENET_MEAN, dtype=np.float32)
        std = np.asarray(IMAGENET_STD, dtype=np.float32)
        scale, offset = np.float32(1.0 / 255.0) / std, -mean / std
        images = np.empty((len(cams), 3, h, w), dtype=np.float32)
        intrinsics = []
        for i, cam in enumerate(cams):
            rec_w, rec_h = cam.width_px, cam.height_px
            path = self.sample_set.image_path(cam)
            img = load_image(path, (h, w), (rec_w, rec_h))
            if rec_w <= 0 or rec_h <= 0:  # size not recorded: the file's own size
                probe = read_image(path, cv2.IMREAD_UNCHANGED)
                if probe is None:
                    raise UvilarError(f"cannot read image {path}; check that the dataset is in place")
                rec_h, rec_w = probe.shape[:2]
            if rng is not None:
                x = photometric_jitter(img.astype(np.float32) * np.float32(1.0 / 255.0), rng, self.augment_strength)
                np.subtract(x.transpose(2, 0, 1), mean[:, None, None], out=images[i])
                images[i] /= std[:, None, None]
            else:  # (img/255 − mean)/std in two passes, written straight into the output
                np.multiply(img.transpose(2, 0, 1), scale[:, None, None], out=images[i], casting="unsafe")
                images[i] += offset[:, None, None]
            intrinsics.append(resize_intrinsics(cam.intrinsics, w / rec_w, h / rec_h))
        map_crop, map_valid, res = self.map_crop(sample)
        has_gt = frame.has_gt
        gt = frame.pose if has_gt else np.full(3, np.nan)
        gt_in_crop = relative(sample.prior_pose, gt) if has_gt else np.full(3, np.nan)
        radius_m, yaw_deg = search_region(
            sample.prior_sigma, self.sample_set.search_radius_m, self.sample_set.search_yaw_deg
        )
        return {
            "images": torch.from_numpy(images),
            "intrinsics": torch.from_numpy(np.stack(intrinsics).astype(np.float32)),
            "cam_to_vehicle": torch.from_numpy(np.stack([c.cam_to_vehicle for c in cams]).astype(np.float32)),
            "camera_valid": torch.ones(len(cams), dtype=torch.bool),
            "map": torch.from_numpy(map_crop),
            "map_valid": torch.from_numpy(map_valid),
            "map_resolution_m": torch.tensor(res, dtype=torch.float32),
            "gt_pose_in_crop": torch.from_numpy(gt_in_crop.astype(np.float32)),
            "prior_pose": torch.from_numpy(sample.prior_pose.astype(np.float64)),
            "gt_pose": torch.from_numpy(gt.astype(np.float64)),
            "has_gt": torch.tensor(has_gt, dtype=torch.bool),
            "search_radius_m": torch.tensor(radius_m, dtype=torch.float32),
            "search_yaw_rad": torch.tensor(np.deg2rad(yaw_deg), dtype=torch.float32),
            "frame_id": frame.frame_id,
        }


def require_ground_truth(dataset: Any, what: str = "training") -> None:
    """Raise a UvilarError when ``dataset`` (a :class:`LocalizationDataset`; other datasets pass)
    has samples without ground truth, which ``what`` (training, validation) cannot use."""
    missing = int(getattr(dataset, "num_without_gt", 0))
    if missing:
        where = getattr(getattr(dataset, "sample_set", None), "path", "the data")
        raise UvilarError(
            f"{what} needs ground truth, but {missing} of {len(dataset)} samples of {where} have "
            "none (a GNSS log without ground truth); train on a set prepared with ground-truth "
            "poses, and use `uvilar infer` on this one"
        )


_PADDED = {"images": 0.0, "intrinsics": 0.0, "cam_to_vehicle": 0.0, "camera_valid": False}


def collate(items: Sequence[Mapping[str, Any]]) -> Batch:
    """Items → a :mod:`uvilar.batch` batch; camera views padded to the largest N.

    Padded views have zero images, identity ``intrinsics`` / ``cam_to_vehicle`` (so that
    inverses stay finite) and ``camera_valid = False``. ``has_gt`` [B] is True for items
    without the key (datasets that always have ground truth).
    """
    if not items:
        raise ValueError("collate needs at least one item")
    n_max = max(int(it["images"].shape[0]) for it in items)
    batch: Batch = {}
    for key, pad_value in _PADDED.items():
        rows = []
        for it in items:
            t = it[key]
            n = t.shape[0]
            if n < n_max:
                pad = torch.full((n_max - n, *t.shape[1:]), pad_value, dtype=t.dtype)
                if key in ("intrinsics", "cam_to_vehicle"):
                    pad[:] = torch.eye(t.shape[-1], dtype=t.dtype)
                t = torch.cat([t, pad])
            rows.append(t)
        batch[key] = torch.stack(rows)
    for key in (
        "map",
        "map_valid",
        "map_resolution_m",
        "gt_pose_in_crop",
        "prior_pose",
        "gt_pose",
        "search_radius_m",
        "search_yaw_rad",
    ):
        shapes = {tuple(it[key].shape) for it in items}
        if len(shapes) > 1:
            raise UvilarError(
                f"cannot batch {key!r} of shapes {sorted(shapes)}: items come from sets with "
                "different crop sizes or map resolutions; pass map_resolution_m= to the dataset"
            )
        batch[key] = torch.stack([it[key] for it in items])
    batch["has_gt"] = torch.stack([torch.as_tensor(it.get("has_gt", True), dtype=torch.bool) for it in items])
    batch["frame_id"] = [str(it["frame_id"]) for it in items]
    return batch
