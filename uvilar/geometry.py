"""SE(2) pose helpers shared by datasets, models and metrics.

Conventions (DESIGN.md): world frame x east, y north (metres); yaw in radians,
counter-clockwise from +x (east). Vehicle frame: x forward, y left.
A pose is ``(x_m, y_m, yaw_rad)``; arrays of poses are ``[..., 3]``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def wrap_angle(angle_rad: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles to [-pi, pi)."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def compose(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Pose composition ``a ∘ b``: ``b`` expressed in ``a``'s frame, mapped to ``a``'s parent.

    a, b: [..., 3] poses. Returns [..., 3].
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def inverse(a: ArrayLike) -> NDArray[np.float64]:
    """Inverse pose: ``compose(inverse(a), a) == identity``. a: [..., 3]."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -(c * a[..., 0] + s * a[..., 1])
    y = -(-s * a[..., 0] + c * a[..., 1])
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def relative(reference: ArrayLike, pose: ArrayLike) -> NDArray[np.float64]:
    """``pose`` expressed in the frame of ``reference`` (both world poses [..., 3])."""
    return compose(inverse(reference), pose)


def rigid(rotation: ArrayLike, translation: ArrayLike = (0.0, 0.0, 0.0)) -> NDArray[np.float64]:
    """A 3×3 rotation and a translation (metres) → the float64[4, 4] rigid transform."""
    t = np.eye(4)
    t[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    t[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return t


def pose_to_se3(pose: ArrayLike, z_m: float = 0.0) -> NDArray[np.float64]:
    """A planar pose (x_m, y_m, yaw_rad) → float64[4, 4] vehicle→world, level, at height ``z_m``
    (0: on the ground). The inverse of :func:`uvilar.datasets.frames.se3_to_pose`."""
    x, y, yaw = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(3))
    c, s = np.cos(yaw), np.sin(yaw)
    return rigid([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], (x, y, z_m))


def yaw_from_rotation(rotation: ArrayLike) -> NDArray[np.float64]:
    """Yaw (rad, CCW from +x) of the forward (+x) axis of 3×3 rotation matrices [..., 3, 3]."""
    r = np.asarray(rotation, dtype=np.float64)
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])
