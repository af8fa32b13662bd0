"""Seeded generator of a short KITTI raw drive in the real on-disk format.

Uses the real calibration files, ``dataformat.txt``, ``timestamps.txt`` and the real
first OXTS packet of 2011_09_26_drive_0001 from ``shared/data/kitti/``; later packets
continue the drive at 10 m/s with a constant yaw rate (positions stepped geodesically
on WGS84 along the mid-step heading, so the heading is the direction of travel), with
small seeded roll/pitch. Images are smooth seeded 1242×375 PNGs (rectified size).
``missing_images`` / ``corrupt_packets`` leave out images / write NaN packets for the
failure-case tests, ``image_step`` writes every n-th image only (long drives, fewer
files); a split file in the OrienterNet/Shi et al. format is written too.

Usage: ``python tests/data/kitti/generate.py OUT_DIR [SHARED_DATA_DIR]``
"""

from __future__ import annotations

import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from pyproj import Geod

DATE = "2011_09_26"
DRIVE = "2011_09_26_drive_0001_sync"
SPEED_MPS = 10.0
YAW_RATE_RADPS = 0.1


def generate(
    out_dir: str | Path,
    shared_data: str | Path,
    num_frames: int = 12,
    missing_images: Sequence[int] = (),
    corrupt_packets: Sequence[int] = (),
    image_step: int = 1,
) -> Path:
    """Write ``OUT/<date>/...`` and ``OUT/split.txt``; returns OUT (the KITTI root)."""
    rng = np.random.default_rng(2011)
    src = Path(shared_data) / "kitti" / DATE
    root = Path(out_dir)
    drive = root / DATE / DRIVE
    (drive / "oxts" / "data").mkdir(parents=True, exist_ok=True)
    (drive / "image_02" / "data").mkdir(parents=True, exist_ok=True)
    for name in ("calib_cam_to_cam.txt", "calib_imu_to_velo.txt", "calib_velo_to_cam.txt"):
        shutil.copyfile(src / name, root / DATE / name)
    shutil.copyfile(src / DRIVE / "oxts" / "dataformat.txt", drive / "oxts" / "dataformat.txt")
    stamps = (src / DRIVE / "oxts" / "timestamps.txt").read_text().splitlines()[:num_frames]
    (drive / "oxts" / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    times = [float(s.split(":")[-1]) + 60 * float(s.split(":")[-2]) for s in stamps]
    first = (src / DRIVE / "oxts" / "data" / "0000000000.txt").read_text().split()
    pkt = np.array([float(v) for v in first])
    geod = Geod(ellps="WGS84")
    lines = [" ".join(first)]
    for k in range(1, num_frames):
        dt = times[k] - times[k - 1]
        prev = pkt.copy()
        mid_yaw = prev[5] + 0.5 * YAW_RATE_RADPS * dt
        lon, lat, _ = geod.fwd(prev[1], prev[0], 90.0 - np.rad2deg(mid_yaw), SPEED_MPS * dt)
        pkt = prev.copy()
        pkt[0], pkt[1] = lat, lon
        pkt[3], pkt[4] = rng.normal(0.0, 0.01), rng.normal(0.0, 0.01)  # roll, pitch (rad)
        pkt[5] = np.arctan2(np.sin(prev[5] + YAW_RATE_RADPS * dt), np.cos(prev[5] + YAW_RATE_RADPS * dt))
        pkt[8], pkt[22] = SPEED_MPS, YAW_RATE_RADPS  # vf, wu
        lines.append(" ".join(f"{v:.14g}" if i > 1 else f"{v:.12f}" for i, v in enumerate(pkt)))
    for k, line in enumerate(lines):
        if k in corrupt_packets:
            line = " ".join(["nan"] * 30)
        (drive / "oxts" / "data" / f"{k:010d}.txt").write_text(line + "\n")
    yy, xx = np.mgrid[0:375, 0:1242]
    for k in range(num_frames):
        if k in missing_images or k % image_step:
            continue
        phase = rng.uniform(0, 2 * np.pi, size=3)
        img = np.stack([127 + 100 * np.sin(xx / (40.0 + 10 * c) + yy / 60.0 + phase[c]) for c in range(3)], -1)
        cv2.imwrite(str(drive / "image_02" / "data" / f"{k:010d}.png"), img.astype(np.uint8))
    shifts = rng.uniform(-1, 1, size=(num_frames, 3))
    (root / "split.txt").write_text(
        "".join(f"{DATE}/{DRIVE}/{k:010d}.png {s[0]:.8g} {s[1]:.8g} {s[2]:.8g}\n" for k, s in enumerate(shifts))
    )
    return root


if __name__ == "__main__":
    here = Path(__file__).resolve()
    generate(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else here.parents[3] / ".." / "shared" / "data")
