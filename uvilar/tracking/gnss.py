"""A GNSS receiver's noise as the tracking filter models it, from a sample set's noise record.

Each frame's recorded GNSS prior is a second measurement of the pose (:mod:`uvilar.tracking.run`,
``gnss="every-frame"``): ``fine`` / ``reloc`` — uniform offsets, σ = bound/√3 along and across the
fix's heading; ``gaussian`` — its σ; ``drift`` — its white noise, with the Gauss–Markov bias (σ, τ of
the record) as three more filter states (:class:`~uvilar.tracking.filter.GnssBias`); priors that were
not drawn by a known model (a GNSS log's, a split file's) — a uniform draw over the set's search region.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from uvilar.errors import UvilarError
from uvilar.tracking.filter import GnssBias, measurement_covariance


@dataclass(frozen=True)
class GnssNoise:
    """One GNSS fix's noise: white σ (x, y m along / across the fix's heading, yaw rad) and the bias
    process (None: the errors of consecutive fixes are independent)."""

    sigma: tuple[float, float, float]
    bias: GnssBias | None = None

    def covariance(self, fix: NDArray[np.float64]) -> NDArray[np.float64]:
        """The white noise's 3×3 world covariance at the fix's heading."""
        return measurement_covariance(self.sigma, float(fix[2]), floor=(1e-3, 1e-3, 1e-5))


def gnss_noise(record: Mapping[str, Any] | None, search_radius_m: float, search_yaw_deg: float) -> GnssNoise:
    """The GNSS noise of a sample set's noise record (``noise {name, params}``, module docstring);
    for priors that were not drawn by a known model (a GNSS log's, a split file's) a uniform draw over
    the set's search region."""
    from uvilar.datasets.noise import DriftNoise, GaussianNoise, UniformNoise, get_noise_model

    def uniform(r_m: float, yaw_deg: float) -> GnssNoise:
        return GnssNoise((r_m / math.sqrt(3), r_m / math.sqrt(3), math.radians(yaw_deg) / math.sqrt(3)))

    name = str((record or {}).get("name", ""))
    try:
        model = get_noise_model(name, dict((record or {}).get("params") or {}))
    except (UvilarError, TypeError, ValueError):
        return uniform(max(search_radius_m, 0.1), max(search_yaw_deg, 0.1))
    if isinstance(model, UniformNoise):
        return uniform(max(model.config.max_translation_m, 0.05), max(model.config.max_yaw_deg, 0.05))
    if isinstance(model, GaussianNoise):
        c = model.config
        return GnssNoise((max(c.sigma_m, 0.03), max(c.sigma_m, 0.03), math.radians(max(c.sigma_yaw_deg, 0.03))))
    if isinstance(model, DriftNoise):
        d = model.config
        bias = GnssBias(
            sigma_m=max(d.bias_sigma_m, 0.01),
            tau_s=max(d.bias_tau_s, 1e-3),
            sigma_yaw_rad=math.radians(max(d.yaw_bias_sigma_deg, 0.01)),
            tau_yaw_s=max(d.yaw_tau_s, 1e-3),
        )
        white = max(d.white_sigma_m, 0.02)
        return GnssNoise((white, white, math.radians(max(d.yaw_white_sigma_deg, 0.02))), bias)
    return uniform(max(search_radius_m, 0.1), max(search_yaw_deg, 0.1))
