"""Camera rigs of the simulator, from real calibration.

* ``kitti``: camera 2 of KITTI raw (left colour, rectified), intrinsics ``P_rect_02`` and
  the real imu→velo→cam0→rect0→cam2 chain of ``2011_09_26`` (:class:`KittiCalibration`);
  the simulator's vehicle frame sits on the ground under the IMU, which KITTI mounts
  0.93 m above the road.
* ``nuscenes``: the six cameras of the nuScenes keyframe in ``nuscenes/demo_sample.json``
  (real intrinsics and ``cam2ego``; the nuScenes ego frame is already on the ground).

The numbers (full-resolution intrinsics, camera→vehicle extrinsics and image size per
camera) ship with the package in ``uvilar/sim/calibration/<rig>.json``, so the simulator
needs no data folder; ``calib_root`` (``--calib-root DIR``) reads them from the original
files instead. ``scripts/regenerate_calibration.py DATA`` regenerates the packaged files from
``DATA/kitti/2011_09_26/`` and ``DATA/nuscenes/demo_sample.json``.

Images are rendered at ``image_scale`` of the real sensor size (the intrinsics are scaled
with the loader's own :func:`~uvilar.datasets.loader.resize_intrinsics`), since rendering
cost grows with the pixel count and the model sees 128×256 anyway.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from uvilar.datasets.kitti import KittiCalibration
from uvilar.datasets.loader import resize_intrinsics
from uvilar.errors import UvilarError
from uvilar.geometry import rigid
from uvilar.io import write_text_atomic

RIGS = ("kitti", "nuscenes")
KITTI_IMU_HEIGHT_M = 0.93  # KITTI setup page: the OXTS unit is 0.93 m above the ground
DEFAULT_IMAGE_SCALE = {"kitti": 0.3, "nuscenes": 0.16}
NUSCENES_ORDER = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_BACK")
SOURCES = {
    "kitti": (
        "kitti/2011_09_26/calib_{cam_to_cam,imu_to_velo,velo_to_cam}.txt (KITTI raw)",
        "KITTI, CC BY-NC-SA 3.0 (Geiger et al., Vision meets Robotics: The KITTI Dataset, IJRR 2013)",
    ),
    "nuscenes": (
        "nuscenes/demo_sample.json (sample ca9a282c9e77460f8360f564131a8af5 of scene-0061, v1.0-mini)",
        "nuScenes, CC BY-NC-SA 4.0 and the nuScenes terms of use",
    ),
}


@dataclass(frozen=True, eq=False)
class CameraSpec:
    """One simulated camera: ``intrinsics`` float64[3, 3] px (pixel centres at integer
    indices, the loader's convention), ``cam_to_vehicle`` float64[4, 4] m (OpenCV camera)."""

    name: str
    intrinsics: NDArray[np.float64]
    cam_to_vehicle: NDArray[np.float64]
    width_px: int
    height_px: int


def _scaled(cam: CameraSpec, scale: float) -> CameraSpec:
    w, h = max(8, round(cam.width_px * scale)), max(8, round(cam.height_px * scale))
    return CameraSpec(
        cam.name, resize_intrinsics(cam.intrinsics, w / cam.width_px, h / cam.height_px), cam.cam_to_vehicle, w, h
    )


def kitti_cameras(data_root: Path) -> tuple[CameraSpec, ...]:
    """The KITTI front camera at full resolution from ``DATA/kitti/2011_09_26/calib_*.txt``."""
    date_dir = data_root / "kitti" / "2011_09_26"
    if not date_dir.is_dir():
        raise UvilarError(
            f"KITTI calibration {date_dir} not found; pass --calib-root DIR holding "
            "kitti/2011_09_26/calib_*.txt, or leave --calib-root out to use the packaged rig"
        )
    calib = KittiCalibration.load(date_dir)
    imu_to_vehicle = rigid(np.eye(3), (0.0, 0.0, KITTI_IMU_HEIGHT_M))
    cam_to_vehicle = imu_to_vehicle @ np.linalg.inv(calib.cam2_from_imu)
    return (CameraSpec("image_02", calib.intrinsics, cam_to_vehicle, calib.width_px, calib.height_px),)


def nuscenes_cameras(data_root: Path) -> tuple[CameraSpec, ...]:
    """The six nuScenes cameras at full resolution from ``DATA/nuscenes/demo_sample.json``."""
    path = data_root / "nuscenes" / "demo_sample.json"
    if not path.is_file():
        raise UvilarError(
            f"nuScenes calibration {path} not found; pass --calib-root DIR holding "
            "nuscenes/demo_sample.json, or leave --calib-root out to use the packaged rig"
        )
    cams = json.loads(path.read_text())["cameras"]
    return tuple(
        CameraSpec(
            n,
            np.asarray(cams[n]["intrinsics"], np.float64),
            np.asarray(cams[n]["cam2ego"], np.float64),
            int(cams[n]["width"]),
            int(cams[n]["height"]),
        )
        for n in NUSCENES_ORDER
    )


def _check_name(name: str) -> None:
    if name not in RIGS:
        raise UvilarError(f"unknown rig {name!r}; choose one of {', '.join(RIGS)}")


def read_cameras(name: str, data_root: str | Path) -> tuple[CameraSpec, ...]:
    """Rig ``name`` at full resolution, read from the original calibration files under ``data_root``."""
    _check_name(name)
    return kitti_cameras(Path(data_root)) if name == "kitti" else nuscenes_cameras(Path(data_root))


def packaged_cameras(name: str) -> tuple[CameraSpec, ...]:
    """Rig ``name`` at full resolution, from the package's ``calibration/<name>.json``."""
    _check_name(name)
    record = json.loads(resources.files("uvilar.sim").joinpath("calibration", f"{name}.json").read_text())
    return tuple(
        CameraSpec(
            c["name"],
            np.asarray(c["intrinsics"], np.float64),
            np.asarray(c["cam_to_vehicle"], np.float64),
            int(c["width_px"]),
            int(c["height_px"]),
        )
        for c in record["cameras"]
    )


def calibration_record(name: str, data_root: str | Path) -> dict[str, Any]:
    """The packaged JSON of rig ``name``, made from the original files under ``data_root``."""
    source, licence = SOURCES[name]
    frame = (
        "vehicle frame on the ground under the IMU (x forward, y left, z up; IMU 0.93 m above the road)"
        if name == "kitti"
        else "nuScenes ego frame (x forward, y left, z up, on the ground)"
    )
    return {
        "rig": name,
        "source": source,
        "licence": licence,
        "made_by": f"scripts/regenerate_calibration.py DATA (uvilar.sim.rigs.calibration_record({name!r}, DATA))",
        "conventions": "intrinsics: 3x3 px at full resolution, pixel centres at integer indices; "
        f"cam_to_vehicle: 4x4 m, OpenCV camera (x right, y down, z forward) to the {frame}",
        "cameras": [
            {
                "name": c.name,
                "width_px": c.width_px,
                "height_px": c.height_px,
                "intrinsics": c.intrinsics.tolist(),
                "cam_to_vehicle": c.cam_to_vehicle.tolist(),
            }
            for c in read_cameras(name, data_root)
        ],
    }


def get_rig(name: str, data_root: str | Path | None = None, image_scale: float | None = None) -> tuple[CameraSpec, ...]:
    """Cameras of rig ``name`` (``kitti`` or ``nuscenes``) at ``image_scale`` of the sensor size:
    the packaged calibration, or (``data_root``) the original files under that folder."""
    _check_name(name)
    scale = DEFAULT_IMAGE_SCALE[name] if image_scale is None else float(image_scale)
    if not 0 < scale <= 1:
        raise UvilarError(f"--image-scale must be in (0, 1], got {scale}")
    cams = packaged_cameras(name) if data_root is None else read_cameras(name, data_root)
    return tuple(_scaled(c, scale) for c in cams)


def write_packaged_calibration(data_root: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Rewrite the packaged calibration (``uvilar/sim/calibration/<rig>.json``, or ``out_dir``) from
    the original files under ``data_root`` (the folder with ``kitti/`` and ``nuscenes/``); returns
    the files written. A maintainer's step: ``scripts/regenerate_calibration.py DATA``."""
    out = Path(__file__).with_name("calibration") if out_dir is None else Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name in RIGS:
        text = json.dumps(calibration_record(name, data_root), indent=1)
        # one matrix row per line: [[a, b, c], …] rather than a number per line
        text = re.sub(
            r"\[\s+([-+0-9.e,\s]+?)\s+\]",
            lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(",")) + "]",
            text,
        )
        written.append(write_text_atomic(out / f"{name}.json", text + "\n"))
    return written
