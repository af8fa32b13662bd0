"""Split covariance intersection (``SE2Filter.update(..., dependent=R_d)``, ``--correlation split-intersect``):
a measurement's covariance R = R_d + R_i, R_d possibly correlated with what the filter learnt from earlier
measurements, R_i independent; the filter tracks its own split P = P_d + P_i. The limits are the plain
Kalman update (R_d = 0) and covariance intersection (R_d = R with nothing in the prediction known to be
independent), and on a sequence with a known shared + white measurement error it is consistent where the
Kalman update is over-confident and covariance intersection under-confident."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from uvilar.calibration import Calibration
from uvilar.errors import UvilarError
from uvilar.geometry import compose, relative
from uvilar.metrics import nees_bounds
from uvilar.tracking.filter import GnssBias, MotionNoise, OdometryErrors, SE2Filter, measurement_covariance, nees
from uvilar.tracking.measurement import NO_INFORMATION, dependent_fraction, measurement, split_covariance
from uvilar.tracking.run import TrackConfig

DT = 0.5
SIGMA = np.array([0.5, 0.3, math.radians(1.0)])  # the camera's σ (crop frame)
# a car at 10 m/s (5 m a frame) with precise odometry: the filter's prediction is good, so how the camera's
# errors are fused decides its covariance
PRECISE = MotionNoise(0.005, 0.005, 0.005, 0.005, 0.01, 0.0002, 0.0005)
START = np.array([1.0, 1.0, math.radians(2.0)])  # the first GNSS fix's σ


def _psd(m: NDArray[np.float64], tol: float = 1e-10) -> bool:
    return bool(np.linalg.eigvalsh(0.5 * (m + m.T))[0] >= -tol * max(1.0, float(np.abs(m).max())))


def _sequence(seed: int) -> list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]]:
    """Seeded (odometry, measured pose, R) of a 12-frame drive, R's heading following the drive."""
    rng = np.random.default_rng(seed)
    truth, out = np.zeros(3), []
    for _ in range(12):
        truth = compose(truth, np.array([5.0, 0.0, 0.05]))
        z = compose(truth, rng.normal(0.0, SIGMA))
        out.append((np.array([5.0, 0.0, 0.05, DT]) + rng.normal(0.0, [0.05, 0.02, 0.002, 0.0]), z, truth))
    return out


def _filter(**kw: object) -> SE2Filter:
    return SE2Filter([0.0, 0.0, 0.0], np.diag([1.0, 1.0, 0.01]), gate_p=None, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("states", [False, True], ids=["pose", "pose+bias+odometry"])
def test_split_intersection_with_no_dependent_part_is_the_kalman_update(states: bool) -> None:
    """R_d = 0: nothing in the measurement can be correlated with the prediction, so split CI is the
    Kalman update — also from a state that earlier split fusions left with a dependent part."""
    kw: dict[str, object] = {"bias": GnssBias(), "odometry_errors": OdometryErrors()} if states else {}
    a, b = _filter(**kw), _filter(**kw)
    for odo, z, truth in _sequence(3):
        a.predict(odo)
        b.predict(odo)
        r = measurement_covariance(SIGMA, float(truth[2]))
        a.update(z, r)
        b.update(z, r, dependent=np.zeros((3, 3)))
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.cov, b.cov)
    c = copy.deepcopy(a)
    a.update(a.x + 0.1, r, dependent=0.5 * r)  # now P has a dependent part
    c.update(c.x + 0.1, r, dependent=0.5 * r)
    assert not np.allclose(a.cov_dependent, 0.0)
    kalman = copy.deepcopy(a)
    a.update(a.x - 0.2, r, dependent=np.zeros((3, 3)))
    kalman.update(kalman.x - 0.2, r)
    np.testing.assert_allclose(a.state, kalman.state, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.cov, kalman.cov, rtol=0, atol=1e-12)


@pytest.mark.parametrize("states", [False, True], ids=["pose", "pose+bias+odometry"])
def test_split_intersection_of_an_all_dependent_measurement_and_prediction_is_covariance_intersection(
    states: bool,
) -> None:
    """R_d = R and a prediction with no part known to be independent (P_i = 0): split CI is CI, also on the
    observed part of a state with bias and odometry states (a camera blind along the road)."""
    kw: dict[str, object] = {"bias": GnssBias(), "odometry_errors": OdometryErrors()} if states else {}
    ci = _filter(**kw)
    for odo, z, truth in _sequence(5):
        ci.predict(odo)
        ci.update_gnss(z, np.diag([0.3, 0.3, 0.01]) ** 2)
        split = copy.deepcopy(ci)
        split.cov_independent = np.zeros_like(split.cov)
        sigma = np.array([1e3, 0.3, 0.01]) if states else SIGMA
        r = measurement_covariance(sigma, float(truth[2]))
        ci.update(z, r, intersect=True)
        split.update(z, r, dependent=r)
        np.testing.assert_allclose(split.state, ci.state, rtol=0, atol=1e-9)
        np.testing.assert_allclose(split.cov, ci.cov, rtol=1e-9, atol=1e-12)


def test_the_filter_tracks_its_independent_part_inside_its_covariance() -> None:
    """Odometry noise and GNSS fixes add to the independent part, a split fusion moves R_d's share into the
    dependent part; 0 ≤ P_i ≤ P throughout (so P_d = P − P_i is a covariance), and reset_at keeps the
    split of the bias it carries over."""
    f = _filter(bias=GnssBias(), odometry_errors=OdometryErrors())
    np.testing.assert_array_equal(f.cov_independent, f.cov)
    for odo, z, truth in _sequence(7):
        dep, ind = f.cov_dependent, f.cov_independent
        f.predict(odo)  # P_d is carried, the odometry's noise is independent
        assert np.trace(f.cov_independent[:3, :3]) > np.trace(ind[:3, :3])
        assert abs(np.linalg.det(f.cov_dependent[:3, :3]) - np.linalg.det(dep[:3, :3])) < 1e-6 + 1e-6 * abs(
            np.linalg.det(dep[:3, :3])
        )
        f.update_gnss(z, np.diag([0.3, 0.3, 0.01]) ** 2)
        r = measurement_covariance(SIGMA, float(truth[2]))
        f.update(z, r, dependent=0.6 * r)
        assert _psd(f.cov_independent) and _psd(f.cov_dependent)
    assert np.trace(f.cov_dependent[:3, :3]) > 0.2 * np.trace(f.cov[:3, :3])
    fix = f.x + 0.3
    f.reset_at(fix, np.diag([0.3, 0.3, 0.01]) ** 2)
    assert _psd(f.cov_independent) and _psd(f.cov_dependent)
    np.testing.assert_allclose(f.cov_dependent[:3, :3], f.cov_dependent[3:6, 3:6], atol=1e-12)


def _nees_mean(mode: str, rho: float, drives: int = 64, frames: int = 16) -> float:
    """NEES mean of the pose over seeded drives: a precisely odometered car and a camera whose
    error is a part shared by all frames of a drive (variance ρσ²) plus a white part ((1 − ρ)σ²)."""
    values = []
    for seed in range(drives):
        rng = np.random.default_rng(1000 + seed)
        truth = np.zeros(3)
        step = np.array([5.0, 0.0, 0.02])
        shared = rng.normal(0.0, math.sqrt(rho) * SIGMA)
        f = SE2Filter(truth + rng.normal(0.0, START), np.diag(START**2), PRECISE, gate_p=None)
        for k in range(frames):
            if k > 0:
                truth = compose(truth, step)
                f.predict(np.r_[step + rng.multivariate_normal(np.zeros(3), PRECISE.covariance(step, DT)), DT])
            z = compose(truth, shared + rng.normal(0.0, math.sqrt(1.0 - rho) * SIGMA))
            r = measurement_covariance(SIGMA, float(truth[2]), floor=(0.0, 0.0, 0.0))
            if mode == "kalman":
                f.update(z, r)
            elif mode == "intersect":
                f.update(z, r, intersect=True)
            else:
                f.update(z, r, dependent=rho * r)
            e = truth - f.x
            e[2] = (e[2] + math.pi) % (2 * math.pi) - math.pi
            values.append(nees(e, f.p))
    return float(np.mean(values))


@pytest.mark.parametrize("rho", [0.2, 0.5])
def test_split_intersection_is_consistent_on_a_shared_plus_white_error(rho: float) -> None:
    """The benchmark's yardstick, the 95 % interval of the NEES mean over 4 drives × 16 frames, for the mean
    over 64 seeded drives: the Kalman update (errors fused as independent) is above it — the shared part
    never averages out —, covariance intersection below it — it never lets the covariance fall below one
    frame's, while the white part does average out —, split CI with R_d = ρR (the shared part) inside."""
    lo, hi = nees_bounds(64)
    kalman, ci, split = (_nees_mean(m, rho) for m in ("kalman", "intersect", "split"))
    assert kalman > hi, f"Kalman {kalman:.2f}"
    assert ci < lo, f"CI {ci:.2f}"
    assert lo < split < hi, f"split CI {split:.2f} not in [{lo:.2f}, {hi:.2f}] (Kalman {kalman:.2f}, CI {ci:.2f})"


def test_the_dependent_share_comes_from_the_calibrations_autocorrelation_and_echo_gain() -> None:
    """d = max(|ρ|, 1 − echo gain) per DoF: across the road (gain 0.9) the lag-1 ρ decides, along it (gain
    0.02, the model returns its crop's centre) the echo does; a negative ρ counts as its size; no
    calibration: all of R is dependent (split CI is CI); R_d = d R in the crop frame, rotated like R."""
    cal = Calibration(autocorrelation=(0.1, 0.4, -0.3), echo_gain=(0.02, 0.9, 0.8))
    cfg = TrackConfig(correlation="split-intersect")
    np.testing.assert_allclose(dependent_fraction(cfg, cal), [0.98, 0.4, 0.3])
    np.testing.assert_array_equal(dependent_fraction(cfg, None), [1.0, 1.0, 1.0])
    np.testing.assert_allclose(dependent_fraction(TrackConfig(rho=(0.5, 0.2, 0.0)), None), [0.5, 0.2, 0.0])
    yaw = math.radians(30.0)
    r, rd = split_covariance(np.array([2.0, 0.3, 0.01]), np.array([0.98, 0.4, 0.3]), yaw, np.zeros(3))
    np.testing.assert_allclose(r, measurement_covariance([2.0, 0.3, 0.01], yaw))
    np.testing.assert_allclose(
        rd, measurement_covariance([2.0 * math.sqrt(0.98), 0.3 * math.sqrt(0.4), 0.01 * math.sqrt(0.3)], yaw)
    )
    assert _psd(rd) and _psd(r - rd)


@pytest.mark.parametrize(
    "dependent", [np.eye(3) * 2.0, -np.eye(3) * 0.01, np.full((3, 3), np.nan)], ids=["larger", "negative", "nan"]
)
def test_a_dependent_part_outside_zero_to_r_is_a_clear_error(dependent: NDArray[np.float64]) -> None:
    f = _filter()
    with pytest.raises(UvilarError, match="0 ≤ R_d ≤ R"):
        f.update([0.1, 0.0, 0.0], np.eye(3), dependent=dependent)


def test_split_intersection_drops_what_the_model_does_not_see() -> None:
    """Under ``split-intersect`` a DoF whose echo gain is below MIN_ECHO_GAIN (the model returns its crop's
    centre: closed loop its error is the prediction's, and its open-loop σ bounds nothing) carries
    nothing; the DoFs it sees keep the calibrated pose and σ. ``intersect`` is unchanged."""
    cal = Calibration(scale=(1.5, 0.5, 1.0), autocorrelation=(0.1, 0.4, 0.2), echo_gain=(0.02, 0.9, 0.5))
    pose, sigma = np.array([0.8, -0.3, 0.01]), np.array([1.0, 0.6, 0.02])
    z, used = measurement(TrackConfig(correlation="split-intersect"), cal, pose, sigma)
    assert z[0] == 0.0 and used[0] == NO_INFORMATION[0]
    np.testing.assert_allclose(z[1:], pose[1:])
    np.testing.assert_allclose(used[1:], cal.apply(sigma)[1:])
    z, used = measurement(TrackConfig(correlation="intersect"), cal, pose, sigma)
    np.testing.assert_allclose(z, pose)
    np.testing.assert_allclose(used, cal.apply(sigma))


def test_split_intersection_keeps_what_a_turn_teaches_about_the_gnss_bias() -> None:
    """The L-shaped drive of test_observability (camera blind along the road, a constant receiver bias):
    fused by split CI with 40 % of the across-road and yaw variance dependent, the along-road error from ten
    frames after the turn is below half of that before it (median of eight drives), as with CI — the
    bias learnt before the turn is not forgotten — and no drive drifts off."""
    from .test_observability import BIAS, CAM, DRIFT, DT, MOTION, TURN_AT, TURN_FRAMES, WHITE, _l_drive

    share = np.array([1.0, 0.4, 0.4])
    ratios = []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        poses, steps = _l_drive()
        r_fix = np.diag(WHITE**2)
        fix = poses[0] + BIAS + rng.normal(0.0, WHITE)
        f = SE2Filter(fix, r_fix, MOTION, gate_p=0.999, bias=DRIFT)
        f.reset_at(fix, r_fix)
        along = []
        for k, truth in enumerate(poses):
            if k > 0:
                u = steps[k - 1] + rng.multivariate_normal(np.zeros(3), MOTION.covariance(steps[k - 1], DT))
                f.predict(np.r_[u, DT])
            centre = f.x
            seen = relative(centre, truth)
            z = np.array([0.0, seen[1] + rng.normal(0.0, CAM[0]), seen[2] + rng.normal(0.0, CAM[1])])
            r, rd = split_covariance(np.array([1e3, *CAM]), share, float(centre[2]), np.zeros(3))
            f.update(compose(centre, z), r, dependent=rd)
            if k > 0:
                f.update_gnss(truth + BIAS + rng.normal(0.0, WHITE), r_fix)
            along.append(float(relative(truth, f.x)[0]))
        a = np.abs(np.array(along))
        ratios.append(a[TURN_AT + TURN_FRAMES + 10 :].mean() / a[TURN_AT - 5 : TURN_AT].mean())
        assert a.max() < 6.0, f"seed {seed}: along-road error up to {a.max():.1f} m"
    assert np.median(ratios) < 0.5, f"after / before the turn: {np.round(ratios, 2).tolist()}"


@pytest.mark.slow
def test_tracking_with_split_intersection_and_the_released_model(release_check_set: Path, tmp_path: Path) -> None:
    """``uvilar track``'s tracker with ``correlation="split-intersect"``: without a calibration nothing is
    known about the split and it is ``intersect``, row for row; with the model's calibration (a lag-1 ρ,
    echo gains) the across-road σ it reports is smaller than intersect's and every drive is tracked."""
    from uvilar.calibration import calibrate_predictions
    from uvilar.engine.infer import read_predictions, run_infer
    from uvilar.tracking.run import run_tracking

    def rows(correlation: str, calibration: str) -> list[dict[str, Any]]:
        out = tmp_path / f"{correlation}-{Path(calibration).name}"
        cfg = TrackConfig(correlation=correlation)
        run_tracking(
            "release:baseline-demo", release_check_set, "test", out, cfg, quiet=True, figures=0, calibration=calibration
        )
        return read_predictions(out)[1]

    plain, split = rows("intersect", "none"), rows("split-intersect", "none")
    assert [r["pose_world"] for r in split] == [r["pose_world"] for r in plain]
    assert [r["filter_cov"] for r in split] == [r["filter_cov"] for r in plain]
    pred = tmp_path / "openloop"
    run_infer("release:baseline-demo", str(release_check_set), "test", pred, force=True, quiet=True, calibration="none")
    cal = tmp_path / "baseline.calibration.json"
    calibrate_predictions(pred, cal)
    plain, split = rows("intersect", str(cal)), rows("split-intersect", str(cal))
    assert len(split) == len(plain) and all(r["accepted"] is not None for r in split)
    lateral = [(s["sigma"][1], p["sigma"][1]) for s, p in zip(split, plain, strict=True) if s["step"] > 2]
    assert np.mean([s for s, _ in lateral]) < np.mean([p for _, p in lateral])
