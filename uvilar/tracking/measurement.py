"""The measurement a frame's model output becomes in the filter: σ calibrated, correlation handled.

:func:`measurement` applies, in the crop frame, a :class:`~uvilar.calibration.Calibration` (σ' =
√((s·σ)² + f²)) and ``sigma_scale`` (mode ``sigma``; mode ``fixed`` uses its fixed σ), then the
tracking config's ``correlation`` (see :mod:`uvilar.tracking.run`): ``inflate`` multiplies σ by
√((1 + ρ)/(1 − ρ)); ``echo`` (and ``echo-intersect``, then fused by covariance intersection) divides the
pose and σ by the calibration's echo gain c and scales σ by its residual scale — and a DoF whose gain
is below :data:`MIN_ECHO_GAIN` carries nothing (the crop's
centre with σ :data:`NO_INFORMATION`): dividing a nearly blind output by a small gain would turn its
small, slowly varying offsets into large ones that consecutive frames repeat; ``independent`` and
``intersect`` (handled in the update) leave pose and σ as they are; so does ``split-intersect``, except that a
DoF whose echo gain is below :data:`MIN_ECHO_GAIN` carries nothing, as under ``echo``: there the model
returns its crop's centre, so closed loop its error *is* the prediction's, and the σ fitted for it open loop
(the spread of the validation set's prior offsets) bounds nothing — fused, even by covariance intersection,
it would hold the filter's covariance at that σ while the true error is, e.g., a GNSS bias along the road.

:func:`dependent_fraction` is the share d of each DoF's variance (crop frame) that ``split-intersect``
fuses as possibly correlated with the prediction (R_d = d R, R_i = (1 − d) R; :func:`split_covariance`):

* the lag-1 autocorrelation ρ of the model's normalized errors on validation drives (the
  calibration's, or the config's ``rho``) gives d ≥ |ρ|. Model the error as a part shared between
  consecutive frames plus a white part: the lag-1 covariance of e is then exactly the shared part's
  variance, ρ R, so the shared part is ρ R and the white part (1 − ρ) R — the split of a
  slowly varying plus white error, and conservative for an AR(1) error (its innovation is
  (1 − ρ²) R ≥ (1 − ρ) R). A negative ρ (alternating errors) is no shared part, but |ρ| keeps it
  dependent rather than trust it;
* the calibration's echo gain g gives d ≥ 1 − g: closed loop the crop is cut around the prediction,
  and a model whose output follows the true offset from the crop centre with gain g returns a
  share 1 − g of the prediction's error as its own (the regression coefficient of its error on the
  prediction's) — correlated with the prediction whatever ρ was measured open loop. A DoF the model
  sees (the demo models: across the road, g ≈ 0.9) is then split by ρ; one it barely sees (g < 1/4)
  carries nothing at all (:func:`measurement`).

Without a calibration d = 1: split CI is then covariance intersection (nothing is known to be
independent).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from uvilar.calibration import Calibration
from uvilar.tracking.filter import measurement_covariance

if TYPE_CHECKING:
    from uvilar.tracking.run import TrackConfig

ECHO_MODES = ("echo", "echo-intersect")  # correlation modes that apply the calibration's echo gain
MIN_ECHO_GAIN = 0.25  # below it a DoF of the model's output is taken as carrying nothing
NO_INFORMATION = np.array([1e3, 1e3, np.pi])  # σ (m, m, rad) of a DoF that carries nothing


def measurement(
    config: TrackConfig,
    cal: Calibration | None,
    pose_crop: NDArray[np.float64],
    sigma: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The model's pose (crop frame) and the σ to fuse, after calibration and the correlation handling."""
    if config.mode == "fixed":
        used = np.asarray(config.fixed_sigma, dtype=np.float64)
    else:
        used = (cal.apply(sigma) if cal is not None else sigma) * np.asarray(config.sigma_scale)
    z = np.asarray(pose_crop, dtype=np.float64).copy()
    if config.correlation == "inflate":
        rho = np.asarray(config.rho if config.rho is not None else (cal.autocorrelation if cal else (0, 0, 0)))
        rho = np.clip(rho, 0.0, 0.95)
        used = used * np.sqrt((1 + rho) / (1 - rho))
    elif config.correlation == "split-intersect" and cal is not None:
        blind = np.asarray(cal.echo_gain, dtype=np.float64) < MIN_ECHO_GAIN
        z = np.where(blind, 0.0, z)
        used = np.where(blind, NO_INFORMATION, used)
    elif config.correlation in ECHO_MODES:
        assert cal is not None  # checked by track_dataset
        gain = np.asarray(cal.echo_gain, dtype=np.float64)
        blind = gain < MIN_ECHO_GAIN
        seen = np.where(blind, 1.0, gain)
        z = np.where(blind, 0.0, z / seen)
        used = np.where(blind, NO_INFORMATION, used * np.asarray(cal.echo_scale) / seen)
    return z, used


def dependent_fraction(config: TrackConfig, cal: Calibration | None) -> NDArray[np.float64]:
    """d per DoF (x, y, yaw, crop frame) in [0, 1]: max(|ρ|, 1 − g) from the calibration's lag-1
    autocorrelation ρ (or the config's ``rho``) and echo gain g (module docstring); 1 without either."""
    if config.rho is not None:
        rho = np.abs(np.asarray(config.rho, dtype=np.float64))
    elif cal is not None:
        rho = np.abs(np.asarray(cal.autocorrelation, dtype=np.float64))
    else:
        return np.ones(3)
    gain = np.asarray(cal.echo_gain if cal is not None else (1.0, 1.0, 1.0), dtype=np.float64)
    out: NDArray[np.float64] = np.clip(np.maximum(rho, 1.0 - np.clip(gain, 0.0, 1.0)), 0.0, 1.0)
    return out


def split_covariance(
    sigma: NDArray[np.float64], fraction: NDArray[np.float64], frame_yaw_rad: float, floor: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(R, R_d): the world covariance of σ (crop frame at ``frame_yaw_rad``, each σ at least ``floor``)
    and its dependent part, ``fraction`` of each DoF's variance, rotated like R (so 0 ≤ R_d ≤ R)."""
    r = measurement_covariance(sigma, frame_yaw_rad, floor)  # refuses a σ that is not finite and ≥ 0
    s = np.maximum(np.asarray(sigma, dtype=np.float64).reshape(3), floor)
    rd = measurement_covariance(s * np.sqrt(fraction), frame_yaw_rad, np.zeros(3))
    return r, rd
