"""An extended Kalman filter on SE(2): odometry as the motion model, per-frame poses as measurements.

State: the vehicle pose (x_m, y_m, yaw_rad) in the store CRS and its 3×3 covariance P.

* **Predict** with odometry u = (dx, dy, dyaw) in the vehicle frame at the previous pose:
  x ← x ⊕ u, P ← F P Fᵀ + G Q Gᵀ, with F = ∂(x ⊕ u)/∂x, G = ∂(x ⊕ u)/∂u and Q the
  odometry's covariance (:class:`MotionNoise`: a part proportional to the distance and turn
  driven, a part per second).
* **Update** with a measured pose z (a model's prediction, world frame) and its covariance R:
  the innovation ν = z ⊖ x (yaw wrapped), S = P + R; a measurement whose Mahalanobis distance
  νᵀS⁻¹ν exceeds the χ²(3) gate is rejected (counted, the state unchanged); otherwise the
  Joseph-form update keeps P symmetric positive definite.

A model's σ is per DoF in its crop frame (x forward, y left at the crop's heading),
:func:`measurement_covariance` rotates it into the world. The filter is independent of any
one model: it consumes (pose, σ) from any plugin's :class:`~uvilar.model.contract.Prediction`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uvilar.errors import UvilarError
from uvilar.geometry import wrap_angle


def _gamma_p(a: float, x: float) -> float:
    """Regularized lower incomplete gamma P(a, x) (series for x < a + 1, else Lentz's continued fraction)."""
    if x <= 0:
        return 0.0
    log_pre = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1:
        term = total = 1.0 / a
        n = a
        for _ in range(10_000):
            n += 1
            term *= x / n
            total += term
            if abs(term) < abs(total) * 1e-15:
                break
        return min(1.0, total * math.exp(log_pre))
    tiny = 1e-300
    b = x + 1 - a
    c, d = 1 / tiny, 1 / b
    h = d
    for i in range(1, 10_000):
        an = -i * (i - a)
        b += 2
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1 / d
        delta = d * c
        h *= delta
        if abs(delta - 1) < 1e-15:
            break
    return max(0.0, 1.0 - math.exp(log_pre) * h)


def chi2_cdf(x: float, dof: int) -> float:
    """P(χ²(dof) ≤ x)."""
    return _gamma_p(dof / 2.0, x / 2.0)


def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of χ²(dof): Wilson–Hilferty's start refined by bisection on the exact CDF."""
    if not 0 < p < 1 or dof < 1:
        raise ValueError(f"chi2_quantile needs 0 < p < 1 and dof ≥ 1, got {p}, {dof}")
    k = float(dof)
    guess = max(k * (1 - 2 / (9 * k) + _normal_quantile(p) * math.sqrt(2 / (9 * k))) ** 3, 1e-12)
    lo, hi = guess / 2, guess * 2 + 10
    while chi2_cdf(lo, dof) > p:
        lo /= 2
    while chi2_cdf(hi, dof) < p:
        hi *= 2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10 * max(1.0, mid):
            break
    return 0.5 * (lo + hi)


def _normal_quantile(p: float) -> float:
    """Φ⁻¹(p) by Acklam's rational approximation (relative error < 1.2e-9)."""
    a = (
        -3.969683028665376e01,
        2.209460984245205e02,
        -2.759285104469687e02,
        1.383577518672690e02,
        -3.066479806614716e01,
        2.506628277459239e00,
    )
    b = (
        -5.447609879822406e01,
        1.615858368580409e02,
        -1.556989798598866e02,
        6.680131188771972e01,
        -1.328068155288572e01,
    )
    c = (
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e00,
        -2.549732539343734e00,
        4.374664141464968e00,
        2.938163982698783e00,
    )
    d = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00, 3.754408661907416e00)
    lo = 0.02425
    if p < lo:
        q = math.sqrt(-2 * math.log(p))
        return (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / (
            (((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1
        )
    if p > 1 - lo:
        return -_normal_quantile(1 - p)
    q = p - 0.5
    r = q * q
    return (
        (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5])
        * q
        / (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1)
    )


@dataclass(frozen=True)
class MotionNoise:
    """Odometry covariance per step, in the vehicle frame (all ≥ 0).

    σ_x = along_per_m·|dx| + along_per_s·dt; σ_y = across_per_m·|dx| + across_per_s·dt;
    σ_yaw = yaw_per_rad·|dyaw| + yaw_per_m·|dx| + yaw_per_s·dt. The defaults cover the simulator's
    wheel/gyro model (1 % speed scale, 0.05 m/s, a 0.002 rad/s bias, 0.005 rad/s white) with margin.
    """

    along_per_m: float = 0.02
    along_per_s: float = 0.05
    across_per_m: float = 0.01
    across_per_s: float = 0.02
    yaw_per_rad: float = 0.02
    yaw_per_m: float = 0.0005
    yaw_per_s: float = 0.006

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not (math.isfinite(v) and v >= 0):
                raise UvilarError(f"motion noise {k} = {v!r} must be a finite number ≥ 0")

    def covariance(self, u: NDArray[np.float64], dt: float) -> NDArray[np.float64]:
        dist, turn = abs(float(u[0])) + 0.5 * abs(float(u[1])), abs(float(u[2]))
        sx = self.along_per_m * dist + self.along_per_s * dt
        sy = self.across_per_m * dist + self.across_per_s * dt
        syaw = self.yaw_per_rad * turn + self.yaw_per_m * dist + self.yaw_per_s * dt
        return np.diag([sx * sx + 1e-12, sy * sy + 1e-12, syaw * syaw + 1e-14])


def measurement_covariance(
    sigma: ArrayLike, frame_yaw_rad: float, floor: ArrayLike = (0.05, 0.05, 0.002)
) -> NDArray[np.float64]:
    """σ (x, y, yaw) in a frame at heading ``frame_yaw_rad`` (the crop's) → world 3×3 covariance,
    each σ at least ``floor``; non-finite or non-positive σ is an error."""
    s = np.asarray(sigma, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise UvilarError(
            f"measurement σ {s.tolist()} is not finite and ≥ 0; the model's uncertainty is broken "
            "(check the checkpoint) or use the fixed-covariance mode"
        )
    s = np.maximum(s, np.asarray(floor, dtype=np.float64))
    c, sn = math.cos(frame_yaw_rad), math.sin(frame_yaw_rad)
    rot = np.array([[c, -sn], [sn, c]])
    out = np.zeros((3, 3))
    out[:2, :2] = rot @ np.diag(s[:2] ** 2) @ rot.T
    out[2, 2] = s[2] ** 2
    return out


@dataclass
class UpdateResult:
    accepted: bool
    mahalanobis2: float  # νᵀ S⁻¹ ν of the measurement against the prediction


class SE2Filter:
    """EKF on (x, y, yaw) in the world. ``gate_p``: χ²(3) probability of the gate (None: no gate)."""

    def __init__(
        self, pose: ArrayLike, covariance: ArrayLike, motion: MotionNoise | None = None, gate_p: float | None = 0.999
    ) -> None:
        x = np.asarray(pose, dtype=np.float64).reshape(3)
        p = np.asarray(covariance, dtype=np.float64).reshape(3, 3)
        if not np.all(np.isfinite(x)) or not np.all(np.isfinite(p)):
            raise UvilarError(f"the filter's initial pose {x.tolist()} or covariance is not finite")
        if np.any(np.linalg.eigvalsh(0.5 * (p + p.T)) <= 0):
            raise UvilarError("the filter's initial covariance must be symmetric positive definite")
        self.x = np.array([x[0], x[1], float(wrap_angle(x[2]))])
        self.p = 0.5 * (p + p.T)
        self.motion = motion or MotionNoise()
        self.gate = None if gate_p is None else chi2_quantile(gate_p, 3)
        self.rejected = 0

    def predict(self, odometry: ArrayLike) -> None:
        """Move by odometry (dx_m, dy_m, dyaw_rad, dt_s) in the vehicle frame."""
        o = np.asarray(odometry, dtype=np.float64).reshape(-1)
        if o.shape != (4,) or not np.all(np.isfinite(o)) or not o[3] > 0:
            raise UvilarError(f"odometry {o.tolist()} must be finite (dx_m, dy_m, dyaw_rad, dt_s) with dt_s > 0")
        u, dt = o[:3], float(o[3])
        yaw = self.x[2]
        c, s = math.cos(yaw), math.sin(yaw)
        f = np.array([[1.0, 0.0, -s * u[0] - c * u[1]], [0.0, 1.0, c * u[0] - s * u[1]], [0.0, 0.0, 1.0]])
        g = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.x = np.array(
            [self.x[0] + c * u[0] - s * u[1], self.x[1] + s * u[0] + c * u[1], float(wrap_angle(yaw + u[2]))]
        )
        self.p = f @ self.p @ f.T + g @ self.motion.covariance(u, dt) @ g.T
        self.p = 0.5 * (self.p + self.p.T)

    def innovation(self, z: ArrayLike) -> NDArray[np.float64]:
        zz = np.asarray(z, dtype=np.float64).reshape(3)
        nu = zz - self.x
        nu[2] = float(wrap_angle(nu[2]))
        result: NDArray[np.float64] = nu
        return result

    def update(self, z: ArrayLike, r: ArrayLike) -> UpdateResult:
        """Fuse a measured pose z (world) with covariance r (3×3); gated by χ²(3)."""
        zz = np.asarray(z, dtype=np.float64).reshape(3)
        rr = np.asarray(r, dtype=np.float64).reshape(3, 3)
        if not np.all(np.isfinite(zz)) or not np.all(np.isfinite(rr)):
            raise UvilarError(f"measurement {zz.tolist()} or its covariance is not finite")
        nu = self.innovation(zz)
        s = self.p + rr
        d2 = float(nu @ np.linalg.solve(s, nu))
        if self.gate is not None and d2 > self.gate:
            self.rejected += 1
            return UpdateResult(False, d2)
        k = np.linalg.solve(s.T, self.p.T).T  # P S⁻¹
        self.x = self.x + k @ nu
        self.x[2] = float(wrap_angle(self.x[2]))
        ik = np.eye(3) - k
        self.p = ik @ self.p @ ik.T + k @ rr @ k.T
        self.p = 0.5 * (self.p + self.p.T)
        return UpdateResult(True, d2)


def nees(error: ArrayLike, covariance: ArrayLike) -> float:
    """Normalized estimation error squared eᵀ P⁻¹ e of one estimate (error = truth ⊖ estimate)."""
    e = np.asarray(error, dtype=np.float64).reshape(3)
    return float(e @ np.linalg.solve(np.asarray(covariance, dtype=np.float64).reshape(3, 3), e))


def nees_bounds(num: int, dof: int = 3, p: float = 0.95) -> tuple[float, float]:
    """Two-sided ``p`` interval of the mean NEES over ``num`` independent consistent estimates."""
    if num < 1:
        raise ValueError("nees_bounds needs num ≥ 1")
    lo, hi = (1 - p) / 2, (1 + p) / 2
    return chi2_quantile(lo, dof * num) / num, chi2_quantile(hi, dof * num) / num
