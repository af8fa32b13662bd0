"""Camera rigs of the simulator, built from real calibration files.

* ``kitti``: camera 2 of KITTI raw (left colour, rectified), intrinsics ``P_rect_02`` and
  the real imu→velo→cam0→rect0→cam2 chain of ``2011_09_26`` (:class:`KittiCalibration`);
  the simulator's vehicle frame sits on the ground under the IMU, which KITTI mounts
  0.93 m above the road.
* ``nuscenes``: the six cameras of the nuScenes keyframe in ``nuscenes/demo_sample.json``
  (real intrinsics and ``cam2ego``; the nuScenes ego frame is already on the ground).

Images are rendered at ``image_scale`` of the real sensor size (the intrinsics are scaled
with the loader's own :func:`~uvilar.datasets.loader.resize_intrinsics`), since rendering
cost grows with the pixel count and the model sees 128×256 anyway.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from uvilar.datasets.kitti import KittiCalibration
from uvilar.datasets.loader import resize_intrinsics
from uvilar.errors import UvilarError

RIGS = ("kitti", "nuscenes")
KITTI_IMU_HEIGHT_M = 0.93  # KITTI setup page: the OXTS unit is 0.93 m above the ground
DEFAULT_IMAGE_SCALE = {"kitti": 0.3, "nuscenes": 0.16}


@dataclass(frozen=True, eq=False)
class CameraSpec:
    """One simulated camera: ``intrinsics`` float64[3, 3] px (pixel centres at integer
    indices, the loader's convention), ``cam_to_vehicle`` float64[4, 4] m (OpenCV camera)."""

    name: str
    intrinsics: NDArray[np.float64]
    cam_to_vehicle: NDArray[np.float64]
    width_px: int
    height_px: int


def _scaled(name: str, k: NDArray[np.float64], cam_to_vehicle: NDArray[np.float64], width_px: int,
            height_px: int, scale: float) -> CameraSpec:
    w, h = max(8, round(width_px * scale)), max(8, round(height_px * scale))
    return CameraSpec(name, resize_intrinsics(k, w / width_px, h / height_px), cam_to_vehicle, w, h)


def kitti_rig(data_root: Path, image_scale: float) -> tuple[CameraSpec, ...]:
    """The KITTI front camera from ``DATA/kitti/2011_09_26/calib_*.txt``."""
    calib = KittiCalibration.load(data_root / "kitti" / "2011_09_26")
    imu_to_vehicle = np.eye(4)
    imu_to_vehicle[2, 3] = KITTI_IMU_HEIGHT_M
    cam_to_vehicle = imu_to_vehicle @ np.linalg.inv(calib.cam2_from_imu)
    return (_scaled("image_02", calib.intrinsics, cam_to_vehicle, calib.width_px, calib.height_px, image_scale),)


def nuscenes_rig(data_root: Path, image_scale: float) -> tuple[CameraSpec, ...]:
    """The six nuScenes cameras from ``DATA/nuscenes/demo_sample.json``."""
    path = data_root / "nuscenes" / "demo_sample.json"
    if not path.is_file():
        raise UvilarError(f"nuScenes calibration {path} not found; pass --calib-root DIR holding nuscenes/demo_sample.json")
    cams = json.loads(path.read_text())["cameras"]
    order = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_BACK")
    return tuple(_scaled(n, np.asarray(cams[n]["intrinsics"], np.float64), np.asarray(cams[n]["cam2ego"], np.float64),
                         int(cams[n]["width"]), int(cams[n]["height"]), image_scale) for n in order)


def get_rig(name: str, data_root: str | Path, image_scale: float | None = None) -> tuple[CameraSpec, ...]:
    """Cameras of rig ``name`` (``kitti`` or ``nuscenes``) at ``image_scale`` of the sensor size."""
    root = Path(data_root)
    scale = DEFAULT_IMAGE_SCALE.get(name, 0.25) if image_scale is None else float(image_scale)
    if not 0 < scale <= 1:
        raise UvilarError(f"--image-scale must be in (0, 1], got {scale}")
    if name == "kitti":
        if not (root / "kitti" / "2011_09_26").is_dir():
            raise UvilarError(f"KITTI calibration {root / 'kitti' / '2011_09_26'} not found; "
                              "pass --calib-root DIR holding kitti/2011_09_26/calib_*.txt")
        return kitti_rig(root, scale)
    if name == "nuscenes":
        return nuscenes_rig(root, scale)
    raise UvilarError(f"unknown rig {name!r}; choose one of {', '.join(RIGS)}")
