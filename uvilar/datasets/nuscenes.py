"""nuScenes keyframes → :class:`Frame` through the real ``nuscenes.nuscenes.NuScenes``.

Per keyframe: the chosen cameras (``CAM_FRONT`` … or all six), their images,
intrinsics and camera→vehicle extrinsics; the ego pose in the map frame of the sample's
location (x east, y north, metres — the frame of the nuScenes semantic prior and map
expansion). The vehicle pose is the ego pose at the ``reference_sensor`` keyframe
(``LIDAR_TOP``, the sample's own time); each camera's extrinsics include the ego motion
between its exposure and that time (``T_ref⁻¹ · T_ego(cam) · T_cam→ego``), so
multi-camera frames stay consistent on a moving car. Scenes get their official split
(``nuscenes.utils.splits``) for the dataset version.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from uvilar.datasets.frames import AdapterFrames, Camera, Frame, Skipped, pose_problem
from uvilar.errors import UvilarError
from uvilar.geometry import rigid
from uvilar.io import open_input

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
FEATURE = "nuScenes datasets (datasets prepare nuscenes)"
VERSION_SPLITS = {"mini": ("mini_train", "mini_val"), "trainval": ("train", "val"), "test": ("test",)}


def parse_cameras(spec: str | Sequence[str]) -> tuple[str, ...]:
    """``"all"`` / ``"CAM_FRONT,CAM_BACK"`` / a sequence → validated camera channels."""
    names = CAMERAS if spec == "all" else tuple(spec.split(",") if isinstance(spec, str) else spec)
    bad = [n for n in names if n not in CAMERAS]
    if bad or not names:
        raise UvilarError(f"unknown nuScenes camera(s) {bad}; choose from {list(CAMERAS)} or 'all'")
    return tuple(names)


def transform(translation: Sequence[float], rotation_wxyz: Sequence[float]) -> NDArray[np.float64] | None:
    """4×4 from a nuScenes translation + unit quaternion (w, x, y, z); None if invalid."""
    q = np.asarray(rotation_wxyz, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    if q.shape != (4,) or t.shape != (3,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        return None
    if abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:  # nuScenes stores unit quaternions
        return None
    w, x, y, z = q / np.linalg.norm(q)
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    return rigid(r, t)


def load_nuscenes(dataroot: str | Path, version: str) -> Any:
    """The real devkit's ``NuScenes`` (quiet), with a clear error if the tables are missing."""
    from uvilar.maps.nuscenes.devkit import devkit

    NuScenes = devkit("nuscenes.nuscenes", FEATURE).NuScenes
    root = Path(os.path.abspath(dataroot))  # image paths absolute, written relative to the set's data root
    if not (root / version).is_dir():
        found = sorted(p.name for p in root.glob("v1.0-*")) if root.is_dir() else []
        raise UvilarError(
            f"no nuScenes tables for version {version!r} under {root} (found {found or 'none'}); "
            "pass --dataroot of the nuScenes download and a --version it contains"
        )
    for table in sorted((root / version).glob("*.json")):  # no FIFO, device or unbounded file for the devkit
        open_input(table, "jsonl", "nuScenes table").close()
    try:
        return NuScenes(version=version, dataroot=str(root), verbose=False)
    except (AssertionError, KeyError, FileNotFoundError) as e:
        raise UvilarError(f"the nuScenes devkit could not load {root}/{version}: {e!r}") from e


def scene_splits(version: str) -> dict[str, str]:
    """Scene name → official split name for this dataset version."""
    from uvilar.maps.nuscenes.devkit import devkit

    create_splits_scenes = devkit("nuscenes.utils.splits", FEATURE).create_splits_scenes
    kind = version.rsplit("-", 1)[-1]
    names = VERSION_SPLITS.get(kind)
    if names is None:
        raise UvilarError(f"unknown nuScenes version {version!r}; expected v1.0-mini, v1.0-trainval or v1.0-test")
    all_splits = create_splits_scenes()
    return {scene: split for split in names for scene in all_splits[split]}


def nuscenes_frames(
    dataroot: str | Path,
    version: str = "v1.0-mini",
    *,
    cameras: Sequence[str] = ("CAM_FRONT",),
    splits: Sequence[str] | None = None,
    scenes: Sequence[str] | None = None,
    reference_sensor: str = "LIDAR_TOP",
    nusc: Any = None,
) -> AdapterFrames:
    """All keyframes of the selected scenes → frames, skipped frames and each frame's official
    split (``AdapterFrames.split_of``; ``unofficial`` for a scene in none).

    ``splits``: official split names to keep (default: all scenes of the version);
    ``scenes``: scene names to keep. Frames with a missing camera or image file, or an
    invalid pose, are returned in ``skipped`` with a reason.
    """
    cams = parse_cameras(cameras)
    nusc = nusc if nusc is not None else load_nuscenes(dataroot, version)
    split_of = scene_splits(version)
    if splits is not None:
        valid = set(split_of.values())
        bad = sorted(set(splits) - valid)
        if bad:
            raise UvilarError(f"split(s) {bad} do not exist for {version}; choose from {sorted(valid)}")
    root = Path(os.path.abspath(nusc.dataroot))
    frames: list[Frame] = []
    skipped: list[Skipped] = []
    split_by_frame: dict[str, str] = {}
    for scene in nusc.scene:
        split = split_of.get(scene["name"], "unofficial")
        if splits is not None and split not in splits:
            continue
        if scenes is not None and scene["name"] not in scenes:
            continue
        location = nusc.get("log", scene["log_token"])["location"]
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            token = sample["next"]
            frame, skip = _frame(nusc, root, sample, scene, location, cams, reference_sensor)
            if skip is not None:
                skipped.append(skip)
            else:
                assert frame is not None
                frames.append(frame)
                split_by_frame[frame.frame_id] = split
    return AdapterFrames(frames, skipped, split_of=split_by_frame)


def _frame(
    nusc: Any,
    root: Path,
    sample: dict[str, Any],
    scene: dict[str, Any],
    location: str,
    cams: tuple[str, ...],
    reference_sensor: str,
) -> tuple[Frame | None, Skipped | None]:
    fid = f"nuscenes/{sample['token']}"
    data = sample["data"]
    missing = [c for c in cams if c not in data]
    if missing:
        return None, Skipped(fid, "missing_camera", f"sample has no {missing}")
    ref_channel = reference_sensor if reference_sensor in data else cams[0]
    ref_sd = nusc.get("sample_data", data[ref_channel])
    ref_ego = nusc.get("ego_pose", ref_sd["ego_pose_token"])
    world_from_ref = transform(ref_ego["translation"], ref_ego["rotation"])
    problem = "bad quaternion or translation" if world_from_ref is None else pose_problem(world_from_ref)
    if world_from_ref is None or problem is not None:
        return None, Skipped(fid, "invalid_pose", f"ego pose {ref_sd['ego_pose_token']}: {problem}")
    ref_from_world = np.linalg.inv(world_from_ref)
    cameras = []
    for ch in cams:
        sd = nusc.get("sample_data", data[ch])
        path = root / sd["filename"]
        if not path.is_file():
            return None, Skipped(fid, "missing_image", f"{ch} image {path} does not exist")
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ego = nusc.get("ego_pose", sd["ego_pose_token"])
        ego_from_cam = transform(cs["translation"], cs["rotation"])
        world_from_ego = transform(ego["translation"], ego["rotation"])
        if ego_from_cam is None or world_from_ego is None or pose_problem(world_from_ego) is not None:
            return None, Skipped(fid, "invalid_pose", f"{ch}: bad calibration or ego pose")
        k = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
            return None, Skipped(fid, "invalid_calibration", f"{ch}: intrinsics {cs['camera_intrinsic']}")
        cameras.append(
            Camera(
                name=ch,
                image_path=str(path),
                intrinsics=k,
                cam_to_vehicle=ref_from_world @ world_from_ego @ ego_from_cam,
                width_px=int(sd["width"]),
                height_px=int(sd["height"]),
                timestamp_s=sd["timestamp"] * 1e-6,
            )
        )
    meta = {
        "sample_token": sample["token"],
        "scene_token": scene["token"],
        "scene": scene["name"],
        "reference_sensor": ref_channel,
    }
    return Frame(
        fid, "nuscenes", tuple(cameras), world_from_ref, sample["timestamp"] * 1e-6, scene["name"], location, meta
    ), None
