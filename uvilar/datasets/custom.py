"""Users' own data ("my own car"): a CSV or JSON table of images and poses → frames.

One row per camera image; rows with the same ``frame_id`` form one multi-camera frame.
Columns / keys (units in the names; * = required):

=================  ============================================================
image_path*        image file, absolute or relative to the table's folder
frame_id           stable id (default: the row number); rows sharing it are one frame
sequence           drive name for the correlated noise model (default ``custom``)
timestamp_s        seconds (default: the row number × 0.1)
camera             camera name (default ``cam0``)
location           store key (default ``default``)
fx, fy, cx, cy*    pinhole intrinsics in pixels of the image as stored
                   (or JSON ``intrinsics``: 3×3)
width_px,          image size; read from the image when absent
height_px
cam_x_m, cam_y_m,  camera mount in the vehicle frame (x forward, y left, z up);
cam_z_m            default 0
cam_roll_deg,      mount rotation of the camera relative to a level camera looking
cam_pitch_deg,     along +x (R = Rz(yaw)·Ry(pitch)·Rx(roll)); default 0; pitch > 0
cam_yaw_deg        looks down (or JSON ``cam_to_vehicle``: 4×4, OpenCV camera axes)
lat_deg, lon_deg   ground truth: WGS84 position (projected to the store CRS), or
x_m, y_m           a position already in the store CRS
alt_m / z_m        height (default 0)
yaw_deg            heading, counter-clockwise from east (the project convention), or
heading_deg        compass heading, clockwise from north
prior_lat_deg,     a recorded GNSS prior (optional): position as WGS84 or in the
prior_lon_deg /    store CRS, and heading, as for the ground truth
prior_x_m,
prior_y_m
prior_yaw_deg /
prior_heading_deg
prior_sigma_m      the prior's one-sigma position error per horizontal axis, metres
prior_sigma_deg    the prior's one-sigma heading error, degrees (both optional)
speed_mps,         optional odometry: forward speed (wheel) and yaw rate (gyro,
yaw_rate_rps       counter-clockwise); when every frame of a sequence has both, the
                   set's odometry integrates them (:mod:`uvilar.datasets.odometry`)
=================  ============================================================

Ground truth and priors. A table without ``prior_*`` columns needs the ground-truth pose
in every row, and priors are drawn from the noise model (``--noise``). A table with them
(your own drive with a GNSS log) is a *recorded-prior* table: every frame's prior is its
recorded one, exactly (no noise is drawn), and rows without one are skipped; the
ground-truth columns are then optional: a frame without any of them has no ground truth
(``Frame.has_gt`` False, written as ``vehicle_to_world: null``, see
:mod:`uvilar.datasets.samples`), and a set of such frames can be inferred on
(``uvilar infer``) but not trained or evaluated on. Frames with ground truth in such a table
are scored by ``uvilar evaluate``; the others are counted as skipped.

Search region of a recorded prior: 3σ of its recorded σ per DoF, at least 1 m / 1° and at
most the noise preset's bounds (``--noise fine``: ±2 m, ±2°; ``reloc``: ±30 m, ±30°; choose
the preset the checkpoint was trained for), which also set the crop size; without σ, the
preset's bounds (:func:`uvilar.datasets.samples.search_region`).
"""

from __future__ import annotations

import csv
import json
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from uvilar.datasets.crs import lonlat_heading_to_crs
from uvilar.datasets.frames import (
    CV_CAMERA_TO_VEHICLE,
    NO_POSE,
    Camera,
    Frame,
    Skipped,
    rotation_rpy,
)
from uvilar.datasets.odometry import SPEED_KEY, YAW_RATE_KEY
from uvilar.errors import UvilarError

KNOWN_KEYS = {
    "image_path", "frame_id", "sequence", "timestamp_s", "camera", "location", "fx", "fy", "cx", "cy",
    "intrinsics", "width_px", "height_px", "cam_x_m", "cam_y_m", "cam_z_m", "cam_roll_deg",
    "cam_pitch_deg", "cam_yaw_deg", "cam_to_vehicle", "lat_deg", "lon_deg", "x_m", "y_m", "alt_m",
    "z_m", "yaw_deg", "heading_deg", "speed_mps", "yaw_rate_rps", "prior_lat_deg", "prior_lon_deg", "prior_x_m",
    "prior_y_m", "prior_yaw_deg", "prior_heading_deg", "prior_sigma_m", "prior_sigma_deg",
}
GT_KEYS = ("lat_deg", "lon_deg", "x_m", "y_m", "yaw_deg", "heading_deg")
PRIOR_KEYS = tuple(k for k in sorted(KNOWN_KEYS) if k.startswith("prior_"))


@dataclass(frozen=True)
class CustomTable:
    """A table read into frames. ``priors`` (frame id → (x_m, y_m, yaw_rad) in the store CRS) is
    None unless the table records priors; ``prior_sigmas``: frame id → (sigma_m, sigma_yaw_rad),
    NaN where not recorded, for the frames whose row gives a σ."""

    frames: list[Frame]
    skipped: list[Skipped]
    priors: dict[str, NDArray[np.float64]] | None = None
    prior_sigmas: dict[str, NDArray[np.float64]] = field(default_factory=dict)


def read_table(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise UvilarError(f"custom frame table {path} does not exist")
    if path.suffix.lower() == ".csv":
        with open(path, newline="") as f:
            rows: list[dict[str, Any]] = [{k.strip(): v.strip() for k, v in r.items() if k and v is not None and v.strip() != ""}
                                          for r in csv.DictReader(f)]
    elif path.suffix.lower() in (".json", ".jsonl"):
        text = path.read_text()
        data = [json.loads(line) for line in text.splitlines() if line.strip()] if path.suffix == ".jsonl" else json.loads(text)
        if isinstance(data, dict):
            data = data.get("frames", data.get("rows"))
        if not isinstance(data, list):
            raise UvilarError(f"{path}: expected a JSON list of rows (or {{'frames': [...]}})")
        rows = [dict(r) for r in data]
    else:
        raise UvilarError(f"custom frame table {path} must be .csv, .json or .jsonl")
    for i, r in enumerate(rows):
        unknown = sorted(set(r) - KNOWN_KEYS)
        if unknown:
            raise UvilarError(f"{path} row {i + 1}: unknown column(s) {unknown}; valid: {sorted(KNOWN_KEYS)}")
    return rows


def _num(row: dict[str, Any], key: str, default: float | None = None) -> float:
    if key not in row:
        if default is None:
            raise KeyError(key)
        return default
    return float(row[key])


def _camera(row: dict[str, Any], table_dir: Path, index: int) -> Camera:
    image = Path(str(row["image_path"]))
    image = image if image.is_absolute() else table_dir / image
    if "intrinsics" in row:
        k = np.asarray(row["intrinsics"], dtype=np.float64)
    else:
        k = np.array([[_num(row, "fx"), 0, _num(row, "cx")], [0, _num(row, "fy"), _num(row, "cy")], [0, 0, 1]])
    if "cam_to_vehicle" in row:
        t = np.asarray(row["cam_to_vehicle"], dtype=np.float64)
    else:
        t = np.eye(4)
        mount = rotation_rpy(*(np.deg2rad(_num(row, f"cam_{a}_deg", 0.0)) for a in ("roll", "pitch", "yaw")))
        t[:3, :3] = mount @ CV_CAMERA_TO_VEHICLE
        t[:3, 3] = [_num(row, f"cam_{a}_m", 0.0) for a in "xyz"]
    if "width_px" in row and "height_px" in row:
        w, h = int(float(row["width_px"])), int(float(row["height_px"]))
    elif image.is_file():
        img = cv2.imread(str(image), cv2.IMREAD_UNCHANGED)
        h, w = (0, 0) if img is None else img.shape[:2]
    else:
        w = h = 0
    ts = float(row["timestamp_s"]) if "timestamp_s" in row else index * 0.1
    return Camera(str(row.get("camera", "cam0")), str(image), k, t, w, h, ts)


def _position(row: dict[str, Any], crs: str, prefix: str = "") -> tuple[float, float, float]:
    """(x_m, y_m, yaw_rad) in ``crs`` of the row's pose (``prefix`` ``prior_``: its recorded prior)."""
    yaw_key, heading_key = f"{prefix}yaw_deg", f"{prefix}heading_deg"
    if heading_key in row and yaw_key in row:
        raise ValueError(f"give {yaw_key} or {heading_key}, not both")
    if yaw_key in row:
        yaw = np.deg2rad(float(row[yaw_key]))
    elif heading_key in row:
        yaw = np.deg2rad(90.0 - float(row[heading_key]))
    else:
        raise KeyError(f"{yaw_key} or {heading_key}")
    lat, lon, x, y = (f"{prefix}{k}" for k in ("lat_deg", "lon_deg", "x_m", "y_m"))
    if lat in row and lon in row:
        xs, ys, yaw_crs = lonlat_heading_to_crs(np.array([float(row[lon])]), np.array([float(row[lat])]),
                                                np.array([yaw]), crs)
        out = float(xs[0]), float(ys[0]), float(yaw_crs[0])
    elif x in row and y in row:
        out = float(row[x]), float(row[y]), float(yaw)
    else:
        raise KeyError(f"{lat}/{lon} or {x}/{y}")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{prefix or 'pose '}position or heading is not finite: {out}")
    return out


def _prior_sigma(row: dict[str, Any]) -> NDArray[np.float64] | None:
    """(sigma_m, sigma_yaw_rad) of a row's recorded prior, NaN where not given; None when neither is."""
    if "prior_sigma_m" not in row and "prior_sigma_deg" not in row:
        return None
    sigma = np.array([_num(row, "prior_sigma_m", np.nan), np.deg2rad(_num(row, "prior_sigma_deg", np.nan))])
    if np.any(sigma < 0) or np.any(np.isinf(sigma)):
        raise ValueError(f"prior_sigma_m / prior_sigma_deg must be finite and ≥ 0, got "
                         f"{row.get('prior_sigma_m')} / {row.get('prior_sigma_deg')}")
    return sigma


def custom_frames(table: str | Path, crs: str) -> tuple[list[Frame], list[Skipped]]:
    """Rows of a CSV/JSON table → (frames, skipped); :func:`read_custom` with the priors too."""
    t = read_custom(table, crs)
    return t.frames, t.skipped


def read_custom(table: str | Path, crs: str) -> CustomTable:
    """Rows of a CSV/JSON table → frames, skipped frames and recorded priors (module docstring).

    Rows with missing required values, bad numbers or missing image files are skipped
    with a reason that names the row; a table that is not readable at all is an error.
    """
    path = Path(table)
    rows = read_table(path)
    recorded = any(k in r for r in rows for k in PRIOR_KEYS)
    groups: OrderedDict[str, list[tuple[int, dict[str, Any]]]] = OrderedDict()
    for i, r in enumerate(rows):
        groups.setdefault(str(r.get("frame_id", f"row{i + 1:06d}")), []).append((i, r))
    frames: list[Frame] = []
    skipped: list[Skipped] = []
    priors: dict[str, NDArray[np.float64]] = {}
    sigmas: dict[str, NDArray[np.float64]] = {}
    for fid_raw, items in groups.items():
        fid = f"custom/{fid_raw}"
        first = items[0][1]
        # in a recorded-prior table a row without any ground-truth column is a frame without ground truth
        has_gt = not recorded or any(k in first for k in GT_KEYS)
        reason = "invalid_pose"
        try:
            cams = tuple(_camera(r, path.parent, i) for i, r in items)
            x, y, yaw = _position(first, crs) if has_gt else (np.nan, np.nan, np.nan)
            z = _num(first, "alt_m", _num(first, "z_m", 0.0))
            reason = "invalid_prior"
            prior = _position(first, crs, "prior_") if recorded else None
            sigma = _prior_sigma(first) if recorded else None
        except KeyError as e:
            skipped.append(Skipped(fid, "missing_value", f"row {items[0][0] + 1}: no {e.args[0]}"))
            continue
        except ValueError as e:
            skipped.append(Skipped(fid, reason, f"row {items[0][0] + 1}: {e}"))
            continue
        missing = [c.image_path for c in cams if not Path(c.image_path).is_file()]
        if missing:
            skipped.append(Skipped(fid, "missing_image", f"{missing[0]} does not exist"))
            continue
        pose: NDArray[np.float64] = np.eye(4) if has_gt else NO_POSE
        if has_gt:
            pose[:3, :3] = rotation_rpy(0.0, 0.0, yaw)
            pose[:3, 3] = (x, y, z)
        ts = float(first["timestamp_s"]) if "timestamp_s" in first else items[0][0] * 0.1
        meta: dict[str, Any] = {"table": str(path), "row": items[0][0] + 1}
        try:
            if first.get("speed_mps") not in (None, "") and first.get("yaw_rate_rps") not in (None, ""):
                meta.update({SPEED_KEY: _num(first, "speed_mps"), YAW_RATE_KEY: _num(first, "yaw_rate_rps")})
        except ValueError as e:
            skipped.append(Skipped(fid, "invalid_odometry", f"row {items[0][0] + 1}: {e}"))
            continue
        frames.append(Frame(fid, "custom", cams, pose, ts, str(first.get("sequence", "custom")),
                            str(first.get("location", "default")), meta, has_gt=has_gt))
        if prior is not None:
            priors[fid] = np.array(prior, dtype=np.float64)
        if sigma is not None:
            sigmas[fid] = sigma
    return CustomTable(frames, skipped, priors if recorded else None, sigmas)
