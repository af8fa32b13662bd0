"""The measurement a frame's model output becomes in the filter: σ calibrated, correlation handled.

:func:`measurement` applies, in the crop frame, a :class:`~uvilar.calibration.Calibration` (σ' =
√((s·σ)² + f²)) and ``sigma_scale`` (mode ``sigma``; mode ``fixed`` uses its fixed σ), then the
tracking config's ``correlation`` (see :mod:`uvilar.tracking.run`): ``inflate`` multiplies σ by
√((1 + ρ)/(1 − ρ)); ``echo`` (and ``echo-intersect``, then fused by covariance intersection) divides the
pose and σ by the calibration's echo gain c and scales σ by its residual scale — and a DoF whose gain
is below :data:`MIN_ECHO_GAIN` carries nothing (the crop's
centre with σ :data:`NO_INFORMATION`): dividing a nearly blind output by a small gain would turn its
small, slowly varying offsets into large ones that consecutive frames repeat; ``independent`` and
``intersect`` (handled in the update) leave pose and σ as they are.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from uvilar.calibration import Calibration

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
    elif config.correlation in ECHO_MODES:
        assert cal is not None  # checked by track_dataset
        gain = np.asarray(cal.echo_gain, dtype=np.float64)
        blind = gain < MIN_ECHO_GAIN
        seen = np.where(blind, 1.0, gain)
        z = np.where(blind, 0.0, z / seen)
        used = np.where(blind, NO_INFORMATION, used * np.asarray(cal.echo_scale) / seen)
    return z, used
