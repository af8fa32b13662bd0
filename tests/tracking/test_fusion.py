"""GNSS every frame with a bias state, correlated measurements (inflation, covariance intersection,
echo), and the lost-and-found signal of the SE(2) filter, on synthetic drives with known noise."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
from uvilar.cli.main import build_parser

from uvilar.calibration import Calibration
from uvilar.geometry import compose, wrap_angle
from uvilar.tracking.filter import GnssBias, MotionNoise, SE2Filter, nees, nees_bounds
from uvilar.tracking.gnss import gnss_noise
from uvilar.tracking.measurement import measurement
from uvilar.tracking.run import CORRELATIONS, TrackConfig

MOTION = MotionNoise()
STEP = np.array([4.0, 0.0, 0.0])  # 8 m/s at 2 fps, straight east
DT = 0.5


def _odometry(rng: np.random.Generator) -> np.ndarray:
    q = MOTION.covariance(STEP, DT)
    return np.r_[STEP + rng.multivariate_normal(np.zeros(3), q), DT]


def test_gnss_every_frame_with_a_bias_state_removes_the_bias_along_the_road() -> None:
    """A receiver 2 m behind along the road (a constant bias) and a camera that sees only across it: the
    bias state learns the offset from the camera across the road and the pose along it stays
    consistent, while a filter fusing the fixes as unbiased keeps the offset."""
    bias_true = np.array([-2.0, 0.5, math.radians(1.0)])
    white = np.array([0.3, 0.3, math.radians(0.3)])
    r_cam = np.diag([5.0**2, 0.2**2, math.radians(0.5) ** 2])  # along-road weak, across-road strong
    errors: dict[str, list[float]] = {"bias state": [], "no bias state": []}
    for seed in range(20):
        rng = np.random.default_rng(seed)
        truth = np.array([0.0, 0.0, 0.0])
        filters = {
            "bias state": SE2Filter(truth, np.eye(3), MOTION, None, GnssBias(2.0, 60.0, math.radians(1.5), 30.0)),
            "no bias state": SE2Filter(truth, np.eye(3), MOTION, None),
        }
        first = truth + bias_true + rng.normal(0, white)
        filters["bias state"].reset_at(first, np.diag(white**2))
        filters["no bias state"].reset_at(first, np.diag(white**2 + 4.0))
        for _ in range(60):
            truth = compose(truth, STEP)
            odo = _odometry(rng)
            z_cam = truth + rng.multivariate_normal(np.zeros(3), r_cam)
            fix = truth + bias_true + rng.normal(0, white)
            for name, f in filters.items():
                f.predict(odo)
                f.update(z_cam, r_cam)
                f.update_gnss(fix, np.diag(white**2 + (0.0 if name == "bias state" else 4.0)))
        for name, f in filters.items():
            errors[name].append(float(f.x[0] - truth[0]))
    # the along-road (x) error: the bias state does no better along the road than the camera's
    # 5 m σ allows over 60 frames, but it is centred; without it the 2 m offset stays
    assert abs(np.mean(errors["no bias state"])) > 1.5
    assert abs(np.mean(errors["bias state"])) < abs(np.mean(errors["no bias state"])) / 2
    f = filters["bias state"]
    assert f.bias is not None and abs(f.bias[1] - bias_true[1]) < 0.3  # across the road it is seen


def test_independent_gnss_every_frame_is_consistent_and_averages_down() -> None:
    """Fixes with independent uniform ±2 m errors (the `fine` record, σ = 2/√3): after 40 frames the
    error has shrunk well below one fix's σ and the NEES mean lies in its χ² interval."""
    noise = gnss_noise({"name": "fine", "params": {}}, 2.0, 2.0)
    assert noise.bias is None and noise.sigma[0] == pytest.approx(2 / math.sqrt(3))
    values, final = [], []
    for seed in range(30):
        rng = np.random.default_rng(seed)
        truth = np.array([10.0, 5.0, 0.2])
        fix0 = compose(truth, rng.uniform([-2, -2, -math.radians(2)], [2, 2, math.radians(2)]))
        f = SE2Filter(fix0, noise.covariance(fix0), MOTION, gate_p=0.999)
        for _ in range(40):
            truth = compose(truth, STEP)
            f.predict(_odometry(rng))
            fix = compose(truth, rng.uniform([-2, -2, -math.radians(2)], [2, 2, math.radians(2)]))
            f.update_gnss(fix, noise.covariance(fix))
            e = truth - f.x
            e[2] = wrap_angle(e[2])
            values.append(nees(e, f.p))
        final.append(math.hypot(*(truth - f.x)[:2]))
    lo, hi = nees_bounds(len(values))
    assert lo * 0.8 < np.mean(values) < hi * 1.2  # frames of a drive are correlated: a looser yardstick
    assert np.median(final) < 0.6 * noise.sigma[0]


def test_the_drift_record_gives_a_bias_state_with_its_own_time_constant() -> None:
    noise = gnss_noise({"name": "drift", "params": {"bias_sigma_m": 3.0, "bias_tau_s": 90.0}}, 30.0, 10.0)
    assert noise.bias is not None and noise.bias.sigma_m == 3.0 and noise.bias.tau_s == 90.0
    assert noise.sigma[0] == pytest.approx(0.3)
    # a set whose priors were recorded, not drawn: a uniform draw over its search region
    assert gnss_noise({"name": "recorded", "params": {}}, 6.0, 3.0).sigma[0] == pytest.approx(6 / math.sqrt(3))


def test_covariance_intersection_does_not_grow_confident_on_a_repeatedmeasurement() -> None:
    """The same measurement fused 20 times: as independent the covariance shrinks 20-fold (wrong: it is
    one piece of evidence); by covariance intersection it never gets below the measurement's own."""
    r = np.diag([0.5**2, 0.5**2, math.radians(1.0) ** 2])
    z = np.array([1.0, 2.0, 0.1])
    naive = SE2Filter(z, r, MOTION, gate_p=None)
    ci = SE2Filter(z, r, MOTION, gate_p=None)
    for _ in range(20):
        naive.update(z, r)
        ci.update(z, r, intersect=True)
    assert np.trace(naive.p) < np.trace(r) / 15
    assert np.all(np.linalg.eigvalsh(ci.p - r * 0.999) >= -1e-12)


def test_inflation_and_echo_change_the_measurement_as_the_calibration_says() -> None:
    cal = Calibration(
        scale=(2.0, 1.0, 1.0),
        floor=(0.0, 0.1, 0.0),
        autocorrelation=(0.6, 0.0, 0.0),
        echo_gain=(0.25, 1.0, 0.5),
        echo_scale=(1.0, 1.0, 2.0),
        model_sha256="0" * 64,
    )
    pose, sigma = np.array([0.4, -0.2, 0.01]), np.array([0.5, 0.3, 0.02])
    z, s = measurement(TrackConfig(), cal, pose, sigma)
    np.testing.assert_allclose(z, pose)
    np.testing.assert_allclose(s, [1.0, math.hypot(0.3, 0.1), 0.02])
    z, s = measurement(TrackConfig(correlation="inflate"), cal, pose, sigma)
    assert s[0] == pytest.approx(1.0 * math.sqrt(1.6 / 0.4)) and s[1] == pytest.approx(math.hypot(0.3, 0.1))
    z, s = measurement(TrackConfig(correlation="echo"), cal, pose, sigma)
    np.testing.assert_allclose(z, [1.6, -0.2, 0.02])  # a model that moves a quarter of the way: ×4
    np.testing.assert_allclose(s, [4.0, math.hypot(0.3, 0.1), 0.08])
    blind = Calibration(echo_gain=(0.05, 1.0, 1.0), model_sha256="0" * 64)  # x: the crop's centre whatever the truth
    z, s = measurement(TrackConfig(correlation="echo"), blind, pose, sigma)
    assert z[0] == 0.0 and s[0] >= 100.0 and z[1] == pose[1] and s[1] == sigma[1]
    # echo-intersect: the same measurement (then fused by covariance intersection of what it sees)
    z2, s2 = measurement(TrackConfig(correlation="echo-intersect"), blind, pose, sigma)
    np.testing.assert_allclose(z2, z)
    np.testing.assert_allclose(s2, s)


def test_consecutive_gated_measurements_make_the_filter_lost_and_reset_at_the_fix() -> None:
    f = SE2Filter([0.0, 0.0, 0.0], np.diag([0.1, 0.1, 1e-4]), MOTION, gate_p=0.999, bias=GnssBias())
    far = np.array([30.0, 0.0, 0.0])
    for k in range(3):
        assert not f.update(far, np.diag([0.1, 0.1, 1e-4])).accepted
        assert f.rejected_in_a_row == k + 1
    fix = np.array([29.0, 1.0, 0.05])
    f.reset_at(fix, np.diag([0.09, 0.09, 1e-4]))
    assert f.rejected_in_a_row == 0
    np.testing.assert_allclose(f.x, fix)  # the bias estimate is 0: the pose is the fix
    assert f.p[0, 0] == pytest.approx(0.09 + 4.0)  # the fix's white noise plus the bias's
    assert f.update(far, np.diag([0.1, 0.1, 1e-4])).accepted  # and it takes the camera again


def test_odometry_error_priors_come_from_the_sets_odometry_record() -> None:
    from types import SimpleNamespace

    from uvilar.tracking.run import _odometry_errors

    record = {"odometry": {"name": "wheel_gyro", "params": {"speed_scale_sd": 0.02, "yaw_rate_bias_sd_rps": 0.003}}}
    got = _odometry_errors(SimpleNamespace(manifest=record))
    assert got.scale_sd == 0.02 and got.gyro_bias_sd_rps == 0.003
    assert _odometry_errors(SimpleNamespace(manifest={})).scale_sd == 0.01  # odometry of unknown origin
    f = SE2Filter([0.0, 0.0, 0.0], np.eye(3), MOTION, None, GnssBias(), got)
    assert f.state.size == 8 and f.odometry_error is not None and f.cov[6, 6] == pytest.approx(0.02**2)


def test_the_command_line_offers_every_correlation_model_the_tracker_has() -> None:
    """`uvilar track --correlation` lists its choices without importing the tracker (a fast --help);
    a model added to the tracker but not to the parser would be unreachable from the command line."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    track = sub.choices["track"]
    action = next(a for a in track._actions if "--correlation" in a.option_strings)
    assert action.choices is not None and set(action.choices) == set(CORRELATIONS)
    args = parser.parse_args(
        ["track", "--correlation", "split-intersect", "--checkpoint", "c.pt", "--data", "d", "--out", "o"]
    )
    assert args.correlation == "split-intersect"
