"""Sequential localization: an SE(2) EKF that fuses a model's per-frame poses and σ with odometry and GNSS.

* :mod:`uvilar.tracking.filter` — the filter (with an optional GNSS bias state), motion noise,
  measurement covariance, covariance intersection.
* :mod:`uvilar.tracking.gnss` — a set's GNSS noise record as the filter's GNSS measurement model.
* :mod:`uvilar.tracking.measurement` — a model output as a measurement: σ calibrated, correlation handled.
* :mod:`uvilar.tracking.run` — closed- and open-loop tracking of a sample set's drives, lost and found
  (``uvilar track``).
* :mod:`uvilar.tracking.metrics` — errors per drive, lost frames and recovery, NEES (from :mod:`uvilar.metrics`).
* :mod:`uvilar.tracking.plot` — trajectories and error bands.
"""
