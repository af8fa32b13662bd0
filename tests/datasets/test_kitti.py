"""KITTI raw: real calibration + real/generated OXTS, cross-checked against the devkit's formulas."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from pyproj import Proj, Transformer

from uvilar.datasets.kitti import kitti_frames, parse_split_file
from uvilar.errors import UvilarError

from .conftest import UTM32

DRIVE = "2011_09_26_drive_0001_sync"
LOCAL_TM = "+proj=tmerc +lat_0=49.015003823272 +lon_0=8.4342971002335 +k=1 +ellps=WGS84 +units=m +no_defs"


def devkit_poses(packets: list[np.ndarray]) -> list[np.ndarray]:
    """The KITTI raw devkit's convertOxtsToPose.m, transcribed independently."""
    er = 6378137.0
    scale = np.cos(packets[0][0] * np.pi / 180.0)
    poses, t0_inv = [], None
    for p in packets:
        lat, lon, alt, rx, ry, rz = p[:6]
        t = np.array([scale * lon * np.pi * er / 180, scale * er * np.log(np.tan((90 + lat) * np.pi / 360)), alt])
        rx_m = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
        ry_m = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
        rz_m = np.array([[np.cos(rz), -np.sin(rz), 0], [np.sin(rz), np.cos(rz), 0], [0, 0, 1]])
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rz_m @ ry_m @ rx_m, t
        t0_inv = np.linalg.inv(m) if t0_inv is None else t0_inv
        poses.append(t0_inv @ m)
    return poses


def pykitti_cam2_from_imu(date_dir: Path) -> np.ndarray:
    """pykitti's chain: T_cam2_imu = T2 · R_rect_00 · T_cam0_velo · T_velo_imu (T2: x offset only)."""

    def read(name: str) -> dict[str, np.ndarray]:
        out = {}
        for line in (date_dir / name).read_text().splitlines():
            k, _, v = line.partition(":")
            try:
                out[k] = np.array(v.split(), dtype=float)
            except ValueError:
                pass
        return out

    cam, velo, imu = read("calib_cam_to_cam.txt"), read("calib_velo_to_cam.txt"), read("calib_imu_to_velo.txt")

    def rt(r: np.ndarray, t: np.ndarray) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r.reshape(3, 3), t
        return m

    p2 = cam["P_rect_02"].reshape(3, 4)
    t2 = np.eye(4)
    t2[0, 3] = p2[0, 3] / p2[0, 0]
    return t2 @ rt(cam["R_rect_00"], np.zeros(3)) @ rt(velo["R"], velo["T"]) @ rt(imu["R"], imu["T"])


@pytest.fixture(scope="module")
def packets(kitti_root: Path) -> dict[int, np.ndarray]:
    out = {}
    for p in sorted((kitti_root / "2011_09_26" / DRIVE / "oxts" / "data").glob("*.txt")):
        vals = np.array(p.read_text().split(), dtype=float)
        if np.all(np.isfinite(vals)):
            out[int(p.stem)] = vals
    return out


def test_poses_match_the_devkit_formulas(kitti_long_root: Path) -> None:
    read = kitti_frames(kitti_long_root, LOCAL_TM)
    frames, skipped = read.frames, read.skipped
    assert len(frames) == 11 and {s.reason for s in skipped} == {"missing_image"}
    packets = {
        int(p.stem): np.array(p.read_text().split(), dtype=float)
        for p in (kitti_long_root / "2011_09_26" / DRIVE / "oxts" / "data").glob("*.txt")
    }
    by_index = {f.meta["index"]: f for f in frames}
    idx = sorted(by_index)
    ours0 = np.linalg.inv(by_index[idx[0]].vehicle_to_world)
    ref = dict(zip(idx, devkit_poses([packets[i] for i in idx]), strict=True))
    for i in idx:
        rel = ours0 @ by_index[i].vehicle_to_world
        dist = np.linalg.norm(ref[i][:3, 3])
        # the devkit's scaled spherical Mercator differs from the ellipsoid by < 0.3 %
        assert np.linalg.norm(rel[:3, 3] - ref[i][:3, 3]) <= 0.003 * dist + 0.01
        np.testing.assert_allclose(rel[:3, :3], ref[i][:3, :3], atol=2e-5)
    assert np.linalg.norm(ref[idx[-1]][:3, 3]) > 90  # the drive is long enough to test anything


def test_positions_and_headings_in_utm(kitti_root: Path, packets: dict[int, np.ndarray]) -> None:
    frames = kitti_frames(kitti_root, UTM32).frames
    to_utm = Transformer.from_crs("EPSG:4326", UTM32, always_xy=True)
    factors = Proj(UTM32)
    for f in frames:
        p = packets[f.meta["index"]]
        np.testing.assert_allclose(f.pose[:2], to_utm.transform(p[1], p[0]), atol=1e-6)
    f0 = frames[0]
    # UTM grid north is not true north here: west of the central meridian (9° E) grid north
    # lies west of true north, so grid headings (CCW from grid east) read smaller by |γ|
    conv = np.deg2rad(factors.get_factors(packets[0][1], packets[0][0]).meridian_convergence)
    assert conv < -5e-3
    assert abs(f0.pose[2] - (packets[0][5] - abs(conv))) < 1e-5
    # the generated car drives along its heading: displacement direction = mean heading
    for a, b in itertools.pairwise(frames):
        if b.meta["index"] != a.meta["index"] + 1:
            continue
        d = b.pose[:2] - a.pose[:2]
        mean_yaw = np.angle(np.exp(1j * a.pose[2]) + np.exp(1j * b.pose[2]))
        assert abs(np.arctan2(d[1], d[0]) - mean_yaw) < 2e-4


def test_camera2_follows_the_calibration_chain(kitti_root: Path) -> None:
    frames = kitti_frames(kitti_root, UTM32).frames
    cam = frames[0].cameras[0]
    ref = pykitti_cam2_from_imu(kitti_root / "2011_09_26")
    ours = np.linalg.inv(cam.cam_to_vehicle)
    np.testing.assert_allclose(ours[:3, :3], ref[:3, :3], atol=1e-9)
    # pykitti keeps only the x offset of P_rect_02; ours solves K⁻¹·P[:, 3] (a few mm more)
    assert np.linalg.norm(ours[:3, 3] - ref[:3, 3]) < 0.005
    np.testing.assert_allclose(cam.intrinsics, [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    assert (cam.width_px, cam.height_px) == (1242, 375)
    # the camera sits ~1.1 m ahead of and ~0.7 m above the IMU, looking forward
    assert 1.0 < cam.cam_to_vehicle[0, 3] < 1.2 and 0.6 < cam.cam_to_vehicle[2, 3] < 0.8
    assert cam.cam_to_vehicle[0, 2] > 0.999


def test_missing_images_and_corrupt_packets_are_skipped(kitti_root: Path) -> None:
    read = kitti_frames(kitti_root, UTM32)
    frames, skipped = read.frames, read.skipped
    assert len(frames) == 10
    reasons = {s.frame_id: (s.reason, s.detail) for s in skipped}
    assert reasons[f"kitti/{DRIVE}/0000000007"][0] == "missing_image"
    assert "0000000007.png does not exist" in reasons[f"kitti/{DRIVE}/0000000007"][1]
    assert reasons[f"kitti/{DRIVE}/0000000009"] == ("invalid_pose", reasons[f"kitti/{DRIVE}/0000000009"][1])
    assert "not a valid OXTS packet" in reasons[f"kitti/{DRIVE}/0000000009"][1]


def test_split_file_gives_orienternet_priors(kitti_root: Path) -> None:
    read = kitti_frames(kitti_root, UTM32, split_file=kitti_root / "split.txt")
    frames, priors = read.frames, read.priors
    assert priors is not None
    entries = {i: s for _, _, i, s in parse_split_file(kitti_root / "split.txt")}
    cam2_from_imu = pykitti_cam2_from_imu(kitti_root / "2011_09_26")
    for f in frames:
        shift = entries[f.meta["index"]]
        # OrienterNet: xy_init = xy_gt + R(camera yaw) · shift[:2] · max_init_error (20 m)
        world_cam = f.vehicle_to_world @ np.linalg.inv(cam2_from_imu)
        yaw_cam = np.arctan2(world_cam[1, 2], world_cam[0, 2])
        c, s = np.cos(yaw_cam), np.sin(yaw_cam)
        expected = f.pose[:2] + 20.0 * np.array([c * shift[0] - s * shift[1], s * shift[0] + c * shift[1]])
        np.testing.assert_allclose(priors[f.frame_id][:2], expected, atol=1e-3)
        d_yaw = np.angle(np.exp(1j * (priors[f.frame_id][2] - f.pose[2])))
        assert d_yaw == pytest.approx(np.deg2rad(10.0) * shift[2], abs=1e-9)


def test_bad_inputs_name_the_fix(kitti_root: Path, tmp_path: Path) -> None:
    with pytest.raises(UvilarError, match="drive\\(s\\) \\['nope'\\] not found"):
        kitti_frames(kitti_root, UTM32, drives=["nope"])
    bad = tmp_path / "split.txt"
    bad.write_text("2011_09_26/x.png 1 2\n")
    with pytest.raises(UvilarError, match=r"split\.txt:1: expected"):
        kitti_frames(kitti_root, UTM32, split_file=bad)
    with pytest.raises(UvilarError, match=r"KITTI root .* does not exist"):
        kitti_frames(tmp_path / "missing", UTM32)


def test_frames_carry_the_oxts_forward_speed_and_yaw_rate_for_odometry(
    kitti_root: Path, packets: dict[int, np.ndarray]
) -> None:
    from uvilar.datasets.odometry import SPEED_KEY, YAW_RATE_KEY, OdometryNoise, sequence_odometry

    frames = kitti_frames(kitti_root, crs=UTM32).frames
    assert frames
    for f in frames:
        pkt = packets[f.meta["index"]]
        assert f.meta[SPEED_KEY] == pkt[8] and f.meta[YAW_RATE_KEY] == pkt[22]  # vf, wu
    odo, sources = sequence_odometry(frames, OdometryNoise(), seed=0, strict=False)
    assert sources["rates"] >= 1 and sources["poses"] == 0
    by_time = sorted(range(len(frames)), key=lambda i: frames[i].timestamp_s)
    a, b = by_time[0], by_time[1]
    dt = frames[b].timestamp_s - frames[a].timestamp_s
    expected = 0.5 * (frames[a].meta[SPEED_KEY] + frames[b].meta[SPEED_KEY]) * dt
    assert odo[a] is None and odo[b][0] == pytest.approx(expected, rel=1e-3, abs=1e-6)
