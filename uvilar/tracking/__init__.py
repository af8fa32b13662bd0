"""Sequential localization: an SE(2) EKF that fuses a model's per-frame poses and σ with odometry.

* :mod:`uvilar.tracking.filter` — the filter, motion noise, measurement covariance, NEES / χ².
* :mod:`uvilar.tracking.run` — closed- and open-loop tracking of a sample set's drives (``uvilar track``).
* :mod:`uvilar.tracking.metrics` — errors per drive, lost frames and recovery, NEES.
* :mod:`uvilar.tracking.plot` — trajectories and error bands.
"""
