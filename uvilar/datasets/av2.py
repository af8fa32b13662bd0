"""Argoverse 2 sensor-dataset logs → :class:`Frame` in the city frame (``datasets prepare av2``).

Layout read (the AV2 sensor dataset, one folder per log, under a split folder or not)::

    ROOT/[train|val|test/]<log_id>/city_SE3_egovehicle.feather   timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m
    ROOT/.../<log_id>/calibration/egovehicle_SE3_sensor.feather  sensor_name, qw … tz_m (sensor → ego)
    ROOT/.../<log_id>/calibration/intrinsics.feather             sensor_name, fx_px, fy_px, cx_px, cy_px, …, width_px
    ROOT/.../<log_id>/sensors/cameras/<ring_front_center …>/<timestamp_ns>.jpg
    ROOT/.../<log_id>/map/log_map_archive_<log_id>____<CITY>_city_<n>.json   (the city: from this name)

One frame per image of the reference camera (the first of ``--cameras``, every ``--step``-th);
the other cameras contribute their image nearest in time (within 50 ms). The vehicle pose is the
ego pose at the reference image's timestamp (the pose table holds one per sensor timestamp;
between two, the pose is interpolated, at most 100 ms apart); each camera's extrinsics include the
ego motion between its exposure and that time (``T_ref⁻¹ · T_ego(cam) · T_ego←cam``), as for
nuScenes. Cameras are OpenCV (x right, y down, z forward) and the ego frame x forward, y left,
z up, as uvilar's. Lens distortion (k1..k3) is not modelled; ring-camera images are used as stored.

Poses are in the *city frame* of the log's city (:func:`uvilar.maps.av2.city_crs`): an AV2 map store
of that city needs no conversion, any other store (OSM) is reached through the city's published
WGS84 origin (:func:`to_store`). Frames are keyed by their city (``--store PIT=…``) and grouped
by log (the correlated noise model's sequence); a log under a ``train`` / ``val`` / ``test``
folder gets that split. The feather tables need ``pyarrow`` (extra ``av2``).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from uvilar.datasets.adapters import AdapterOption, AdapterRead, AdapterRequest
from uvilar.datasets.checks import check_number
from uvilar.datasets.frames import AdapterFrames, Camera, Frame, Skipped, pose_problem
from uvilar.datasets.nuscenes import transform
from uvilar.errors import UvilarError, require
from uvilar.io import open_input, short

if TYPE_CHECKING:  # the CLI builds its parser from the adapters: importing this module stays light (no zarr)
    from uvilar.maps.store import TileStore

_log = logging.getLogger(__name__)

RING_CAMERAS = (
    "ring_front_center",
    "ring_front_left",
    "ring_front_right",
    "ring_side_left",
    "ring_side_right",
    "ring_rear_left",
    "ring_rear_right",
)
STEREO_CAMERAS = ("stereo_front_left", "stereo_front_right")
CAMERAS = RING_CAMERAS + STEREO_CAMERAS
SPLITS = ("train", "val", "test")
POSE_FILE = "city_SE3_egovehicle.feather"
SENSOR_POSE_COLUMNS = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
INTRINSIC_COLUMNS = ("sensor_name", "fx_px", "fy_px", "cx_px", "cy_px", "height_px", "width_px")
CAMERA_SYNC_NS = 50_000_000  # another camera's image counts for a frame within 50 ms of its reference image
POSE_GAP_NS = 100_000_000  # a pose is interpolated between table rows at most 100 ms apart
FEATURE = "Argoverse 2 logs (datasets prepare av2)"


def parse_cameras(spec: str | Sequence[str]) -> tuple[str, ...]:
    """``"ring"`` (the seven ring cameras) / ``"ring_front_center,ring_side_left"`` / a sequence → names."""
    names = RING_CAMERAS if spec == "ring" else tuple(spec.split(",") if isinstance(spec, str) else spec)
    bad = [n for n in names if n not in CAMERAS]
    if bad or not names:
        raise UvilarError(f"unknown Argoverse 2 camera(s) {bad}; choose from {list(CAMERAS)} or 'ring'")
    return tuple(names)


def read_feather(path: Path, columns: Sequence[str], what: str) -> dict[str, NDArray[Any]]:
    """The named columns of a feather table (each a numpy array); one-line errors for a missing,
    special or oversized file, one that is no feather table, or missing columns."""
    feather = require("pyarrow.feather", "av2", FEATURE, "pyarrow")
    pa = require("pyarrow", "av2", FEATURE)
    with open_input(path, "table", what) as f:
        try:
            table = feather.read_table(f)
        except (pa.ArrowException, OSError, ValueError) as e:
            raise UvilarError(
                f"{what} {short(path)} is not a feather table ({short(e, 120)}); download the log again"
            ) from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise UvilarError(f"{what} {short(path)} lacks the column(s) {missing}; is it the AV2 file of that name?")
    try:
        return {c: table.column(c).to_numpy(zero_copy_only=False) for c in columns}
    except (pa.ArrowException, ValueError) as e:
        raise UvilarError(
            f"{what} {short(path)}: its columns do not read as numbers and names ({short(e, 120)})"
        ) from None


def _se3(row: Mapping[str, Any]) -> NDArray[np.float64] | None:
    return transform((row["tx_m"], row["ty_m"], row["tz_m"]), (row["qw"], row["qx"], row["qy"], row["qz"]))


@dataclass(frozen=True)
class PoseTable:
    """A log's ego poses (city frame) by timestamp, with interpolation between rows."""

    timestamps_ns: NDArray[np.int64]
    quats_wxyz: NDArray[np.float64]  # [n, 4]
    translations_m: NDArray[np.float64]  # [n, 3]

    @classmethod
    def read(cls, path: Path) -> PoseTable:
        cols = read_feather(path, ("timestamp_ns", *SENSOR_POSE_COLUMNS), "AV2 pose table")
        t = np.asarray(cols["timestamp_ns"], dtype=np.int64)
        order = np.argsort(t, kind="stable")
        q = np.stack([np.asarray(cols[k], dtype=np.float64) for k in ("qw", "qx", "qy", "qz")], axis=1)[order]
        xyz = np.stack([np.asarray(cols[k], dtype=np.float64) for k in ("tx_m", "ty_m", "tz_m")], axis=1)[order]
        if not len(t):
            raise UvilarError(f"AV2 pose table {short(path)} has no rows; download the log again")
        return cls(t[order], q, xyz)

    def at(self, t_ns: int) -> NDArray[np.float64] | None:
        """The 4×4 city←ego pose at ``t_ns`` (exact row, else interpolated; None: no pose near it)."""
        i = int(np.searchsorted(self.timestamps_ns, t_ns))
        if i < len(self.timestamps_ns) and self.timestamps_ns[i] == t_ns:
            return transform(self.translations_m[i], self.quats_wxyz[i])
        if i == 0 or i == len(self.timestamps_ns):
            return None
        t0, t1 = int(self.timestamps_ns[i - 1]), int(self.timestamps_ns[i])
        if t1 - t0 > POSE_GAP_NS:
            return None
        a = (t_ns - t0) / (t1 - t0)
        q0, q1 = self.quats_wxyz[i - 1], self.quats_wxyz[i]
        if float(q0 @ q1) < 0:
            q1 = -q1
        q = (1 - a) * q0 + a * q1  # normalized lerp: exact enough across 100 ms of driving
        norm = float(np.linalg.norm(q))
        if not norm > 0:
            return None
        return transform((1 - a) * self.translations_m[i - 1] + a * self.translations_m[i], q / norm)


@dataclass(frozen=True)
class Av2Calibration:
    """The cameras of one log: sensor→ego 4×4, intrinsics 3×3 and image size per camera."""

    ego_from_sensor: dict[str, NDArray[np.float64]]
    intrinsics: dict[str, tuple[NDArray[np.float64], int, int]]

    @classmethod
    def read(cls, log: Path) -> Av2Calibration:
        ext = read_feather(
            log / "calibration" / "egovehicle_SE3_sensor.feather",
            ("sensor_name", *SENSOR_POSE_COLUMNS),
            "AV2 extrinsics table",
        )
        intr = read_feather(log / "calibration" / "intrinsics.feather", INTRINSIC_COLUMNS, "AV2 intrinsics table")
        poses: dict[str, NDArray[np.float64]] = {}
        for i, name in enumerate(ext["sensor_name"]):
            t = _se3({k: ext[k][i] for k in SENSOR_POSE_COLUMNS})
            if t is not None and pose_problem(t) is None:
                poses[str(name)] = t
        ks: dict[str, tuple[NDArray[np.float64], int, int]] = {}
        for i, name in enumerate(intr["sensor_name"]):
            fx, fy, cx, cy, w, h = (
                float(intr[k][i]) for k in ("fx_px", "fy_px", "cx_px", "cy_px", "width_px", "height_px")
            )
            # a row with a non-finite or non-positive focal length or image size is no calibration:
            # its camera counts as uncalibrated (a one-line error when it is asked for)
            if not (min(fx, fy, w, h) > 0 and np.all(np.isfinite([fx, fy, cx, cy, w, h]))):
                continue
            k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
            ks[str(name)] = (k, int(w), int(h))
        return cls(poses, ks)


def find_logs(root: Path) -> dict[str, tuple[Path, str]]:
    """Log id → (log folder, split) of every log under ``root`` (itself a log, a split folder or the
    dataset root holding split folders); the split is the folder name where it is train/val/test."""

    def is_log(p: Path) -> bool:
        return (p / "sensors").is_dir() or (p / POSE_FILE).exists() or (p / "calibration").is_dir()

    candidates = [root] if is_log(root) else [p for p in sorted(root.iterdir()) if p.is_dir()]
    logs: dict[str, tuple[Path, str]] = {}
    for c in candidates:
        if is_log(c):
            logs[c.name] = (c, c.parent.name if c.parent.name in SPLITS else "all")
        elif c.name in SPLITS or any(is_log(q) for q in list(c.iterdir())[:8] if q.is_dir()):
            for q in sorted(c.iterdir()):
                if q.is_dir() and is_log(q):
                    logs[q.name] = (q, c.name if c.name in SPLITS else "all")
    return logs


def log_city(log: Path) -> str:
    """The city code of a log, from its map files' names (``…____PIT_city_31785.json``)."""
    from uvilar.maps.av2 import city_of_name

    map_dir = log / "map"
    names = [p.name for p in map_dir.iterdir()] if map_dir.is_dir() else []
    for name in names:
        city = city_of_name(name)
        if city is not None:
            return city
    raise UvilarError(
        f"cannot tell the city of AV2 log {short(log)}: its map/ folder has no log_map_archive_…____CITY_city_N.json "
        "(or …_ground_height_surface____CITY.npy); download the log's map files"
    )


def av2_frames(
    root: str | Path,
    *,
    cameras: Sequence[str] = ("ring_front_center",),
    logs: Sequence[str] | None = None,
    step: int = 1,
) -> AdapterFrames:
    """Frames of the AV2 logs under ``root`` (see the module docstring), with their splits."""
    check_number("--step", step, minimum=1, inclusive=True)
    cams = parse_cameras(cameras)
    base = Path(os.path.abspath(root))
    if not base.is_dir():
        raise UvilarError(f"AV2 root {short(base)} is not a folder; pass the sensor dataset's folder, a split or a log")
    found = find_logs(base)
    if not found:
        raise UvilarError(f"no Argoverse 2 log (a folder with sensors/, calibration/, {POSE_FILE}) under {short(base)}")
    if logs:
        bad = sorted(set(logs) - set(found))
        if bad:
            raise UvilarError(f"AV2 log(s) {bad} not found under {short(base)}; found {sorted(found)[:6]}")
    frames: list[Frame] = []
    skipped: list[Skipped] = []
    split_of: dict[str, str] = {}
    for log_id, (log, split) in sorted(found.items()):
        if logs and log_id not in logs:
            continue
        got, skip = _log_frames(log, log_id, cams, step)
        frames.extend(got)
        skipped.extend(skip)
        split_of.update({f.frame_id: split for f in got})
    return AdapterFrames(frames, skipped, split_of=split_of)


def _images(log: Path, cam: str) -> dict[int, Path]:
    folder = log / "sensors" / "cameras" / cam
    out: dict[int, Path] = {}
    if folder.is_dir():
        for p in folder.glob("*.jpg"):
            if p.stem.isdigit():
                out[int(p.stem)] = p
    return out


def _log_frames(log: Path, log_id: str, cams: tuple[str, ...], step: int) -> tuple[list[Frame], list[Skipped]]:
    if not (log / POSE_FILE).exists():
        raise UvilarError(f"AV2 log {short(log)} has no {POSE_FILE} (its ego poses); download the whole log")
    for name in ("egovehicle_SE3_sensor.feather", "intrinsics.feather"):
        if not (log / "calibration" / name).exists():
            raise UvilarError(f"AV2 log {short(log)} has no calibration/{name}; download the whole log")
    city = log_city(log)
    poses = PoseTable.read(log / POSE_FILE)
    calib = Av2Calibration.read(log)
    missing = [c for c in cams if c not in calib.ego_from_sensor or c not in calib.intrinsics]
    if missing:
        raise UvilarError(
            f"AV2 log {short(log)} has no valid calibration for camera(s) {missing}; choose others with --cameras"
        )
    images = {c: _images(log, c) for c in cams}
    ref_stamps = sorted(images[cams[0]])[::step]
    others = {c: np.array(sorted(images[c]), dtype=np.int64) for c in cams[1:]}
    frames: list[Frame] = []
    skipped: list[Skipped] = []
    for t_ref in ref_stamps:
        fid = f"av2/{log_id}/{t_ref}"
        world_from_ref = poses.at(t_ref)
        if world_from_ref is None or pose_problem(world_from_ref) is not None:
            skipped.append(Skipped(fid, "missing_pose", f"no ego pose within {POSE_GAP_NS // 1_000_000} ms of {t_ref}"))
            continue
        ref_from_world = np.linalg.inv(world_from_ref)
        views: list[Camera] = []
        problem: Skipped | None = None
        for cam in cams:
            if cam == cams[0]:
                t_cam = t_ref
            else:
                stamps = others[cam]
                if not len(stamps):
                    problem = Skipped(fid, "missing_image", f"{cam} has no images")
                    break
                t_cam = int(stamps[np.argmin(np.abs(stamps - t_ref))])
                if abs(t_cam - t_ref) > CAMERA_SYNC_NS:
                    problem = Skipped(
                        fid, "missing_image", f"{cam} has no image within {CAMERA_SYNC_NS // 1_000_000} ms"
                    )
                    break
            world_from_ego = poses.at(t_cam)
            if world_from_ego is None:
                problem = Skipped(fid, "missing_pose", f"no ego pose at {cam}'s exposure {t_cam}")
                break
            k, width, height = calib.intrinsics[cam]
            views.append(
                Camera(
                    cam,
                    str(images[cam][t_cam]),
                    k,
                    ref_from_world @ world_from_ego @ calib.ego_from_sensor[cam],
                    width,
                    height,
                    t_cam * 1e-9,
                )
            )
        if problem is not None:
            skipped.append(problem)
            continue
        meta = {"log_id": log_id, "timestamp_ns": int(t_ref), "city": city, "frame": "av2_city"}
        frames.append(Frame(fid, "av2", tuple(views), world_from_ref, t_ref * 1e-9, log_id, city, meta))
    return frames, skipped


def to_store(frame: Frame, store: TileStore) -> Frame:
    """A frame (city frame of ``frame.location``) in ``store``'s CRS: unchanged for an AV2 map store of
    the city, else moved through the city's WGS84 origin (pyproj: the position and the heading)."""
    from uvilar.datasets.crs import reproject_se3
    from uvilar.maps.av2 import city_crs

    src = city_crs(frame.location)
    pose = reproject_se3(frame.vehicle_to_world, src, store.crs)
    if np.array_equal(pose, frame.vehicle_to_world):
        return frame
    return Frame(
        frame.frame_id,
        frame.source,
        frame.cameras,
        pose,
        frame.timestamp_s,
        frame.sequence,
        frame.location,
        {**frame.meta, "reprojected_from": "av2_city_frame"},
    )


class Av2Adapter:
    """Argoverse 2 sensor-dataset logs (entry point ``uvilar.dataset_adapters``: ``av2``)."""

    name = "av2"
    summary = "Argoverse 2 sensor dataset logs (ring cameras, calibration, city-frame poses)"
    extra: str | None = "av2"
    options = (
        AdapterOption(
            "--dataroot",
            "the AV2 sensor folder (holding train/ val/ test/), a split folder or a log",
            "path",
            required=True,
        ),
        AdapterOption("--log", "log id(s) to keep, repeatable (default: all found)", repeatable=True),
        AdapterOption(
            "--cameras", "comma-separated cameras or 'ring' (the first is the reference)", default="ring_front_center"
        ),
        AdapterOption(
            "--step", "keep every n-th reference image (default 1; AV2 cameras run at 20 Hz)", "int", default=1
        ),
    )

    def inputs(self, values: Mapping[str, Any]) -> Sequence[Path]:
        return [values["dataroot"]]

    def read(self, request: AdapterRequest) -> AdapterRead:
        v = request.values
        require("pyarrow.feather", "av2", FEATURE, "pyarrow")  # a missing extra is said before any file is looked at
        frames = av2_frames(v["dataroot"], cameras=v["cameras"], logs=v["log"], step=v["step"])
        options = {"dataroot": str(v["dataroot"]), "logs": v["log"], "cameras": v["cameras"], "step": v["step"]}
        return AdapterRead(
            frames=frames,
            source={"kind": "av2", "frame": "city", "licence": "Argoverse 2: CC BY-NC-SA 4.0"},
            source_options=options,
            data_root=v["dataroot"],
            to_store=to_store,
        )

    def report(self, path: Path) -> list[str]:
        return []


ADAPTER = Av2Adapter()
