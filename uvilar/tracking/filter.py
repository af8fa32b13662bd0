"""An extended Kalman filter on SE(2): odometry as the motion model, per-frame poses as measurements.

State: the vehicle pose (x_m, y_m, yaw_rad) in the store CRS and, optionally (:class:`GnssBias`), a
GNSS receiver's slowly varying bias (east m, north m, yaw rad) — 3 or 6 numbers, covariance P.

* **Predict** with odometry u = (dx, dy, dyaw) in the vehicle frame at the previous pose:
  x ← x ⊕ u, P ← F P Fᵀ + G Q Gᵀ, with F = ∂(x ⊕ u)/∂x, G = ∂(x ⊕ u)/∂u and Q the
  odometry's covariance (:class:`MotionNoise`: a part proportional to the distance and turn
  driven, a part per second). The bias is a first-order Gauss–Markov process per axis
  (b ← a b + w, a = exp(−dt/τ), var w = (1 − a²) σ_b²; a random walk for dt ≪ τ).
* **Update** with a measured pose z (a model's prediction, world frame) and its covariance R:
  the innovation ν = z ⊖ H x (yaw wrapped), S = H P Hᵀ + R; a measurement whose Mahalanobis
  distance νᵀS⁻¹ν exceeds the χ²(3) gate is rejected (counted, the state unchanged); otherwise the
  Joseph-form update keeps P symmetric positive definite. H picks the pose (:meth:`SE2Filter.update`)
  or pose + bias (a GNSS fix, :meth:`SE2Filter.update_gnss`).
* **Covariance intersection** (``update(..., intersect=True)``): a measurement whose error may be
  correlated with the prediction's by an unknown amount (a model whose map crop was cut around the
  prediction) is fused as P_yy/ω and R/(1 − ω) on the part y of the state it observes, ω ∈ (0, 1)
  minimising the determinant of the updated pose covariance; the rest of the state (the GNSS bias, a
  direction the camera is blind to) follows by its regression on y and is not inflated
  (:func:`_intersect`) — consistent whatever the correlation with y, at the price of a larger P.
* **Split covariance intersection** (``update(..., dependent=R_d)``; Julier & Uhlmann's split CI): the
  measurement's covariance splits into a part R_d whose error may be correlated with the prediction's
  and an independent part R_i = R − R_d; the filter tracks the prediction's split likewise, P = P_d + P_i
  (:attr:`SE2Filter.cov_independent`: what came from independent contributions — the initial
  covariance, the odometry's noise, GNSS fixes, the R_i of fused measurements; P_d = P − P_i is what
  came from the R_d of fused measurements). On the observed part y of the state it fuses P_yy,d/ω +
  P_yy,i with R_d/(1 − ω) + R_i (ω as for CI) and the rest of the state follows by regression as
  above; the posterior's independent part is its error's component driven by the independent parts
  (L P_i Lᵀ + M R_i Mᵀ for the update's maps L, M), kept inside P. R_d = R is CI when the prediction
  is all dependent; R_d = 0 is the Kalman update; in between it is tighter than CI and consistent
  when only the dependent parts are correlated.

A model's σ is per DoF in its crop frame (x forward, y left at the crop's heading),
:func:`measurement_covariance` rotates it into the world. The filter is independent of any
one model: it consumes (pose, σ) from any plugin's :class:`~uvilar.model.contract.Prediction`.
χ² quantiles and NEES live in :mod:`uvilar.metrics` (re-exported here).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uvilar.errors import UvilarError
from uvilar.geometry import wrap_angle
from uvilar.metrics import chi2_cdf, chi2_quantile, nees, nees_bounds

__all__ = [
    "GnssBias",
    "MotionNoise",
    "OdometryErrors",
    "SE2Filter",
    "UpdateResult",
    "chi2_cdf",
    "chi2_quantile",
    "measurement_covariance",
    "nees",
    "nees_bounds",
]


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


@dataclass(frozen=True)
class GnssBias:
    """A GNSS receiver's bias as a Gauss–Markov process per axis: stationary σ and correlation time
    (east/north share ``sigma_m`` / ``tau_s``, heading ``sigma_yaw_rad`` / ``tau_yaw_s``)."""

    sigma_m: float = 2.0
    tau_s: float = 60.0
    sigma_yaw_rad: float = math.radians(1.5)
    tau_yaw_s: float = 30.0

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not (math.isfinite(v) and v > 0):
                raise UvilarError(f"GNSS bias {k} = {v!r} must be a finite number > 0")

    def stationary(self) -> NDArray[np.float64]:
        return np.diag([self.sigma_m**2, self.sigma_m**2, self.sigma_yaw_rad**2])

    def transition(self, dt: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(diagonal decay a [3], process covariance [3, 3]) over ``dt`` seconds."""
        a = np.exp(-dt / np.array([self.tau_s, self.tau_s, self.tau_yaw_s]))
        return a, np.diag((1.0 - a * a) * np.diag(self.stationary()))


@dataclass(frozen=True)
class OdometryErrors:
    """Per-drive systematic odometry errors as two more filter states, random constants: the wheel
    speed's relative scale error (a tyre radius; prior σ ``scale_sd``) and the gyro's bias (rad/s; prior
    σ ``gyro_bias_sd_rps``) — what the simulator's ``wheel_gyro`` record draws once per drive. Modelled
    as white, a 2 % scale error moves the pose 2 % of the distance driven along the road, which a
    camera blind along the road and a biased receiver cannot see; as states, the lateral
    measurements after a turn estimate it."""

    scale_sd: float = 0.01
    gyro_bias_sd_rps: float = 0.002

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not (math.isfinite(v) and v > 0):
                raise UvilarError(f"odometry error {k} = {v!r} must be a finite number > 0")


@dataclass
class UpdateResult:
    accepted: bool
    mahalanobis2: float  # νᵀ S⁻¹ ν of the measurement against the prediction


class SE2Filter:
    """EKF on (x, y, yaw) in the world (module docstring). ``gate_p``: χ²(3) probability of the gate
    (None: no gate); ``bias``: add a GNSS bias state, starting at 0 with its stationary covariance."""

    def __init__(
        self,
        pose: ArrayLike,
        covariance: ArrayLike,
        motion: MotionNoise | None = None,
        gate_p: float | None = 0.999,
        bias: GnssBias | None = None,
        odometry_errors: OdometryErrors | None = None,
    ) -> None:
        x = np.asarray(pose, dtype=np.float64).reshape(3)
        p = np.asarray(covariance, dtype=np.float64).reshape(3, 3)
        if not np.all(np.isfinite(x)) or not np.all(np.isfinite(p)):
            raise UvilarError(f"the filter's initial pose {x.tolist()} or covariance is not finite")
        if np.any(np.linalg.eigvalsh(0.5 * (p + p.T)) <= 0):
            raise UvilarError("the filter's initial covariance must be symmetric positive definite")
        self.bias_model = bias
        self.odometry_model = odometry_errors
        n = 3 if bias is None else 6
        self._b = slice(3, n)  # the bias states (empty without)
        self._o = slice(n, n + (0 if odometry_errors is None else 2))  # speed scale error, gyro bias
        n = self._o.stop
        self.state = np.zeros(n)
        self.state[:3] = [x[0], x[1], float(wrap_angle(x[2]))]
        self.cov = np.zeros((n, n))
        self.cov[:3, :3] = 0.5 * (p + p.T)
        if bias is not None:
            self.cov[self._b, self._b] = bias.stationary()
        if odometry_errors is not None:
            self.cov[self._o, self._o] = np.diag([odometry_errors.scale_sd**2, odometry_errors.gyro_bias_sd_rps**2])
        # the part of cov that came from contributions independent of any measurement's dependent error
        # (split CI); the initial covariance is
        self.cov_independent = self.cov.copy()
        self.motion = motion or MotionNoise()
        self.gate = None if gate_p is None else chi2_quantile(gate_p, 3)
        self.rejected = 0
        self.rejected_in_a_row = 0

    @property
    def x(self) -> NDArray[np.float64]:
        """The pose (x_m, y_m, yaw_rad)."""
        out: NDArray[np.float64] = self.state[:3].copy()
        return out

    @x.setter
    def x(self, pose: ArrayLike) -> None:
        self.state[:3] = np.asarray(pose, dtype=np.float64).reshape(3)

    @property
    def p(self) -> NDArray[np.float64]:
        """The pose's 3×3 covariance."""
        out: NDArray[np.float64] = self.cov[:3, :3].copy()
        return out

    @p.setter
    def p(self, cov: ArrayLike) -> None:
        """Set the pose's covariance, uncorrelated with the bias and odometry states (and independent
        of any measurement: :attr:`cov_independent`)."""
        for m in (self.cov, self.cov_independent):
            m[:3, :3] = np.asarray(cov, dtype=np.float64).reshape(3, 3)
            m[:3, 3:] = 0.0
            m[3:, :3] = 0.0

    @property
    def bias(self) -> NDArray[np.float64] | None:
        """The GNSS bias estimate (east m, north m, yaw rad), None without a bias state."""
        return None if self.bias_model is None else self.state[self._b].copy()

    @property
    def odometry_error(self) -> NDArray[np.float64] | None:
        """The odometry error estimate (speed scale error, gyro bias rad/s), None without those states."""
        return None if self.odometry_model is None else self.state[self._o].copy()

    def predict(self, odometry: ArrayLike) -> None:
        """Move by odometry (dx_m, dy_m, dyaw_rad, dt_s) in the vehicle frame."""
        o = np.asarray(odometry, dtype=np.float64).reshape(-1)
        if o.shape != (4,) or not np.all(np.isfinite(o)) or not o[3] > 0:
            raise UvilarError(f"odometry {o.tolist()} must be finite (dx_m, dy_m, dyaw_rad, dt_s) with dt_s > 0")
        u, dt = o[:3].copy(), float(o[3])
        n = self.state.size
        yaw = self.state[2]
        c, s = math.cos(yaw), math.sin(yaw)
        f = np.eye(n)
        if self.odometry_model is not None:  # the true motion: the odometry's, scaled by (1 + k), less the gyro bias
            k, gb = self.state[self._o]
            raw = u.copy()
            u = np.array([(1.0 + k) * raw[0], (1.0 + k) * raw[1], raw[2] - gb * dt])
            i = self._o.start
            f[0, i], f[1, i] = c * raw[0] - s * raw[1], s * raw[0] + c * raw[1]
            f[2, i + 1] = -dt
        f[:3, :3] = [[1.0, 0.0, -s * u[0] - c * u[1]], [0.0, 1.0, c * u[0] - s * u[1]], [0.0, 0.0, 1.0]]
        g = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        q = np.zeros((n, n))
        q[:3, :3] = g @ self.motion.covariance(u, dt) @ g.T
        self.state[:3] = [
            self.state[0] + c * u[0] - s * u[1],
            self.state[1] + s * u[0] + c * u[1],
            float(wrap_angle(yaw + u[2])),
        ]
        if self.bias_model is not None:
            a, qb = self.bias_model.transition(dt)
            f[self._b, self._b] = np.diag(a)
            q[self._b, self._b] = qb
            self.state[self._b] = a * self.state[self._b]
        self.cov = f @ self.cov @ f.T + q
        self.cov = 0.5 * (self.cov + self.cov.T)
        ind = f @ self.cov_independent @ f.T + q  # the odometry's noise is independent of the measurements
        self.cov_independent = 0.5 * (ind + ind.T)

    @property
    def cov_dependent(self) -> NDArray[np.float64]:
        """P_d = P − P_i: the part of the state's covariance that came from the dependent parts of fused
        measurements (split covariance intersection, module docstring)."""
        out: NDArray[np.float64] = self.cov - self.cov_independent
        return out

    def _h(self, with_bias: bool) -> NDArray[np.float64]:
        h = np.zeros((3, self.state.size))
        h[:, :3] = np.eye(3)
        if with_bias and self.bias_model is not None:
            h[:, self._b] = np.eye(3)
        return h

    def innovation(self, z: ArrayLike, with_bias: bool = False) -> NDArray[np.float64]:
        """ν = z ⊖ H x (yaw wrapped): the measurement against the pose (plus the bias for a GNSS fix)."""
        zz = np.asarray(z, dtype=np.float64).reshape(3)
        nu = zz - self._h(with_bias) @ self.state
        nu[2] = float(wrap_angle(nu[2]))
        result: NDArray[np.float64] = nu
        return result

    def mahalanobis2(self, z: ArrayLike, r: ArrayLike, with_bias: bool = False) -> float:
        """νᵀ S⁻¹ ν of a measurement (S = H P Hᵀ + R), without fusing it."""
        h = self._h(with_bias)
        nu = self.innovation(z, with_bias)
        return float(nu @ np.linalg.solve(h @ self.cov @ h.T + np.asarray(r, dtype=np.float64).reshape(3, 3), nu))

    def update(
        self, z: ArrayLike, r: ArrayLike, intersect: bool = False, dependent: ArrayLike | None = None
    ) -> UpdateResult:
        """Fuse a measured pose z (world) with covariance r (3×3); gated by χ²(3). ``intersect``:
        by covariance intersection (module docstring) instead of as independent of the prediction;
        ``dependent``: by split covariance intersection, this 3×3 part of r (0 ≤ R_d ≤ r) possibly
        correlated with the prediction's dependent part, the rest independent (``intersect`` is then
        ignored). Consecutive rejections are counted (``rejected_in_a_row``: the tracker's 'lost' signal)."""
        rd = None
        if dependent is not None:
            rd = np.asarray(dependent, dtype=np.float64).reshape(3, 3)
            rr = np.asarray(r, dtype=np.float64).reshape(3, 3)
            tol = 1e-9 * max(float(np.abs(rr).max()), 1e-12)
            if (
                not np.all(np.isfinite(rd))
                or np.linalg.eigvalsh(0.5 * (rd + rd.T))[0] < -tol
                or np.linalg.eigvalsh(0.5 * ((rr - rd) + (rr - rd).T))[0] < -tol
            ):
                raise UvilarError(
                    "the dependent part of a measurement's covariance must be finite, positive semidefinite "
                    "and no larger than the covariance; give 0 ≤ R_d ≤ R"
                )
        res = self._fuse(z, r, with_bias=False, intersect=intersect, dependent=rd)
        self.rejected_in_a_row = 0 if res.accepted else self.rejected_in_a_row + 1
        return res

    def update_gnss(self, z: ArrayLike, r: ArrayLike) -> UpdateResult:
        """Fuse a GNSS fix z = pose + bias + white noise of covariance r (3×3, world); gated by χ²(3)."""
        return self._fuse(z, r, with_bias=True, intersect=False)

    def _fuse(
        self,
        z: ArrayLike,
        r: ArrayLike,
        with_bias: bool,
        intersect: bool,
        dependent: NDArray[np.float64] | None = None,
    ) -> UpdateResult:
        zz = np.asarray(z, dtype=np.float64).reshape(3)
        rr = np.asarray(r, dtype=np.float64).reshape(3, 3)
        if not np.all(np.isfinite(zz)) or not np.all(np.isfinite(rr)):
            raise UvilarError(f"measurement {zz.tolist()} or its covariance is not finite")
        h = self._h(with_bias)
        nu = self.innovation(zz, with_bias)
        d2 = float(nu @ np.linalg.solve(h @ self.cov @ h.T + rr, nu))
        if self.gate is not None and d2 > self.gate:
            if not with_bias:
                self.rejected += 1
            return UpdateResult(False, d2)
        if dependent is not None and np.any(dependent):  # split CI: the prediction's tracked split, R = R_d + R_i
            self.state, self.cov, self.cov_independent = _intersect(
                self.state, self.cov, nu, rr, self.cov_independent, dependent, self.cov_independent
            )
        elif intersect and dependent is None:  # plain CI: all of the prediction and all of R may be correlated
            self.state, self.cov, self.cov_independent = _intersect(
                self.state, self.cov, nu, rr, np.zeros_like(self.cov), rr, self.cov_independent
            )
        else:  # independent (R_d = 0 included: nothing can be correlated)
            self.state, self.cov, self.cov_independent = _kalman(self.state, self.cov, h, nu, rr, self.cov_independent)
        return UpdateResult(True, d2)

    def reset_at(self, z: ArrayLike, r: ArrayLike) -> None:
        """Relocalize: the pose becomes the GNSS fix z minus the bias estimate, with the fix's
        covariance r plus the bias's (x = z − b − v, so the pose is anti-correlated with the bias);
        the rejection streak ends."""
        zz = np.asarray(z, dtype=np.float64).reshape(3)
        rr = np.asarray(r, dtype=np.float64).reshape(3, 3)
        n = self.state.size
        cov = np.zeros((n, n))
        rest = slice(3, n)  # bias and odometry errors keep their covariance
        ind = np.zeros((n, n))  # the fix's noise is independent; the bias's split is carried over
        cov[rest, rest] = self.cov[rest, rest]
        ind[rest, rest] = self.cov_independent[rest, rest]
        if self.bias_model is not None:
            b = self._b
            self.state[:3] = zz - self.state[b]
            for new, old in ((cov, self.cov), (ind, self.cov_independent)):
                new[:3, :3] = rr + old[b, b]
                new[:3, 3:] = -old[b, 3:]
                new[3:, :3] = -old[3:, b]
        else:
            self.state[:3] = zz
            cov[:3, :3] = rr
            ind[:3, :3] = rr
        self.state[2] = float(wrap_angle(self.state[2]))
        self.cov = 0.5 * (cov + cov.T)
        self.cov_independent = 0.5 * (ind + ind.T)
        self.rejected_in_a_row = 0


def _kalman(
    x: NDArray[np.float64],
    p: NDArray[np.float64],
    h: NDArray[np.float64],
    nu: NDArray[np.float64],
    r: NDArray[np.float64],
    p_ind: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """One Kalman update (Joseph form) of (x, P) by innovation ν with measurement matrix H and noise R
    (independent of everything) → (x, P, P's independent part: ``p_ind`` updated the same way)."""
    s = h @ p @ h.T + r
    k = np.linalg.solve(s.T, (p @ h.T).T).T  # P Hᵀ S⁻¹
    x2 = x + k @ nu
    x2[2] = float(wrap_angle(x2[2]))
    ik = np.eye(x.size) - k @ h
    p2 = ik @ p @ ik.T + k @ r @ k.T
    p2 = 0.5 * (p2 + p2.T)
    return x2, p2, _inside(p2, ik @ p_ind @ ik.T + k @ r @ k.T)


def _inside(p: NDArray[np.float64], p_ind: NDArray[np.float64]) -> NDArray[np.float64]:
    """The independent part ``p_ind`` (symmetrized) shrunk, where needed, until P − P_i is positive
    semidefinite: the largest s ≤ 1 with s·P_i ≤ P (treating more of P as dependent is conservative)."""
    p_ind = 0.5 * (p_ind + p_ind.T)
    w, v = np.linalg.eigh(0.5 * (p + p.T))
    if w[0] <= 0:
        return np.zeros_like(p_ind)
    root = v @ np.diag(w**-0.5) @ v.T  # P^(-1/2)
    top = float(np.linalg.eigvalsh(root @ p_ind @ root)[-1])
    out: NDArray[np.float64] = p_ind if top <= 1.0 else p_ind / top
    return out


def _observed(r: NDArray[np.float64], p_pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows (unit vectors in pose-error space) of the directions a pose measurement with covariance r
    informs: r's eigenvectors whose variance is below :data:`BLIND_RATIO` times the prior's along them
    (a DoF the camera does not see, e.g. along a straight road under ``echo``, carries < 1 % of it)."""
    w, v = np.linalg.eigh(0.5 * (r + r.T))
    keep = [i for i in range(3) if w[i] < BLIND_RATIO * float(v[:, i] @ p_pose @ v[:, i])]
    out: NDArray[np.float64] = v[:, keep].T
    return out


BLIND_RATIO = 100.0  # a measured direction whose variance exceeds the prior's 100-fold is not fused by CI


def _intersect(
    x: NDArray[np.float64],
    p: NDArray[np.float64],
    nu: NDArray[np.float64],
    r: NDArray[np.float64],
    p_ind: NDArray[np.float64],
    r_dep: NDArray[np.float64],
    p_ind_track: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Fuse a pose measurement (innovation ν, covariance r) by (split) covariance intersection **of the
    part of the state it observes** → (x, P, P's tracked independent part).

    Split CI: ``p_ind`` is the independent part P_i of P used in the fusion (zeros: all of P may be
    correlated, plain CI), ``r_dep`` the dependent part R_d of r (r: plain CI); on y the fusion is
    of P_yy,d/ω + P_yy,i with R_d/(1 − ω) + R_i. ``p_ind_track``: the filter's tracked P_i, updated as
    the covariance of the posterior error's component driven by P_i and R_i (L P_i Lᵀ + M R_i Mᵀ with
    L = I − K₀GT, M = K₀G), shrunk inside P (:func:`_inside`).

    The observed part: y = T e, T the directions r informs (:func:`_observed`). CI bounds the
    unknown correlation of the measurement's error with y's (P_yy/ω, r_y/(1 − ω), ω minimising the
    det of the updated pose covariance); the rest of the state moves through its regression on y,
    e = K₀ y + e⊥ with K₀ = P Tᵀ P_yy⁻¹ and e⊥ uncorrelated with y — so what the measurement cannot see
    (a GNSS bias learned across the road before a turn, the pose along a road the camera is blind
    to) keeps its covariance P − K₀ P_yy K₀ᵀ and is not inflated by 1/ω. (Full-state CI inflated it
    at every frame: with a blind DoF the filter forgot every turn's evidence, and could diverge.)
    Consistent whenever the measurement's error is correlated with the state's only through y; with
    every DoF observed and no bias state it is the plain CI of the pose."""
    n = x.size
    obs = _observed(r, p[:3, :3])
    if obs.shape[0] == 0:
        return x, p, p_ind_track
    t = np.zeros((obs.shape[0], n))
    t[:, :3] = obs
    pyy = t @ p @ t.T
    pyy_i = t @ p_ind @ t.T
    pyy_d = pyy - pyy_i
    ry_d = obs @ r_dep @ obs.T
    ry_i = obs @ (r - r_dep) @ obs.T
    k0 = np.linalg.solve(pyy, (p @ t.T).T).T  # P Tᵀ P_yy⁻¹
    nu_y = obs @ nu

    def post(w: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        pw = pyy_d / w + pyy_i if w > 0.0 else pyy_i  # ω = 0 only where P_yy,d = 0, ω = 1 where R_d = 0
        rw = ry_d / (1.0 - w) + ry_i if w < 1.0 else ry_i
        gain = np.linalg.solve((pw + rw).T, pw.T).T
        return gain, (np.eye(len(pyy)) - gain) @ pw

    def cost(w: float) -> float:
        pose = p[:3, :3] - k0[:3] @ (pyy - post(w)[1]) @ k0[:3].T
        return float(np.linalg.slogdet(0.5 * (pose + pose.T))[1])

    # nothing dependent on one side: nothing can be correlated, the Kalman update (of the split) is exact
    if not np.any(ry_d):
        w = 1.0
    elif np.all(np.abs(pyy_d) <= 1e-12 * np.abs(pyy).max()):
        w = 0.0
    else:
        w = _golden(cost)
    gain, pyy_post = post(w)
    x2 = x + k0 @ (gain @ nu_y)
    x2[2] = float(wrap_angle(x2[2]))
    p2 = p - k0 @ (pyy - 0.5 * (pyy_post + pyy_post.T)) @ k0.T
    p2 = 0.5 * (p2 + p2.T)
    m = k0 @ gain
    ell = np.eye(n) - m @ t
    return x2, p2, _inside(p2, ell @ p_ind_track @ ell.T + m @ ry_i @ m.T)


def _golden(cost: Callable[[float], float]) -> float:
    """The covariance-intersection weight ω ∈ (0, 1) minimising ``cost`` (golden-section search; the
    determinant is unimodal in ω)."""
    lo, hi = 1e-3, 1.0 - 1e-3
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = cost(a), cost(b)
    for _ in range(40):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = cost(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = cost(b)
    return 0.5 * (lo + hi)
