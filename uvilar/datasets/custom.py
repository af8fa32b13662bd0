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

Paths: ``--table`` may be relative (to the current directory); relative ``image_path`` values
are relative to the table's folder, which becomes the set's data root (the set records them
relative to it). Checks: a table that is not valid CSV / JSON / UTF-8, has no rows, or lacks a
required column in every row is refused with the column(s) to add; a row with a bad value is
skipped with its reason (``missing_value``, ``invalid_camera``, ``invalid_pose``, ...), and at
prepare time a frame whose camera is invalid (fx, fy ≤ 0, non-finite intrinsics or mount) or
whose image does not decode (``unreadable_image``: empty, text, truncated header) is skipped and
counted too (:mod:`uvilar.datasets.checks`); when every frame is skipped the error names the
reasons.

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
preset's bounds (:func:`uvilar.datasets.samples.search_region`). :func:`recorded_priors` makes
the priors of such a table, :func:`recorded_prior_summary` says how the σ set a written set's
search regions.
"""

from __future__ import annotations

import csv
import io
import os
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from uvilar.datasets.crs import lonlat_heading_to_crs
from uvilar.datasets.frames import NO_POSE, AdapterFrames, Camera, Frame, Skipped, camera_mount
from uvilar.datasets.noise import get_noise_model
from uvilar.datasets.odometry import SPEED_KEY, YAW_RATE_KEY
from uvilar.datasets.prepare import FixedPriors
from uvilar.datasets.samples import (
    MIN_SEARCH_RADIUS_M,
    MIN_SEARCH_YAW_DEG,
    SIGMA_SEARCH_FACTOR,
    contained,
    read_sample_set,
)
from uvilar.errors import UvilarError
from uvilar.geometry import pose_to_se3
from uvilar.io import brief, parse_json, read_image, read_input_bytes, short

KNOWN_KEYS = {
    "image_path",
    "frame_id",
    "sequence",
    "timestamp_s",
    "camera",
    "location",
    "fx",
    "fy",
    "cx",
    "cy",
    "intrinsics",
    "width_px",
    "height_px",
    "cam_x_m",
    "cam_y_m",
    "cam_z_m",
    "cam_roll_deg",
    "cam_pitch_deg",
    "cam_yaw_deg",
    "cam_to_vehicle",
    "lat_deg",
    "lon_deg",
    "x_m",
    "y_m",
    "alt_m",
    "z_m",
    "yaw_deg",
    "heading_deg",
    "speed_mps",
    "yaw_rate_rps",
    "prior_lat_deg",
    "prior_lon_deg",
    "prior_x_m",
    "prior_y_m",
    "prior_yaw_deg",
    "prior_heading_deg",
    "prior_sigma_m",
    "prior_sigma_deg",
}
MAX_NAME_CHARS = 200  # a frame id, camera, sequence or location name (they name files and figures)
# the rows of one frame give one vehicle pose: they may differ by rounding, not by more
POSE_AGREEMENT_M = 0.05
POSE_AGREEMENT_DEG = 0.1
GT_KEYS = ("lat_deg", "lon_deg", "x_m", "y_m", "yaw_deg", "heading_deg")
PRIOR_KEYS = tuple(k for k in sorted(KNOWN_KEYS) if k.startswith("prior_"))


# the columns every table needs (alternatives separated by " or "); the ground-truth ones only
# without prior_* columns, the prior's only with them (module docstring)
REQUIRED_CAMERA = (("image_path",), ("fx", "fy", "cx", "cy"), ("intrinsics",))
REQUIRED_POSITION = (("lat_deg", "lon_deg"), ("x_m", "y_m"))
REQUIRED_HEADING = (("yaw_deg",), ("heading_deg",))
REQUIRED_TEXT = (
    "image_path; fx, fy, cx, cy (or intrinsics); lat_deg, lon_deg (or x_m, y_m); yaw_deg (or heading_deg), "
    "or with a GNSS log the same prior_* columns"
)


def _decode_json(path: Path, text: str) -> Any:
    fix = "fix the file (or save the table as CSV)"
    if path.suffix.lower() != ".jsonl":
        return parse_json(text, f"custom frame table {path}", fix)
    return [
        parse_json(line, f"custom frame table {path} line {n}", fix)
        for n, line in enumerate(text.splitlines(), 1)
        if line.strip()
    ]


def read_table(path: Path) -> list[dict[str, Any]]:
    """The rows of a CSV / JSON / JSONL table as dicts (empty CSV cells and JSON nulls dropped); a
    UvilarError naming the file and the fix when it is not a readable table of known columns."""
    if not path.is_file():
        what = (
            "is a folder, not a table"
            if path.is_dir()
            else "is not a regular file"
            if os.path.lexists(path)
            else "does not exist"
        )
        raise UvilarError(f"custom frame table {path} {what}; pass --table with the path of your CSV/JSON table")
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".json", ".jsonl"):
        raise UvilarError(f"custom frame table {path} must be .csv, .json or .jsonl")
    data_bytes = read_input_bytes(path, "table", "custom frame table")
    try:
        if suffix == ".csv":
            text = data_bytes.decode("utf-8-sig")
            if "\x00" in text:  # the csv module reads NUL bytes as data: a binary file, or a damaged one
                raise UvilarError(
                    f"custom frame table {path} contains NUL bytes, so it is not a text CSV file; "
                    "export the table again as UTF-8 CSV"
                )
            rows: list[dict[str, Any]] = [
                {k.strip(): v.strip() for k, v in r.items() if k and isinstance(v, str) and v.strip() != ""}
                for r in csv.DictReader(io.StringIO(text, newline=""))
            ]
        else:
            data = _decode_json(path, data_bytes.decode("utf-8"))
            if isinstance(data, dict):
                data = data.get("frames", data.get("rows"))
            if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
                raise UvilarError(
                    f'{path}: expected a JSON list of row objects (or {{"frames": [...]}}); '
                    "write one object per camera image (see uvilar.datasets.custom)"
                )
            rows = [{k: v for k, v in r.items() if v is not None} for r in data]
    except UnicodeDecodeError as e:
        raise UvilarError(
            f"custom frame table {path} is not UTF-8 text ({e.reason} at byte {e.start}); save it as UTF-8 CSV or JSON"
        ) from None
    except csv.Error as e:
        raise UvilarError(f"custom frame table {path} is not a readable CSV file ({short(e)}); fix the file") from None
    if not rows:
        raise UvilarError(f"custom frame table {path} has no rows; add one row per camera image ({REQUIRED_TEXT})")
    for i, r in enumerate(rows):
        unknown = sorted(set(r) - KNOWN_KEYS)
        if unknown:
            raise UvilarError(f"{path} row {i + 1}: unknown column(s) {short(unknown)}; valid: {sorted(KNOWN_KEYS)}")
    _check_required(path, rows)
    return rows


def _check_required(path: Path, rows: list[dict[str, Any]]) -> None:
    """A UvilarError naming the required columns that no row gives a value for (and all the required ones)."""
    present = {k for r in rows for k in r}
    recorded = bool(present & set(PRIOR_KEYS))

    def lacking(alternatives: tuple[tuple[str, ...], ...], prefix: str = "") -> list[str]:
        """[] when one alternative is complete; the missing columns of the only one begun; else all of them."""
        options = [tuple(prefix + k for k in alt) for alt in alternatives]
        if any(all(k in present for k in alt) for alt in options):
            return []
        begun = [alt for alt in options if any(k in present for k in alt)]
        if len(begun) == 1:
            return [", ".join(k for k in begun[0] if k not in present)]
        return [" or ".join(", ".join(alt) for alt in options)]

    missing = lacking(REQUIRED_CAMERA[:1]) + lacking(REQUIRED_CAMERA[1:])
    if recorded:
        missing += lacking(REQUIRED_POSITION, "prior_") + lacking(REQUIRED_HEADING, "prior_")
    else:
        missing += lacking(REQUIRED_POSITION) + lacking(REQUIRED_HEADING)
    if missing:
        raise UvilarError(
            f"custom frame table {path} lacks required column(s) {'; '.join(missing)} (no row has a "
            f"value); add them; required: {REQUIRED_TEXT}"
        )


def _num(row: dict[str, Any], key: str, default: float | None = None) -> float:
    if key not in row:
        if default is None:
            raise KeyError(key)
        return default
    try:
        return float(row[key])
    except (TypeError, ValueError):
        raise ValueError(f"{key} must be a number, got {brief(row[key])}") from None


def _matrix(row: dict[str, Any], key: str) -> NDArray[np.float64]:
    try:
        return np.asarray(row[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{key} must be a matrix of numbers, got {brief(row[key])}") from None


def _size(row: dict[str, Any], key: str) -> int:
    """An image side in pixels (-1 when not finite: refused later as an invalid camera)."""
    v = _num(row, key)
    return int(v) if np.isfinite(v) else -1


def _camera(row: dict[str, Any], table_dir: Path, index: int) -> Camera:
    image = Path(str(row["image_path"]))
    image = image if image.is_absolute() else table_dir / image
    if "intrinsics" in row:
        k = _matrix(row, "intrinsics")
    else:
        k = np.array([[_num(row, "fx"), 0, _num(row, "cx")], [0, _num(row, "fy"), _num(row, "cy")], [0, 0, 1]])
    if "cam_to_vehicle" in row:
        t = _matrix(row, "cam_to_vehicle")
    else:
        roll, pitch, yaw = (np.deg2rad(_num(row, f"cam_{a}_deg", 0.0)) for a in ("roll", "pitch", "yaw"))
        t = camera_mount(roll, pitch, yaw, [_num(row, f"cam_{a}_m", 0.0) for a in "xyz"])
    if "width_px" in row and "height_px" in row:
        w, h = _size(row, "width_px"), _size(row, "height_px")
    elif image.is_file():
        try:
            img = read_image(image, cv2.IMREAD_UNCHANGED)
        except UvilarError:
            img = None  # refused again, with its reason, at prepare time (unreadable_image)
        h, w = (0, 0) if img is None else img.shape[:2]
    else:
        w = h = 0
    ts = _num(row, "timestamp_s", index * 0.1)
    return Camera(str(row.get("camera", "cam0")), str(image), k, t, w, h, ts)


def _position(row: dict[str, Any], crs: str, prefix: str = "") -> tuple[float, float, float]:
    """(x_m, y_m, yaw_rad) in ``crs`` of the row's pose (``prefix`` ``prior_``: its recorded prior)."""
    yaw_key, heading_key = f"{prefix}yaw_deg", f"{prefix}heading_deg"
    if heading_key in row and yaw_key in row:
        raise ValueError(f"give {yaw_key} or {heading_key}, not both")
    if yaw_key in row:
        yaw = np.deg2rad(_num(row, yaw_key))
    elif heading_key in row:
        yaw = np.deg2rad(90.0 - _num(row, heading_key))
    else:
        raise KeyError(f"{yaw_key} or {heading_key}")
    lat, lon, x, y = (f"{prefix}{k}" for k in ("lat_deg", "lon_deg", "x_m", "y_m"))
    if lat in row and lon in row:
        xs, ys, yaw_crs = lonlat_heading_to_crs(
            np.array([_num(row, lon)]), np.array([_num(row, lat)]), np.array([yaw]), crs
        )
        out = float(xs[0]), float(ys[0]), float(yaw_crs[0])
    elif x in row and y in row:
        out = _num(row, x), _num(row, y), float(yaw)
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
        raise ValueError(
            f"prior_sigma_m / prior_sigma_deg must be finite and ≥ 0, got "
            f"{row.get('prior_sigma_m')} / {row.get('prior_sigma_deg')}"
        )
    return sigma


def _check_rows(path: Path, rows: list[dict[str, Any]], root: Path, crs: str) -> None:
    """A :class:`UvilarError` for a table that names an image outside ``root``, lists one camera of a
    frame twice, or gives one frame ground-truth poses that disagree; each names the rows and the fix."""
    seen: dict[tuple[str, str], int] = {}
    first_pose: dict[str, tuple[int, tuple[float, float, float]]] = {}
    for i, r in enumerate(rows):
        image = str(r.get("image_path", ""))
        raw = os.fsencode(image)
        if len(raw) > 4096 or any(len(part) > 255 for part in raw.split(b"/")):  # PATH_MAX / NAME_MAX
            raise UvilarError(
                f"{path} row {i + 1}: image_path {short(image, 60)!r} is {len(raw)} bytes, too long "
                "for a file's path; fix the table"
            )
        if image and contained(path.parent / image, root) is None:  # an absolute image_path stays as it is
            raise UvilarError(
                f"{path} row {i + 1}: image {short(image)!r} lies outside the data root {short(root)}; "
                "uvilar reads no file outside it: put the images under the table's folder, or pass "
                "--data-root DIR with a folder that holds them"
            )
        fid = str(r.get("frame_id", f"row{i + 1:06d}"))
        key = (fid, str(r.get("camera", "cam0")))
        for name, value in (
            ("frame_id", key[0]),
            ("camera", key[1]),
            ("sequence", str(r.get("sequence", ""))),
            ("location", str(r.get("location", ""))),
        ):
            if len(value) > MAX_NAME_CHARS:
                raise UvilarError(
                    f"{path} row {i + 1}: {name} is {len(value)} characters long ({short(value, 40)}); "
                    f"names may have at most {MAX_NAME_CHARS}: shorten it"
                )
        if key in seen:
            raise UvilarError(
                f"{path} rows {seen[key] + 1} and {i + 1} both give camera {short(key[1])!r} of frame "
                f"{short(fid)!r}; give each camera of a frame one row (or the rows distinct frame_id "
                "or camera values)"
            )
        seen[key] = i
        if any(k in r for k in GT_KEYS):
            try:
                pose = _position(r, crs)
            except (KeyError, ValueError):
                continue  # skipped later with its reason
            if fid in first_pose:
                j, (x0, y0, yaw0) = first_pose[fid]
                apart_m = float(np.hypot(pose[0] - x0, pose[1] - y0))
                turn_deg = abs(float(np.rad2deg((pose[2] - yaw0 + np.pi) % (2 * np.pi) - np.pi)))
                if apart_m > POSE_AGREEMENT_M or turn_deg > POSE_AGREEMENT_DEG:
                    raise UvilarError(
                        f"{path} rows {j + 1} and {i + 1} give frame {short(fid)!r} ground-truth poses "
                        f"{apart_m:.3g} m / {turn_deg:.3g}° apart; the rows of one frame share one vehicle "
                        "pose: fix the poses (or give the rows distinct frame_id values)"
                    )
            else:
                first_pose[fid] = (i, pose)


def custom_frames(table: str | Path, crs: str, data_root: str | Path | None = None) -> AdapterFrames:
    """Rows of a CSV/JSON table → frames, skipped frames and recorded priors (module docstring).

    ``priors`` (frame id → (x_m, y_m, yaw_rad) in the store CRS) is None unless the table records
    priors; ``prior_sigmas`` holds the frames whose row gives a σ. Rows with missing required
    values, bad numbers or missing image files are skipped with a reason that names the row; a
    table that is not readable at all, names an image outside ``data_root`` (default: the table's
    folder), gives one camera of a frame twice or one frame disagreeing poses is an error.
    """
    path = Path(os.path.abspath(table))  # relative image paths are relative to the table's folder, resolved once
    rows = read_table(path)
    _check_rows(path, rows, path.parent if data_root is None else Path(os.path.abspath(data_root)), crs)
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
        reason = "invalid_camera"
        try:
            cams = tuple(_camera(r, path.parent, i) for i, r in items)
            reason = "invalid_pose"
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
            what = "is not a regular file" if os.path.lexists(missing[0]) else "does not exist"
            skipped.append(Skipped(fid, "missing_image", f"{short(missing[0])} {what}"))
            continue
        pose: NDArray[np.float64] = pose_to_se3((x, y, yaw), z) if has_gt else NO_POSE
        ts = cams[0].timestamp_s if cams[0].timestamp_s is not None else items[0][0] * 0.1
        meta: dict[str, Any] = {"table": str(path), "row": items[0][0] + 1}
        try:
            if first.get("speed_mps") not in (None, "") and first.get("yaw_rate_rps") not in (None, ""):
                meta.update({SPEED_KEY: _num(first, "speed_mps"), YAW_RATE_KEY: _num(first, "yaw_rate_rps")})
        except ValueError as e:
            skipped.append(Skipped(fid, "invalid_odometry", f"row {items[0][0] + 1}: {e}"))
            continue
        frames.append(
            Frame(
                fid,
                "custom",
                cams,
                pose,
                ts,
                str(first.get("sequence", "custom")),
                str(first.get("location", "default")),
                meta,
                has_gt=has_gt,
            )
        )
        if prior is not None:
            priors[fid] = np.array(prior, dtype=np.float64)
        if sigma is not None:
            sigmas[fid] = sigma
    return AdapterFrames(frames, skipped, priors=priors if recorded else None, prior_sigmas=sigmas)


def recorded_priors(
    read: AdapterFrames, table: str | Path, noise: str = "fine", noise_params: Mapping[str, Any] | None = None
) -> FixedPriors | None:
    """The recorded (GNSS-log) priors of a table that :func:`custom_frames` ``read``, bounded by the
    search region of the ``noise`` preset with ``noise_params`` (module docstring); None for a table
    without ``prior_*`` columns, whose priors are drawn. The ``table``, the preset and how σ sets
    the search region are recorded as the noise parameters."""
    if read.priors is None:
        return None
    bounds = get_noise_model(noise, dict(noise_params or {}))
    return FixedPriors(
        read.priors,
        bounds.search_radius_m,
        bounds.search_yaw_deg,
        name="recorded",
        sigmas=read.prior_sigmas,
        params={
            "table": str(table),
            "bounds_from": noise,
            **bounds.params(),
            "sigma_search_factor": SIGMA_SEARCH_FACTOR,
            "min_search_radius_m": MIN_SEARCH_RADIUS_M,
            "min_search_yaw_deg": MIN_SEARCH_YAW_DEG,
        },
    )


@dataclass(frozen=True)
class RecordedPriorSummary:
    """How the recorded priors' σ set the search regions of a set (:func:`recorded_prior_summary`)."""

    num_samples: int
    with_sigma: int  # samples whose prior records a σ
    cut_to_bounds: int  # samples whose sigma_search_factor·σ is wider than the bounds (cut to them)
    sigma_search_factor: float
    search_radius_m: float  # the bounds: the noise preset's search region
    search_yaw_deg: float
    bounds_from: str | None  # the noise preset that gave the bounds
    num_with_gt: int


def recorded_prior_summary(set_dir: str | Path) -> RecordedPriorSummary:
    """The σ statistics of the recorded-prior sample set at ``set_dir`` (from :func:`recorded_priors`)."""
    ss = read_sample_set(set_dir)
    r, y = ss.search_radius_m, ss.search_yaw_deg
    sig = np.array([s.prior_sigma if s.prior_sigma is not None else [np.nan, np.nan] for s in ss.samples])
    with_sigma = int(np.sum(~np.all(np.isnan(sig), axis=1)))
    wide = int(np.sum((SIGMA_SEARCH_FACTOR * sig[:, 0] > r) | (SIGMA_SEARCH_FACTOR * np.rad2deg(sig[:, 1]) > y)))
    return RecordedPriorSummary(
        len(ss.samples),
        with_sigma,
        wide,
        SIGMA_SEARCH_FACTOR,
        r,
        y,
        ss.noise["params"].get("bounds_from"),
        ss.num_with_gt,
    )
