"""Seeded generator of a tiny nuScenes dataset in the real v1.0-mini table schema.

The first sample is the real first keyframe of scene-0061 (real six images, real
calibration and ego pose from ``shared/data/nuscenes/demo_sample.json``); later samples
drive on along the real heading at 8 m/s, reusing the real calibration and images. A
second scene (named after a ``mini_val`` scene) holds the failure cases: a sample
whose CAM_FRONT image is missing, one with an invalid (zero) ego quaternion and one
2 km away from the first (outside a test store). The map record points at the real
onenorth semantic prior (symlinked), as the devkit requires the file to exist.

Usage: ``python tests/data/nuscenes/generate.py OUT_DIR [SHARED_DATA_DIR]``
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

VERSION = "v1.0-mini"
MAP_FILE = "maps/53992ee3023e5494b90c316c183be829.png"
CHANNELS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
SPEED_MPS = 8.0
SAMPLE_DT_S = 0.5


def token(*parts: object) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def quaternion_wxyz(r: np.ndarray) -> list[float]:
    """Rotation matrix → unit quaternion (w, x, y, z), Shepperd's method."""
    r = np.asarray(r, dtype=np.float64)
    u, _, vt = np.linalg.svd(r)  # re-orthonormalize the float32-rounded matrices
    r = u @ vt
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    qa = np.asarray(q)
    if qa[0] < 0:
        qa = -qa
    return (qa / np.linalg.norm(qa)).tolist()


def generate(out_dir: str | Path, shared_data: str | Path) -> Path:
    """Write the dataset under ``out_dir`` (the devkit's dataroot); returns it."""
    rng = np.random.default_rng(4)
    root = Path(out_dir)
    shared = Path(shared_data) / "nuscenes"
    demo = json.loads((shared / "demo_sample.json").read_text())
    tables: dict[str, list[dict[str, Any]]] = {
        k: []
        for k in (
            "category",
            "attribute",
            "visibility",
            "instance",
            "sensor",
            "calibrated_sensor",
            "ego_pose",
            "log",
            "scene",
            "sample",
            "sample_data",
            "sample_annotation",
            "map",
        )
    }
    tables["category"].append({"token": token("cat"), "name": "vehicle.car", "description": "car"})
    tables["visibility"].append({"token": "1", "level": "v0-40", "description": "visibility 0-40%"})
    (root / VERSION).mkdir(parents=True, exist_ok=True)
    (root / "maps").mkdir(exist_ok=True)
    link = root / MAP_FILE
    if not link.exists():
        link.symlink_to((shared / MAP_FILE).resolve())

    calib: dict[str, str] = {}
    for ch in (*CHANNELS, "LIDAR_TOP"):
        sensor = token("sensor", ch)
        tables["sensor"].append(
            {"token": sensor, "channel": ch, "modality": "lidar" if ch == "LIDAR_TOP" else "camera"}
        )
        if ch == "LIDAR_TOP":
            tr, rot, k = [0.94, 0.0, 1.84], [0.7071, 0.0, 0.0, -0.7071], []
        else:
            c2e = np.asarray(demo["cameras"][ch]["cam2ego"])
            tr, rot, k = c2e[:3, 3].tolist(), quaternion_wxyz(c2e[:3, :3]), demo["cameras"][ch]["intrinsics"]
        calib[ch] = token("calib", ch)
        tables["calibrated_sensor"].append(
            {"token": calib[ch], "sensor_token": sensor, "translation": tr, "rotation": rot, "camera_intrinsic": k}
        )

    ego0 = np.asarray(demo["ego2global"])
    heading = ego0[:2, 0] / np.linalg.norm(ego0[:2, 0])
    t0_us = round(demo["timestamp_s"] * 1e6)
    cam_dt_us = {ch: round(demo["cameras"][ch]["timestamp_s"] * 1e6) - t0_us for ch in CHANNELS}
    image_dir = {ch: Path(demo["cameras"][ch]["file"]).name for ch in CHANNELS}
    for ch in CHANNELS:
        (root / "samples" / ch).mkdir(parents=True, exist_ok=True)
        dst = root / "samples" / ch / image_dir[ch]
        if not dst.exists():
            dst.symlink_to((shared / demo["cameras"][ch]["file"]).resolve())

    def ego_pose(t_us: int, offset_m: float, extra: np.ndarray | None = None, quat: list[float] | None = None) -> str:
        d = offset_m + SPEED_MPS * (t_us - t0_us) * 1e-6
        xyz = ego0[:3, 3] + np.r_[heading * d, 0.0] + (0 if extra is None else extra)
        tok = token("ego", t_us, offset_m, quat)
        tables["ego_pose"].append(
            {
                "token": tok,
                "timestamp": t_us,
                "translation": xyz.tolist(),
                "rotation": quat if quat is not None else quaternion_wxyz(ego0[:3, :3]),
            }
        )
        return tok

    log = token("log")
    tables["log"].append(
        {
            "token": log,
            "logfile": "n015-2018-07-24-11-22-45+0800",
            "vehicle": "n015",
            "date_captured": "2018-07-24",
            "location": "singapore-onenorth",
        }
    )
    tables["map"].append(
        {"token": token("map"), "log_tokens": [log], "category": "semantic_prior", "filename": MAP_FILE}
    )

    # scene name, number of samples, distance of the first sample from the demo pose
    scenes = [("scene-0061", 4, 0.0), ("scene-0916", 4, 60.0)]
    for scene_name, n, offset in scenes:
        scene_tok = token("scene", scene_name)
        sample_toks = [token("sample", scene_name, i) for i in range(n)]
        if scene_name == "scene-0061":
            sample_toks[0] = demo["sample_token"]
        for i, stok in enumerate(sample_toks):
            t_us = t0_us + int(i * SAMPLE_DT_S * 1e6)
            extra, quat = None, None
            if scene_name == "scene-0916" and i == 3:
                extra = np.array([2000.0, 0.0, 0.0])  # far outside the onenorth test store
            tables["sample"].append(
                {
                    "token": stok,
                    "timestamp": t_us,
                    "scene_token": scene_tok,
                    "prev": sample_toks[i - 1] if i else "",
                    "next": sample_toks[i + 1] if i + 1 < n else "",
                }
            )
            for ch in (*CHANNELS, "LIDAR_TOP"):
                dt = 0 if ch == "LIDAR_TOP" else cam_dt_us[ch]
                if scene_name == "scene-0916" and i == 2 and ch == "LIDAR_TOP":
                    quat = [0.0, 0.0, 0.0, 0.0]  # a corrupted ego pose record
                sd_tok = (
                    demo["cameras"][ch]["sample_data_token"]
                    if (i == 0 and scene_name == "scene-0061" and ch != "LIDAR_TOP")
                    else token("sd", stok, ch)
                )
                if ch == "LIDAR_TOP":
                    filename = f"samples/LIDAR_TOP/{stok}.pcd.bin"
                elif scene_name == "scene-0916" and i == 1 and ch == "CAM_FRONT":
                    filename = f"samples/CAM_FRONT/missing_{stok}.jpg"  # never written
                else:
                    filename = f"samples/{ch}/{image_dir[ch]}"
                tables["sample_data"].append(
                    {
                        "token": sd_tok,
                        "sample_token": stok,
                        "ego_pose_token": ego_pose(t_us + dt, offset, extra, quat if ch == "LIDAR_TOP" else None),
                        "calibrated_sensor_token": calib[ch],
                        "timestamp": t_us + dt,
                        "fileformat": "pcd" if ch == "LIDAR_TOP" else "jpg",
                        "is_key_frame": True,
                        "height": 0 if ch == "LIDAR_TOP" else 900,
                        "width": 0 if ch == "LIDAR_TOP" else 1600,
                        "filename": filename,
                        "prev": "",
                        "next": "",
                    }
                )
        tables["scene"].append(
            {
                "token": scene_tok,
                "log_token": log,
                "nbr_samples": n,
                "first_sample_token": sample_toks[0],
                "last_sample_token": sample_toks[-1],
                "name": scene_name,
                "description": f"generated, seed 4, {rng.integers(1000)}",
            }
        )
    for name, rows in tables.items():
        (root / VERSION / f"{name}.json").write_text(json.dumps(rows, indent=0))
    return root


if __name__ == "__main__":
    here = Path(__file__).resolve()
    generate(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else here.parents[3] / ".." / "shared" / "data")
