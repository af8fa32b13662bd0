"""Users' own data: CSV / JSON tables → frames in the store CRS."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from pyproj import Transformer

from uvilar.datasets.custom import custom_frames
from uvilar.errors import UvilarError

from .conftest import UTM32

HEADER = (
    "frame_id,camera,image_path,fx,fy,cx,cy,cam_x_m,cam_z_m,cam_pitch_deg,lat_deg,lon_deg,heading_deg,timestamp_s\n"
)


@pytest.fixture()
def table_dir(tmp_path: Path) -> Path:
    for name in ("a.jpg", "b.jpg", "c.jpg"):
        cv2.imwrite(str(tmp_path / name), np.full((120, 160, 3), 90, np.uint8))
    return tmp_path


def test_csv_rows_become_multi_camera_frames(table_dir: Path) -> None:
    (table_dir / "frames.csv").write_text(
        HEADER
        + "f1,front,a.jpg,200,200,79.5,59.5,1.5,1.4,0,49.015,8.4343,0,10.0\n"
        + "f1,rear,b.jpg,200,200,79.5,59.5,-0.5,1.4,0,49.015,8.4343,0,10.0\n"
        + "f2,front,c.jpg,200,200,79.5,59.5,1.5,1.4,10,49.0151,8.4343,90,10.1\n"
    )
    read = custom_frames(table_dir / "frames.csv", UTM32)
    frames, skipped = read.frames, read.skipped
    assert skipped == [] and [len(f.cameras) for f in frames] == [2, 1]
    f1, f2 = frames
    x, y = Transformer.from_crs("EPSG:4326", UTM32, always_xy=True).transform(8.4343, 49.015)
    np.testing.assert_allclose(f1.pose[:2], (x, y), atol=1e-6)
    # compass heading 0 (north) is yaw ≈ 90° (minus UTM convergence, ~0.43° here); 90 (east) is ≈ 0°
    assert f1.pose[2] == pytest.approx(np.pi / 2 - np.deg2rad(0.427), abs=1e-3)
    assert f2.pose[2] == pytest.approx(-np.deg2rad(0.427), abs=1e-3)
    front = f1.cameras[0]
    assert (front.width_px, front.height_px) == (160, 120)  # read from the image
    # a level forward camera: optical axis (OpenCV z) along vehicle +x, image down along −z
    np.testing.assert_allclose(front.cam_to_vehicle[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(front.cam_to_vehicle[:3, 1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(front.cam_to_vehicle[:3, 3], [1.5, 0, 1.4])
    # pitched down by 10°: the optical axis dips below the horizon
    axis = f2.cameras[0].cam_to_vehicle[:3, 2]
    assert axis[2] == pytest.approx(-np.sin(np.deg2rad(10)), abs=1e-9)


def test_json_with_matrices_and_store_coordinates(table_dir: Path) -> None:
    rows = [
        {
            "frame_id": "k",
            "image_path": str(table_dir / "a.jpg"),
            "intrinsics": [[100, 0, 80], [0, 100, 60], [0, 0, 1]],
            "cam_to_vehicle": np.eye(4).tolist(),
            "x_m": 458600.0,
            "y_m": 5429200.0,
            "yaw_deg": 30.0,
            "width_px": 160,
            "height_px": 120,
            "location": "karlsruhe",
            "sequence": "drive7",
        }
    ]
    (table_dir / "frames.json").write_text(json.dumps(rows))
    frames = custom_frames(table_dir / "frames.json", UTM32).frames
    np.testing.assert_allclose(frames[0].pose, [458600.0, 5429200.0, np.deg2rad(30.0)])
    assert frames[0].location == "karlsruhe" and frames[0].sequence == "drive7"


def test_bad_rows_are_skipped_with_reasons(table_dir: Path) -> None:
    (table_dir / "frames.csv").write_text(
        HEADER
        + "m,front,missing.jpg,200,200,79.5,59.5,0,0,0,49.0,8.4,0,1\n"
        + "n,front,a.jpg,200,200,79.5,59.5,0,0,0,,,0,1\n"
        + "o,front,a.jpg,200,,79.5,59.5,0,0,0,49.0,8.4,0,1\n"
    )
    read = custom_frames(table_dir / "frames.csv", UTM32)
    frames, skipped = read.frames, read.skipped
    assert frames == []
    assert [(s.frame_id, s.reason) for s in skipped] == [
        ("custom/m", "missing_image"),
        ("custom/n", "missing_value"),
        ("custom/o", "missing_value"),
    ]
    assert "row 2: no lat_deg/lon_deg or x_m/y_m" in skipped[1].detail and "no fy" in skipped[2].detail


def test_unknown_columns_and_formats_are_errors(table_dir: Path) -> None:
    (table_dir / "t.csv").write_text("image_path,heading\nx.jpg,3\n")
    with pytest.raises(UvilarError, match=r"unknown column\(s\) \['heading'\]; valid:"):
        custom_frames(table_dir / "t.csv", UTM32)
    (table_dir / "t.txt").write_text("")
    with pytest.raises(UvilarError, match=r"must be \.csv, \.json or \.jsonl"):
        custom_frames(table_dir / "t.txt", UTM32)


def test_optional_speed_and_yaw_rate_columns_become_odometry_rates(table_dir: Path) -> None:
    from uvilar.datasets.odometry import SPEED_KEY, YAW_RATE_KEY, OdometryNoise, sequence_odometry

    rows = "".join(
        f"f{k},cam0,a.jpg,100,100,80,60,1.5,1.6,0,49.01,{8.43 + 1e-4 * k},90,{k * 0.5},{4.0 + k},0.01\n"
        for k in range(3)
    )
    (table_dir / "frames.csv").write_text(HEADER.rstrip("\n") + ",speed_mps,yaw_rate_rps\n" + rows)
    read = custom_frames(table_dir / "frames.csv", UTM32)
    frames, skipped = read.frames, read.skipped
    assert not skipped and [f.meta[SPEED_KEY] for f in frames] == [4.0, 5.0, 6.0]
    assert all(f.meta[YAW_RATE_KEY] == 0.01 for f in frames)
    odo, sources = sequence_odometry(frames, OdometryNoise(), seed=0)
    assert sources["rates"] == 1 and odo[1][0] == pytest.approx(4.5 * 0.5, rel=1e-4)
    (table_dir / "bad.csv").write_text(
        HEADER.rstrip("\n") + ",speed_mps,yaw_rate_rps\n" + rows.replace(",4.0,", ",fast,", 1)
    )
    read = custom_frames(table_dir / "bad.csv", UTM32)
    frames, skipped = read.frames, read.skipped
    assert [s.reason for s in skipped] == ["invalid_odometry"] and len(frames) == 2
