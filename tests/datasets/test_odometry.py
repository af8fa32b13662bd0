"""Odometry between frames: integration against the true motion, the noise model, measured rates, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uvilar.datasets.frames import Frame
from uvilar.datasets.odometry import (
    SPEED_KEY,
    YAW_RATE_KEY,
    OdometryNoise,
    integrate_arc,
    rates_from_poses,
    sequence_odometry,
)
from uvilar.errors import UvilarError
from uvilar.geometry import compose, pose_to_se3, relative

ZERO = OdometryNoise(0.0, 0.0, 0.0, 0.0)


def _frames(poses: np.ndarray, times: np.ndarray, seq: str = "d0", meta: list[dict] | None = None) -> list[Frame]:
    return [
        Frame(f"{seq}/{k}", "sim", (), pose_to_se3(p), float(t), seq, "x", (meta or [{}] * len(poses))[k])
        for k, (p, t) in enumerate(zip(poses, times, strict=True))
    ]


def _curve(n: int = 12, dt: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A drive along arcs of changing curvature, 10 m/s."""
    pose, out = np.array([10.0, -3.0, 0.4]), []
    for k in range(n):
        out.append(pose.copy())
        w = math.radians(8.0) * math.sin(k / 3)
        pose = compose(pose, integrate_arc(np.array([10.0]), np.array([w]), np.array([dt]))[0])
    return np.array(out), np.arange(n) * dt + 100.0


def test_noise_free_odometry_integrates_to_the_true_relative_motion() -> None:
    poses, t = _curve()
    odo, sources = sequence_odometry(_frames(poses, t), ZERO, seed=0)
    assert odo[0] is None and sources["poses"] == 1
    for k in range(1, len(poses)):
        assert np.allclose(odo[k][:3], relative(poses[k - 1], poses[k]), atol=1e-9) and odo[k][3] == 0.5
    # chaining the odometry from the first pose re-draws the drive
    pose = poses[0]
    for k in range(1, len(poses)):
        pose = compose(pose, odo[k][:3])
    assert np.allclose(pose, poses[-1], atol=1e-6)


def test_the_noise_model_biases_each_drive_and_is_seeded() -> None:
    poses, t = _curve(40)
    noise = OdometryNoise(speed_scale_sd=0.02, speed_sd_mps=0.05, yaw_rate_bias_sd_rps=0.003, yaw_rate_sd_rps=0.004)
    a, _ = sequence_odometry(_frames(poses, t), noise, seed=3)
    b, _ = sequence_odometry(_frames(poses, t), noise, seed=3)
    c, _ = sequence_odometry(_frames(poses, t), noise, seed=4)
    assert all(np.array_equal(x, y) for x, y in zip(a[1:], b[1:], strict=True))
    assert not np.allclose(a[5], c[5])
    true = np.array([relative(poses[k - 1], poses[k]) for k in range(1, len(poses))])
    got = np.array(a[1:])[:, :3]
    err = got - true
    # per-interval errors of the size of the noise model (0.5 s at 10 m/s: ~0.1 m, ~0.003 rad)
    assert 0 < np.abs(err[:, 0]).max() < 0.5 and 0 < np.abs(err[:, 2]).max() < 0.02
    v, w = rates_from_poses(poses, np.diff(t))  # the drive's own speed and turn rates
    assert np.allclose(v, 10.0, atol=1e-6) and np.allclose(w, np.diff(poses[:, 2]) / 0.5, atol=1e-9)


def test_measured_rates_are_integrated_as_recorded() -> None:
    poses, t = _curve(5, dt=0.1)
    meta = [{SPEED_KEY: 5.0, YAW_RATE_KEY: 0.1}] * 5
    odo, sources = sequence_odometry(_frames(poses, t, meta=meta), OdometryNoise(), seed=0)
    assert sources == {"rates": 1, "poses": 0, "unordered": 0}
    expected = integrate_arc(np.array([5.0]), np.array([0.1]), np.array([0.1]))[0]
    assert np.allclose(odo[2][:3], expected) and odo[2][0] == pytest.approx(0.5, abs=1e-3)


def test_non_increasing_timestamps_are_an_error_or_no_odometry() -> None:
    poses, t = _curve(4)
    t[2] = t[1]
    with pytest.raises(UvilarError, match="not after the previous frame"):
        sequence_odometry(_frames(poses, t), ZERO, seed=0)
    odo, sources = sequence_odometry(_frames(poses, t), ZERO, seed=0, strict=False)
    assert all(o is None for o in odo) and sources["unordered"] == 1
    meta = [{SPEED_KEY: float("nan"), YAW_RATE_KEY: 0.0}] + [{SPEED_KEY: 1.0, YAW_RATE_KEY: 0.0}] * 3
    with pytest.raises(UvilarError, match="non-finite odometry rates"):
        sequence_odometry(_frames(poses, np.arange(4.0), meta=meta), ZERO, seed=0)
    with pytest.raises(UvilarError, match="speed_sd_mps"):
        OdometryNoise(speed_sd_mps=-1.0)
    with pytest.raises(UvilarError, match="unknown odometry noise"):
        OdometryNoise.from_dict({"speed_sd": 1.0})
