"""The measurement a frame's model output becomes in the filter: σ calibrated, correlation handled.

:func:`measurement` applies, in the crop frame, a :class:`~uvilar.calibration.Calibration` (σ' =
√((s·σ)² + f²)) and ``sigma_scale`` (mode ``sigma``; mode ``fixed`` uses its fixed σ), then the
tracking config's ``correlation`` (see :mod:`uvilar.tracking.run`): ``inflate`` multiplies σ by
√((1 + ρ)/(1 − ρ)); ``echo`` divides the pose and σ by the calibration's echo gain c (at least
:data:`MIN_ECHO_GAIN`) and scales σ by its residual scale; ``independent`` and ``intersect``
(handled in the update) leave them as they are.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from uvilar.calibration import Calibration

if TYPE_CHECKING:
    from uvilar.tracking.run import TrackConfig

MIN_ECHO_GAIN = 0.05  # below it a DoF of the model's output is taken as carrying (almost) nothing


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
    elif config.correlation == "echo":
        assert cal is not None  # checked by track_dataset
        gain = np.maximum(np.asarray(cal.echo_gain), MIN_ECHO_GAIN)
        z = z / gain
        used = used * np.asarray(cal.echo_scale) / gain
    return z, used
