"""KITTI raw drives → :class:`Frame` in a tile store's CRS.

Layout read (the KITTI raw "sync" download)::

    ROOT/<date>/calib_cam_to_cam.txt, calib_imu_to_velo.txt, calib_velo_to_cam.txt
    ROOT/<date>/<date>_drive_XXXX_sync/image_02/data/0000000000.png
    ROOT/<date>/<date>_drive_XXXX_sync/oxts/data/0000000000.txt, oxts/timestamps.txt

The vehicle frame is the OXTS/IMU frame (x forward, y left, z up). Its pose comes from
the packet's lat/lon/alt and roll/pitch/yaw (yaw: 0 = east, counter-clockwise; rotation
``Rz(yaw)·Ry(pitch)·Rx(roll)`` as in the devkit's ``convertOxtsToPose``), projected
with pyproj into the store's CRS — the heading is carried across the projection (see
:mod:`uvilar.datasets.crs`) rather than assuming grid north = true north. Camera 2
(left colour, rectified) hangs off the IMU through the calibration chain
imu→velo→cam0→rect0→cam2, with intrinsics ``P_rect_02[:, :3]``.

Split files as used by OrienterNet and Shi et al. (``<date>/<drive>/<frame>.png sx sy
theta``, values in [−1, 1]) select frames and fix their priors:
``prior = gt ⊕ (R(yaw_cam2)·(sx, sy)·max_shift_m, theta·max_yaw_deg)`` — the
translation is rotated by camera 2's heading exactly as OrienterNet's loader does.
:func:`split_file_priors` gives these priors the search region they span, and
:func:`split_file_crop_size_m` the map crop that holds it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from uvilar.datasets.checks import check_number
from uvilar.datasets.crs import lonlat_heading_to_crs
from uvilar.datasets.frames import AdapterFrames, Camera, Frame, Skipped, rotation_rpy
from uvilar.datasets.odometry import SPEED_KEY, YAW_RATE_KEY
from uvilar.datasets.prepare import FixedPriors
from uvilar.errors import UvilarError
from uvilar.geometry import rigid, wrap_angle
from uvilar.io import read_input_text

CAMERA_INDEX = 2
SPLIT_CROP_MARGIN_M = 8.0  # map around a split file's search region in each crop


def read_calibration_file(path: Path) -> dict[str, NDArray[np.float64]]:
    """``key: numbers…`` lines → arrays (non-numeric values such as calib_time are dropped)."""
    if not path.is_file():
        raise UvilarError(f"missing KITTI calibration file {path}; download the drive's calibration zip")
    out: dict[str, NDArray[np.float64]] = {}
    for line in read_input_text(path, "text", "KITTI calibration file").splitlines():
        key, sep, rest = line.partition(":")
        if not sep:
            continue
        try:
            out[key.strip()] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            continue
    return out


@dataclass(frozen=True)
class KittiCalibration:
    """Camera 2 of one recording date: intrinsics, image size and ``cam2_from_imu`` (4×4)."""

    intrinsics: NDArray[np.float64]
    width_px: int
    height_px: int
    cam2_from_imu: NDArray[np.float64]

    @classmethod
    def load(cls, date_dir: Path) -> KittiCalibration:
        cam = read_calibration_file(date_dir / "calib_cam_to_cam.txt")
        imu_velo = read_calibration_file(date_dir / "calib_imu_to_velo.txt")
        velo_cam = read_calibration_file(date_dir / "calib_velo_to_cam.txt")
        p = cam[f"P_rect_{CAMERA_INDEX:02}"].reshape(3, 4)
        k = p[:, :3]
        size = cam[f"S_rect_{CAMERA_INDEX:02}"]
        # P_rect_02 = K·[I | t]: the offset of rectified camera 2 from rectified camera 0
        rect2_from_rect0 = rigid(np.eye(3), np.linalg.solve(k, p[:, 3]))
        rect0_from_cam0 = rigid(cam["R_rect_00"], np.zeros(3))
        cam0_from_velo = rigid(velo_cam["R"], velo_cam["T"])
        velo_from_imu = rigid(imu_velo["R"], imu_velo["T"])
        chain = rect2_from_rect0 @ rect0_from_cam0 @ cam0_from_velo @ velo_from_imu
        return cls(k.copy(), int(size[0]), int(size[1]), chain)


def read_oxts(path: Path) -> NDArray[np.float64] | None:
    """One OXTS packet (30 numbers) or None when the file is malformed."""
    try:
        values = np.array([float(v) for v in read_input_text(path, "text", "OXTS packet").split()], dtype=np.float64)
    except (ValueError, UvilarError):  # malformed, or not a regular file of a text's size
        return None
    return values if values.shape == (30,) else None


def read_timestamps(path: Path) -> list[float]:
    """``YYYY-MM-DD HH:MM:SS.fffffffff`` lines → seconds since the epoch (UTC, ns kept to µs)."""
    from datetime import UTC, datetime

    out = []
    for line in read_input_text(path, "text", "KITTI timestamps file").splitlines():
        line = line.strip()
        if not line:
            continue
        day, frac = line.split(".") if "." in line else (line, "0")
        t = datetime.strptime(day, "%Y-%m-%d %H:%M:%S").replace(tzinfo=UTC).timestamp()
        out.append(t + float(f"0.{frac}"))
    return out


def parse_split_file(path: Path) -> list[tuple[str, str, int, NDArray[np.float64] | None]]:
    """Split-file lines → (date, drive, frame index, shifts [sx, sy, theta] or None)."""
    if not path.is_file():
        raise UvilarError(f"KITTI split file {path} does not exist")
    entries = []
    for n, line in enumerate(read_input_text(path, "text", "KITTI split file").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        name = parts[0].split("/")
        try:
            if len(name) < 3 or len(parts) not in (1, 4):
                raise ValueError
            shift = np.array([float(v) for v in parts[1:]], dtype=np.float64) if len(parts) == 4 else None
            index = int(Path(name[-1]).stem)
        except ValueError:
            raise UvilarError(
                f"{path}:{n}: expected '<date>/<drive>/<frame>.png [sx sy theta]' (numbers), got "
                f"{line!r}; fix that line of the split file"
            ) from None
        if shift is not None and not np.all(np.isfinite(shift)):
            raise UvilarError(f"{path}:{n}: shifts must be finite numbers in [-1, 1], got {line!r}; fix that line")
        entries.append((name[0], name[1], index, shift))
    return entries


def kitti_frames(
    root: str | Path,
    crs: str,
    *,
    drives: Sequence[str] | None = None,
    split_file: str | Path | None = None,
    max_shift_m: float = 20.0,
    max_yaw_deg: float = 10.0,
    step: int = 1,
) -> AdapterFrames:
    """Frames of KITTI raw drives → frames, skipped frames and (with a split file) fixed priors.

    ``drives``: drive folder names (``2011_09_26_drive_0001_sync``; default all found);
    ``split_file``: an OrienterNet/Shi et al. split (overrides ``drives``); its shifts
    become the fixed priors, ``AdapterFrames.priors`` (``max_shift_m`` = OrienterNet's ``max_init_error`` 20 m,
    ``max_yaw_deg`` = Shi et al.'s 10° rotation range). ``step``: keep every n-th frame.
    """
    check_number("--step", step, minimum=1, inclusive=True)
    check_number("--max-shift-m", max_shift_m)
    check_number("--max-yaw-deg", max_yaw_deg, inclusive=True)
    base = Path(os.path.abspath(root))  # image paths are absolute, then written relative to the set's data root
    if not base.is_dir():
        raise UvilarError(f"KITTI root {base} does not exist; pass the folder holding the <date>/ folders")
    wanted: dict[tuple[str, str], list[tuple[int, NDArray[np.float64] | None]]] = {}
    if split_file is not None:
        for date, drive, index, shift in parse_split_file(Path(split_file)):
            wanted.setdefault((date, drive), []).append((index, shift))
    else:
        found = sorted(p for p in base.glob("*/*_drive_*_sync") if p.is_dir())
        names = {p.name for p in found}
        if drives:
            bad = sorted(set(drives) - names)
            if bad:
                raise UvilarError(f"KITTI drive(s) {bad} not found under {base}; found {sorted(names)}")
        for p in found:
            if drives and p.name not in drives:
                continue
            indices = sorted(int(q.stem) for q in (p / "oxts" / "data").glob("*.txt"))
            wanted[(p.parent.name, p.name)] = [(i, None) for i in indices[::step]]
        if not wanted:
            raise UvilarError(f"no KITTI drives (<date>/<date>_drive_XXXX_sync) under {base}")
    frames: list[Frame] = []
    skipped: list[Skipped] = []
    priors: dict[str, NDArray[np.float64]] = {}
    calibs: dict[str, KittiCalibration] = {}
    for (date, drive), items in sorted(wanted.items()):
        if date not in calibs:
            calibs[date] = KittiCalibration.load(base / date)
        calib = calibs[date]
        drive_dir = base / date / drive
        ts_path = drive_dir / "oxts" / "timestamps.txt"
        times = read_timestamps(ts_path) if ts_path.is_file() else []
        packets = []
        for index, shift in items:
            fid = f"kitti/{drive}/{index:010d}"
            image = drive_dir / f"image_{CAMERA_INDEX:02}" / "data" / f"{index:010d}.png"
            oxts_path = drive_dir / "oxts" / "data" / f"{index:010d}.txt"
            if not oxts_path.is_file():
                skipped.append(Skipped(fid, "missing_oxts", f"{oxts_path} does not exist"))
                continue
            if not image.is_file():
                skipped.append(Skipped(fid, "missing_image", f"{image} does not exist"))
                continue
            pkt = read_oxts(oxts_path)
            if pkt is None or not np.all(np.isfinite(pkt[:6])) or abs(pkt[0]) > 90 or abs(pkt[1]) > 180:
                skipped.append(Skipped(fid, "invalid_pose", f"{oxts_path} is not a valid OXTS packet"))
                continue
            packets.append((fid, index, shift, image, pkt))
        if not packets:
            continue
        arr = np.array([p[4] for p in packets])
        x, y, yaw = lonlat_heading_to_crs(arr[:, 1], arr[:, 0], arr[:, 5], crs)
        for k, (fid, index, shift, image, pkt) in enumerate(packets):
            world_from_imu = rigid(rotation_rpy(pkt[3], pkt[4], yaw[k]), (x[k], y[k], pkt[2]))
            cam = Camera(
                f"image_{CAMERA_INDEX:02}",
                str(image),
                calib.intrinsics,
                np.linalg.inv(calib.cam2_from_imu),
                calib.width_px,
                calib.height_px,
                times[index] if index < len(times) else None,
            )
            t = times[index] if index < len(times) else float(index) * 0.1
            frame = Frame(
                fid,
                "kitti",
                (cam,),
                world_from_imu,
                t,
                drive,
                date,
                {
                    "date": date,
                    "drive": drive,
                    "index": index,
                    "lat_deg": pkt[0],
                    "lon_deg": pkt[1],
                    # OXTS forward velocity vf (m/s) and yaw rate wu (rad/s, about the vehicle's up axis)
                    SPEED_KEY: float(pkt[8]),
                    YAW_RATE_KEY: float(pkt[22]),
                },
            )
            frames.append(frame)
            if shift is not None:
                priors[fid] = split_prior(frame, shift, max_shift_m, max_yaw_deg)
    return AdapterFrames(frames, skipped, priors=priors if split_file is not None else None)


def split_prior(
    frame: Frame, shift: NDArray[np.float64], max_shift_m: float, max_yaw_deg: float
) -> NDArray[np.float64]:
    """The fixed prior of a split-file line (see the module docstring)."""
    world_from_cam = frame.vehicle_to_world @ frame.cameras[0].cam_to_vehicle
    # the heading of camera 2's optical axis (OpenCV z) in the world
    cam_fwd = world_from_cam[:3, :3] @ np.array([0.0, 0.0, 1.0])
    cam_yaw = float(np.arctan2(cam_fwd[1], cam_fwd[0]))
    c, s = np.cos(cam_yaw), np.sin(cam_yaw)
    gt = frame.pose
    dx, dy = max_shift_m * (c * shift[0] - s * shift[1]), max_shift_m * (s * shift[0] + c * shift[1])
    return np.array([gt[0] + dx, gt[1] + dy, float(wrap_angle(gt[2] + np.deg2rad(max_yaw_deg) * shift[2]))])


def split_file_priors(
    priors: dict[str, NDArray[np.float64]], split_file: str | Path, max_shift_m: float, max_yaw_deg: float
) -> FixedPriors:
    """The priors of a split file (from :func:`kitti_frames`) with the search region they span: a
    shift of up to ``max_shift_m`` along each axis (a radius of √2·``max_shift_m``) and
    ±``max_yaw_deg``; the split file and the scales are recorded as the noise parameters."""
    return FixedPriors(
        priors,
        search_radius_m=max_shift_m * 2**0.5,
        search_yaw_deg=max_yaw_deg,
        params={"split_file": str(split_file), "max_shift_m": max_shift_m, "max_yaw_deg": max_yaw_deg},
    )


def split_file_crop_size_m(fixed: FixedPriors) -> float:
    """The map crop side (m) of a split-file set: the search region plus a margin each side."""
    return 2 * fixed.search_radius_m + SPLIT_CROP_MARGIN_M
