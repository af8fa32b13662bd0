"""Seeded generator of Argoverse 2 sensor-dataset logs in the real on-disk format, maps included.

Writes ``OUT/<split>/<log_id>/`` as the AV2 sensor dataset lays a log out::

    city_SE3_egovehicle.feather            timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m
    calibration/egovehicle_SE3_sensor.feather   sensor_name, qw, qx, qy, qz, tx_m, ty_m, tz_m
    calibration/intrinsics.feather         sensor_name, fx_px, fy_px, cx_px, cy_px, k1, k2, k3, height_px, width_px
    sensors/cameras/<ring camera>/<timestamp_ns>.jpg
    map/log_map_archive_<log_id>____PIT_city_<n>.json   lane_segments, drivable_areas, pedestrian_crossings
    map/<log_id>_ground_height_surface____PIT.npy, map/<log_id>___img_Sim2_city.json

The map (Pittsburgh city frame, metres): a 240 m three-lane road turned by ``rotation_deg`` (two lanes
one way, ``SOLID_WHITE`` edge, ``DASHED_WHITE`` between them, ``DOUBLE_SOLID_YELLOW`` centre, one lane
back with a ``NONE`` edge), 30 m lane segments, a cross street at 130 m (``is_intersection`` inside
the road), two drivable-area polygons and crosswalks either side of the crossing. Log ``train``
drives the first half and its archive holds the map up to 150 m; log ``val`` drives the second half
and its archive holds the map from 120 m on (the shared lane segments carry the same ids, as AV2's
archives of one city do). The ego drives the right lane at 10 m/s; poses are written at every LiDAR
(10 Hz) and camera timestamp, with seeded roll and pitch; the seven ring cameras are 1/16 of the real
resolution (front centre portrait), images are small seeded JPEGs at 10 Hz.

``frames`` sets the camera frames per log; ``without`` leaves out files for the failure-case tests
(``"poses"``, ``"intrinsics"``, ``"extrinsics"``, ``"images"``).

Usage: ``python tests/data/generate_av2.py OUT_DIR`` (the committed ``tests/data/av2/`` is ``generate(OUT)``).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.feather as feather

CITY = "PIT"
BASE_XY = np.array([2600.0, 1700.0])  # where the road starts, city frame
LANE_M = 3.6
ROAD_M = 240.0
SEGMENT_M = 30.0
CROSS_AT_M = 130.0
SPEED_MPS = 10.0
T0_NS = 315_967_376_000_000_000
RING = (
    ("ring_front_center", 0.0, (1.6, 0.0, 1.5)),
    ("ring_front_left", 45.0, (1.5, 0.5, 1.5)),
    ("ring_front_right", -45.0, (1.5, -0.5, 1.5)),
    ("ring_side_left", 90.0, (0.9, 0.8, 1.5)),
    ("ring_side_right", -90.0, (0.9, -0.8, 1.5)),
    ("ring_rear_left", 153.0, (-0.3, 0.6, 1.5)),
    ("ring_rear_right", -153.0, (-0.3, -0.6, 1.5)),
)
CV_TO_VEHICLE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
LOGS = {
    "train": ("0a5e3f12-9b4c-3d8e-a1f2-5c6d7e8f9a01", 20.0, (0.0, 150.0)),
    "val": ("0b6f4a23-ac5d-3e9f-b2a3-6d7e8f9a0b12", 160.0, (120.0, ROAD_M)),
}


def _rot(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(qw, qx, qy, qz) of a rotation matrix (qw ≥ 0)."""
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return w / n, x / n, y / n, z / n


def rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    return (
        np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    )


class _Road:
    def __init__(self, rotation_deg: float) -> None:
        self.rot = _rot(rotation_deg)
        self.heading = math.radians(rotation_deg)

    def city(self, u: float | np.ndarray, v: float | np.ndarray) -> np.ndarray:
        """Road coordinates (u along, v left) → city frame xy."""
        uv = np.stack(np.broadcast_arrays(np.asarray(u, dtype=float), np.asarray(v, dtype=float)), axis=-1)
        return np.asarray(BASE_XY + uv @ self.rot.T)

    def polyline(
        self, u0: float, u1: float, v0: float, v1: float, z: float = 0.0, n: int = 7
    ) -> list[dict[str, float]]:
        t = np.linspace(0.0, 1.0, n)
        xy = self.city(u0 + t * (u1 - u0), v0 + t * (v1 - v0))
        return [{"x": round(float(x), 4), "y": round(float(y), 4), "z": z} for x, y in xy]


def _lane(
    lid: int, left: list[dict[str, float]], right: list[dict[str, float]], lm: str, rm: str, inter: bool
) -> dict[str, object]:
    return {
        "id": lid,
        "is_intersection": inter,
        "lane_type": "VEHICLE",
        "left_lane_boundary": left,
        "left_lane_mark_type": lm,
        "left_neighbor_id": None,
        "predecessors": [],
        "right_lane_boundary": right,
        "right_lane_mark_type": rm,
        "right_neighbor_id": None,
        "successors": [],
    }


def map_archive(road: _Road, u_range: tuple[float, float]) -> dict[str, object]:
    """The vector map of the road between u_range (whole 30 m segments that overlap it)."""
    lanes: dict[str, object] = {}
    for k in range(int(ROAD_M // SEGMENT_M)):
        a, b = k * SEGMENT_M, (k + 1) * SEGMENT_M
        if b <= u_range[0] or a >= u_range[1]:
            continue
        # right lane (+u), left lane (+u), the lane back (−u)
        lanes[str(1000 + k)] = _lane(
            1000 + k,
            road.polyline(a, b, -LANE_M, -LANE_M),
            road.polyline(a, b, -2 * LANE_M, -2 * LANE_M),
            "DASHED_WHITE",
            "SOLID_WHITE",
            False,
        )
        lanes[str(2000 + k)] = _lane(
            2000 + k,
            road.polyline(a, b, 0.0, 0.0),
            road.polyline(a, b, -LANE_M, -LANE_M),
            "DOUBLE_SOLID_YELLOW",
            "DASHED_WHITE",
            False,
        )
        lanes[str(3000 + k)] = _lane(
            3000 + k,
            road.polyline(b, a, 0.0, 0.0),
            road.polyline(b, a, LANE_M, LANE_M),
            "DOUBLE_SOLID_YELLOW",
            "NONE",
            False,
        )
    drivable: dict[str, object] = {}
    crossings: dict[str, object] = {}
    halves = ((1, 0.0, CROSS_AT_M), (2, CROSS_AT_M, ROAD_M))
    for did, a, b in halves:
        if b <= u_range[0] or a >= u_range[1]:
            continue
        ring = road.city(
            np.array([a, b, b, a, a]),
            np.array([-2 * LANE_M - 1.0, -2 * LANE_M - 1.0, LANE_M + 1.0, LANE_M + 1.0, -2 * LANE_M - 1.0]),
        )
        drivable[str(did)] = {
            "id": did,
            "area_boundary": [{"x": round(float(x), 4), "y": round(float(y), 4), "z": 0.0} for x, y in ring],
        }
    if u_range[0] <= CROSS_AT_M <= u_range[1]:
        # the cross street: 8 m wide, 40 m either side, its lanes crossing the road flagged is_intersection
        c = CROSS_AT_M
        ring = road.city(np.array([c - 4, c + 4, c + 4, c - 4, c - 4]), np.array([-40.0, -40.0, 40.0, 40.0, -40.0]))
        drivable["3"] = {
            "id": 3,
            "area_boundary": [{"x": round(float(x), 4), "y": round(float(y), 4), "z": 0.0} for x, y in ring],
        }
        for j, (v0, v1) in enumerate(
            ((-40.0, -2 * LANE_M - 1.0), (-2 * LANE_M - 1.0, LANE_M + 1.0), (LANE_M + 1.0, 40.0))
        ):
            inter = j == 1
            lanes[str(4000 + j)] = _lane(
                4000 + j,
                road.polyline(c, c, v0, v1),
                road.polyline(c + 4, c + 4, v0, v1),
                "NONE" if inter else "DOUBLE_SOLID_YELLOW",
                "NONE",
                inter,
            )
            lanes[str(5000 + j)] = _lane(
                5000 + j,
                road.polyline(c, c, v1, v0),
                road.polyline(c - 4, c - 4, v1, v0),
                "NONE" if inter else "DOUBLE_SOLID_YELLOW",
                "NONE",
                inter,
            )
        for pid, (a, b) in ((1, (c - 9.0, c - 5.0)), (2, (c + 5.0, c + 9.0))):
            crossings[str(pid)] = {
                "id": pid,
                "edge1": road.polyline(a, a, -2 * LANE_M - 1.0, LANE_M + 1.0, n=2),
                "edge2": road.polyline(b, b, -2 * LANE_M - 1.0, LANE_M + 1.0, n=2),
            }
    return {"pedestrian_crossings": crossings, "lane_segments": lanes, "drivable_areas": drivable}


def _write_feather(path: Path, columns: dict[str, list[object]], types: dict[str, pa.DataType]) -> None:
    table = pa.table({k: pa.array(v, type=types.get(k, pa.float64())) for k, v in columns.items()})
    feather.write_feather(table, str(path), compression="lz4")


def _log(
    root: Path,
    split: str,
    log_id: str,
    u_start: float,
    u_range: tuple[float, float],
    road: _Road,
    frames: int,
    without: Sequence[str],
    rng: np.random.Generator,
) -> Path:
    log = root / split / log_id
    (log / "calibration").mkdir(parents=True, exist_ok=True)
    (log / "map").mkdir(parents=True, exist_ok=True)
    archive = map_archive(road, u_range)
    (log / "map" / f"log_map_archive_{log_id}____{CITY}_city_31785.json").write_text(json.dumps(archive, indent=1))
    np.save(log / "map" / f"{log_id}_ground_height_surface____{CITY}.npy", np.zeros((8, 8), dtype=np.float16))
    (log / "map" / f"{log_id}___img_Sim2_city.json").write_text(
        json.dumps({"R": [1.0, 0.0, 0.0, 1.0], "t": [-2500.0, -1600.0], "s": 3.3333333333333335})
    )
    # calibration: the ring cameras at 1/16 of the real resolution
    ext: dict[str, list[object]] = {k: [] for k in ("sensor_name", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")}
    intr: dict[str, list[object]] = {
        k: [] for k in ("sensor_name", "fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "k3", "height_px", "width_px")
    }
    for name, yaw_deg, pos in RING:
        r = rpy(0.0, math.radians(rng.uniform(-1.0, 1.0)), math.radians(yaw_deg)) @ CV_TO_VEHICLE
        q = quaternion(r)
        for key, val in zip(
            ("sensor_name", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"), (name, *q, *pos), strict=True
        ):
            ext[key].append(val)
        w, h = (96, 128) if name == "ring_front_center" else (128, 96)
        f = 1773.0 / 16 if name == "ring_front_center" else 1686.0 / 16
        for key, val in zip(
            intr,
            (name, f, f, w / 2 + rng.uniform(-0.5, 0.5), h / 2 + rng.uniform(-0.5, 0.5), -0.26, 0.09, -0.01, h, w),
            strict=True,
        ):
            intr[key].append(val)
    if "extrinsics" not in without:
        _write_feather(log / "calibration" / "egovehicle_SE3_sensor.feather", ext, {"sensor_name": pa.string()})
    if "intrinsics" not in without:
        _write_feather(
            log / "calibration" / "intrinsics.feather",
            intr,
            {"sensor_name": pa.string(), "height_px": pa.int64(), "width_px": pa.int64()},
        )
    # poses at every LiDAR sweep (10 Hz) and camera exposure; images at 10 Hz
    stamps = {T0_NS + k * 100_000_000 for k in range(frames)}
    cam_offsets = {name: 49_927_216 + 3_000_000 * i for i, (name, _, _) in enumerate(RING)}
    for k in range(frames):
        stamps.update(T0_NS + k * 100_000_000 + off for off in cam_offsets.values())
    pose: dict[str, list[object]] = {k: [] for k in ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")}
    for t in sorted(stamps):
        u = u_start + SPEED_MPS * (t - T0_NS) * 1e-9
        x, y = road.city(u, -1.5 * LANE_M)
        r = rpy(rng.normal(0, 0.004), rng.normal(0, 0.004), road.heading)
        for key, val in zip(pose, (t, *quaternion(r), float(x), float(y), 0.3 + rng.normal(0, 0.01)), strict=True):
            pose[key].append(val)
    if "poses" not in without:
        _write_feather(log / "city_SE3_egovehicle.feather", pose, {"timestamp_ns": pa.int64()})
    if "images" not in without:
        for name, _, _ in RING:
            folder = log / "sensors" / "cameras" / name
            folder.mkdir(parents=True, exist_ok=True)
            h, w = (128, 96) if name == "ring_front_center" else (96, 128)
            yy, xx = np.mgrid[0:h, 0:w]
            for k in range(frames):
                phase = rng.uniform(0, 2 * np.pi, size=3)
                img = np.stack([127 + 90 * np.sin(xx / (9.0 + 3 * c) + yy / 14.0 + phase[c]) for c in range(3)], -1)
                ok, buf = cv2.imencode(".jpg", img.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 70])
                assert ok
                (folder / f"{T0_NS + k * 100_000_000 + cam_offsets[name]}.jpg").write_bytes(buf.tobytes())
    return log


def generate(
    out_dir: str | Path, *, frames: int = 6, rotation_deg: float = 17.0, seed: int = 0, without: Sequence[str] = ()
) -> Path:
    """Write the ``train`` and ``val`` logs under ``OUT/`` (the AV2 sensor root); returns OUT."""
    root = Path(out_dir)
    rng = np.random.default_rng(seed)
    road = _Road(rotation_deg)
    for split, (log_id, u_start, u_range) in LOGS.items():
        _log(root, split, log_id, u_start, u_range, road, frames, without, rng)
    return root


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    print(generate(sys.argv[1]))
