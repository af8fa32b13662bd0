"""Observability of a GNSS bias along the road: a camera that sees only across the road, a receiver
with a constant world-frame bias, and an L-shaped drive. Before the turn the bias along the road is
invisible; the bias across it is learned — and after a 90° turn that is the component along the new
road, so the along-road error must fall. A filter that forgets what it learned (covariance
intersection of the whole state inflates the bias by 1/ω at every frame) keeps the offset or diverges."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from uvilar.geometry import compose, relative
from uvilar.tracking.filter import (
    GnssBias,
    MotionNoise,
    OdometryErrors,
    SE2Filter,
    measurement_covariance,
    nees,
    nees_bounds,
)

# the benchmark's filter: its default odometry noise (drawn from it here) and the `drift` record's bias
# model (Gauss–Markov σ 2 m, τ 60 s); the receiver's bias itself stays constant in the world
MOTION = MotionNoise()
DRIFT = GnssBias()
DT = 0.5  # 2 fps
BIAS = np.array([2.0, -1.5, 0.0])  # east, north (m), yaw: constant in the world
WHITE = np.array([0.3, 0.3, math.radians(0.3)])  # the `drift` record's white noise
CAM = np.array([0.2, math.radians(0.3)])  # the camera's σ across the road and in yaw
TURN_AT, TURN_FRAMES, FRAMES = 20, 4, 60


def _l_drive() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Poses [FRAMES + 1, 3] and odometry [FRAMES, 3]: 10 m/s east, a 90° left turn over 2 s, north."""
    steps = np.array([[5.0, 0.0, (math.pi / 2) / TURN_FRAMES if TURN_AT <= k < TURN_AT + TURN_FRAMES else 0.0]
                      for k in range(FRAMES)])  # fmt: skip
    poses = [np.zeros(3)]
    for u in steps:
        poses.append(compose(poses[-1], u))
    return np.array(poses), steps


def _track(seed: int, intersect: bool, sigma_along: float) -> tuple[NDArray[np.float64], list[float]]:
    """Along-road errors (m) per frame and the NEES of the pose. The camera measures the pose across
    the road and in yaw; along the road it returns the crop's centre (the prediction: what a model
    blind along the road does) with σ ``sigma_along`` (1e3: it says it does not know)."""
    rng = np.random.default_rng(seed)
    poses, steps = _l_drive()
    r_fix = np.diag(WHITE**2)
    fix = poses[0] + BIAS + rng.normal(0.0, WHITE)
    f = SE2Filter(fix, r_fix, MOTION, gate_p=0.999, bias=DRIFT)
    f.reset_at(fix, r_fix)
    along, values = [], []
    for k, truth in enumerate(poses):
        if k > 0:
            u = steps[k - 1] + rng.multivariate_normal(np.zeros(3), MOTION.covariance(steps[k - 1], DT))
            f.predict(np.r_[u, DT])
        centre = f.x
        seen = relative(centre, truth)  # the truth in the crop frame
        z_crop = np.array([0.0, seen[1] + rng.normal(0.0, CAM[0]), seen[2] + rng.normal(0.0, CAM[1])])
        f.update(compose(centre, z_crop), measurement_covariance([sigma_along, *CAM], float(centre[2])), intersect)
        if k > 0:
            f.update_gnss(truth + BIAS + rng.normal(0.0, WHITE), r_fix)
        e = relative(truth, f.x)
        along.append(float(e[0]))
        values.append(nees(f.x - truth, f.p))
    return np.array(along), values


@pytest.mark.parametrize("intersect", [False, True], ids=["independent", "intersect"])
@pytest.mark.parametrize("sigma_along", [1e3, 1.0], ids=["says-blind", "echoes-with-1m"])
def test_the_along_road_bias_is_removed_after_a_turn(intersect: bool, sigma_along: float) -> None:
    """At the end of the straight the along-road error is most of the receiver's east bias (2 m); from
    ten frames after the turn on it is below half of that (median of eight drives) and on no drive
    larger than before the turn."""
    ratios, before_all = [], []
    for seed in range(8):
        along, _ = _track(seed, intersect, sigma_along)
        before = np.abs(along[TURN_AT - 5 : TURN_AT]).mean()
        after = np.abs(along[TURN_AT + TURN_FRAMES + 10 :]).mean()
        before_all.append(before)
        ratios.append(after / before)
        assert after < before, f"seed {seed}: along-road error {before:.2f} m → {after:.2f} m after the turn"
    assert np.mean(before_all) > 1.0, "on the straight the bias along the road is not observable"
    assert np.median(ratios) < 0.5, f"after / before the turn: {np.round(ratios, 2).tolist()}"


def test_intersection_of_the_observed_part_stays_consistent_across_the_turn() -> None:
    """Covariance intersection with a camera blind along the road: the pose's NEES mean over eight
    drives is of the right size (full-state intersection, which inflated the bias and the unseen pose
    by 1/ω at every frame, was under-confident here — mean 0.7 — and drifted up to 40 m along the road)."""
    runs = [_track(seed, True, 1e3) for seed in range(8)]
    values = [v for _, nees_values in runs for v in nees_values]
    lo, hi = nees_bounds(len(values))
    assert 0.6 * lo < np.mean(values) < hi  # frames of a drive are correlated: a looser lower bound
    assert max(float(np.abs(along).max()) for along, _ in runs) < 6.0


def test_intersection_leaves_what_the_measurement_cannot_see_as_it_was() -> None:
    """A measurement blind along the road (heading east: σ_x 1e3) fused by covariance intersection:
    the bias block and the along-road variance keep their values (full-state CI multiplied them by 1/ω),
    the across-road variance shrinks."""
    f = SE2Filter([0.0, 0.0, 0.0], np.diag([1.0, 1.0, 1e-3]), MOTION, gate_p=None, bias=DRIFT)
    f.update_gnss([0.5, 0.2, 0.0], np.diag(WHITE**2))  # pose and bias correlated, as on a drive
    before = f.cov.copy()
    f.update([0.0, 0.3, 0.0], measurement_covariance([1e3, 0.2, 0.01], 0.0), intersect=True)
    assert f.cov[1, 1] < 0.5 * before[1, 1]
    assert f.cov[0, 0] == pytest.approx(before[0, 0], rel=1e-3)
    # the bias east learns only through its correlation with the pose across the road (≈ 0 here): at most
    # that, and nothing is inflated
    learnable = before[3, 1] ** 2 / before[1, 1] + before[3, 2] ** 2 / before[2, 2]
    assert before[3, 3] - learnable - 1e-6 <= f.cov[3, 3]
    assert f.cov[3, 3] <= before[3, 3] + 1e-12 and f.cov[4, 4] <= before[4, 4] + 1e-12


def test_intersection_with_every_dof_seen_is_the_plain_covariance_intersection() -> None:
    """Three-state filter, full measurement: the updated information is ω P⁻¹ + (1 − ω) R⁻¹ for one ω ∈ (0, 1)."""
    p = np.array([[1.0, 0.3, 0.01], [0.3, 0.5, 0.0], [0.01, 0.0, 0.002]])
    r = np.diag([0.4, 0.9, 0.001])
    f = SE2Filter([0.0, 0.0, 0.0], p, MOTION, gate_p=None)
    f.update([0.3, -0.2, 0.01], r, intersect=True)
    info = np.linalg.inv(f.p)
    pi, ri = np.linalg.inv(p), np.linalg.inv(r)
    omega = float(np.linalg.lstsq((pi - ri).reshape(-1, 1), (info - ri).reshape(-1), rcond=None)[0][0])
    assert 0.0 < omega < 1.0
    np.testing.assert_allclose(info, omega * pi + (1 - omega) * ri, rtol=1e-6, atol=1e-6)


def _track_scaled(seed: int, states: bool, scale: float) -> tuple[NDArray[np.float64], SE2Filter]:
    """The L-shaped drive with wheel odometry that under-reads the distance by ``scale`` (a tyre worn
    smaller: true = scale × odometry), the camera blind along the road, the receiver biased."""
    rng = np.random.default_rng(seed)
    poses, steps = _l_drive()
    r_fix = np.diag(WHITE**2)
    fix = poses[0] + BIAS + rng.normal(0.0, WHITE)
    f = SE2Filter(fix, r_fix, MOTION, 0.999, DRIFT, OdometryErrors() if states else None)
    f.reset_at(fix, r_fix)
    along = []
    for k, truth in enumerate(poses):
        if k > 0:
            u = steps[k - 1].copy()
            u[:2] /= scale
            f.predict(np.r_[u + rng.normal(0.0, [0.025, 0.01, 0.0025]), DT])
        centre = f.x
        seen = relative(centre, truth)
        z_crop = np.array([0.0, seen[1] + rng.normal(0.0, CAM[0]), seen[2] + rng.normal(0.0, CAM[1])])
        f.update(compose(centre, z_crop), measurement_covariance([1e3, *CAM], float(centre[2])), intersect=True)
        if k > 0:
            f.update_gnss(truth + BIAS + rng.normal(0.0, WHITE), r_fix)
        along.append(float(relative(truth, f.x)[0]))
    return np.array(along), f


def test_odometry_error_states_estimate_a_speed_scale_error_after_the_turn() -> None:
    """Odometry 2.5 % short: modelled as white noise the pose falls behind along the new road (2.4 m);
    with the scale state the lateral measurements after the turn estimate it and the error halves; on
    odometry without a scale error the states cost little."""
    short, states, exact = [], [], []
    for seed in range(6):
        a, _ = _track_scaled(seed, False, 1.025)
        b, f = _track_scaled(seed, True, 1.025)
        c, _ = _track_scaled(seed, True, 1.0)
        short.append(np.abs(a[TURN_AT + TURN_FRAMES + 10 :]).mean())
        states.append(np.abs(b[TURN_AT + TURN_FRAMES + 10 :]).mean())
        exact.append(np.abs(c[TURN_AT + TURN_FRAMES + 10 :]).mean())
        err = f.odometry_error
        assert err is not None
        assert 0.005 < err[0] < 0.04, f"seed {seed}: scale error estimate {err[0]:.4f} (true 0.025)"
    assert np.mean(states) < 0.5 * np.mean(short)
    assert np.mean(exact) < 0.5
