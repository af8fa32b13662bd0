"""Frames: camera views and (when known) the ground-truth vehicle pose of one moment of a drive.

A :class:`Frame` is source-agnostic: nuScenes, KITTI, users' own data and (later) the
simulator all produce the same record. Conventions (DESIGN.md, :mod:`uvilar.batch`):

- camera frame: OpenCV (x right, y down, z forward); ``intrinsics`` are pixel
  intrinsics of the image file as stored on disk (pixel centres at integer + 0.5 is the
  cv2 convention the loader keeps when resizing);
- vehicle frame: x forward, y left, z up (metres); ``cam_to_vehicle`` maps camera
  coordinates to vehicle coordinates;
- world frame: the tile store's CRS (x east, y north, metres); ``vehicle_to_world`` is
  the full SE(3) ground-truth pose, ``pose`` its 3-DoF (x_m, y_m, yaw_rad) with yaw
  counter-clockwise from +x (east).

A frame of a user's own drive may have no ground truth (``has_gt`` False: only a recorded GNSS
prior is known, see :mod:`uvilar.datasets.custom`). Its ``vehicle_to_world`` is then all NaN in
memory and ``null`` on disk (``Frame.to_dict``), and reading ``pose`` raises a UvilarError, so
code that needs ground truth fails loudly instead of computing with NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uvilar.errors import UvilarError
from uvilar.geometry import rigid, wrap_angle, yaw_from_rotation

# the rotation taking OpenCV camera axes to vehicle axes for a level, forward-looking camera:
# camera z (forward) → vehicle x, camera x (right) → vehicle −y, camera y (down) → vehicle −z
CV_CAMERA_TO_VEHICLE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# the vehicle_to_world of a frame without ground truth (has_gt False)
NO_POSE = np.full((4, 4), np.nan)


def _matrix(value: ArrayLike, shape: tuple[int, ...], name: str) -> NDArray[np.float64]:
    m = np.asarray(value, dtype=np.float64)
    if m.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {m.shape}")
    return m


def pose_problem(vehicle_to_world: ArrayLike) -> str | None:
    """Why a 4×4 pose is not a valid rigid transform (``None`` when it is).

    Checks finiteness, orthonormality (1e-3) and a proper rotation (det = +1), so that
    corrupted or NaN poses are skipped with a reason instead of producing garbage samples.
    """
    t = np.asarray(vehicle_to_world, dtype=np.float64)
    if t.shape != (4, 4):
        return f"pose has shape {t.shape}, expected (4, 4)"
    if not np.all(np.isfinite(t)):
        return "pose has non-finite values"
    r = t[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-3):
        return "rotation is not orthonormal"
    if np.linalg.det(r) < 0:
        return "rotation is a reflection (det < 0)"
    if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0]):
        return "last row of the pose is not [0, 0, 0, 1]"
    return None


def se3_to_pose(vehicle_to_world: ArrayLike) -> NDArray[np.float64]:
    """4×4 vehicle→world transform → 3-DoF pose (x_m, y_m, yaw_rad) of the vehicle."""
    t = np.asarray(vehicle_to_world, dtype=np.float64)
    return np.array([t[0, 3], t[1, 3], float(yaw_from_rotation(t[:3, :3]))])


def rotation_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> NDArray[np.float64]:
    """R = Rz(yaw) · Ry(pitch) · Rx(roll): the x-forward/y-left/z-up body convention."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    result: NDArray[np.float64] = rz @ ry @ rx
    return result


def camera_mount(
    roll_rad: float, pitch_rad: float, yaw_rad: float, position_m: ArrayLike = (0.0, 0.0, 0.0)
) -> NDArray[np.float64]:
    """float64[4, 4] camera→vehicle of an OpenCV camera (x right, y down, z forward) turned by
    roll, pitch and yaw (:func:`rotation_rpy`, all 0: level and looking forward) and placed at
    ``position_m`` (x forward, y left, z up; metres) in the vehicle frame."""
    return rigid(rotation_rpy(roll_rad, pitch_rad, yaw_rad) @ CV_CAMERA_TO_VEHICLE, position_m)


@dataclass(frozen=True, eq=False)
class Camera:
    """One camera view of a frame.

    ``intrinsics``: float64[3, 3] pixels; ``cam_to_vehicle``: float64[4, 4] (metres);
    ``image_path``: absolute, or relative to the sample set's ``data_root``.
    """

    name: str
    image_path: str
    intrinsics: NDArray[np.float64]
    cam_to_vehicle: NDArray[np.float64]
    width_px: int
    height_px: int
    timestamp_s: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "intrinsics", _matrix(self.intrinsics, (3, 3), "intrinsics"))
        object.__setattr__(self, "cam_to_vehicle", _matrix(self.cam_to_vehicle, (4, 4), "cam_to_vehicle"))

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "image_path": self.image_path,
            "intrinsics": self.intrinsics.tolist(),
            "cam_to_vehicle": self.cam_to_vehicle.tolist(),
            "width_px": self.width_px,
            "height_px": self.height_px,
            "timestamp_s": self.timestamp_s,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Camera:
        ts = d.get("timestamp_s")
        return cls(
            name=str(d["name"]),
            image_path=str(d["image_path"]),
            intrinsics=np.asarray(d["intrinsics"], dtype=np.float64),
            cam_to_vehicle=np.asarray(d["cam_to_vehicle"], dtype=np.float64),
            width_px=int(d["width_px"]),
            height_px=int(d["height_px"]),
            timestamp_s=None if ts is None else float(ts),
        )


@dataclass(frozen=True, eq=False)
class Frame:
    """Camera views plus the ground-truth vehicle pose in the store's CRS.

    ``frame_id`` is stable across runs (e.g. ``nuscenes/<sample_token>``,
    ``kitti/<drive>/<index>``); ``sequence`` groups frames of one drive (nuScenes scene
    name, KITTI drive) for the correlated noise model; ``location`` selects the store
    (nuScenes location, KITTI date, custom ``location`` column); ``meta`` keeps source ids.
    ``has_gt`` False: no ground truth is known; ``vehicle_to_world`` is ignored and held as
    :data:`NO_POSE` (all NaN).
    """

    frame_id: str
    source: str
    cameras: tuple[Camera, ...]
    vehicle_to_world: NDArray[np.float64]
    timestamp_s: float
    sequence: str
    location: str
    meta: dict[str, Any] = field(default_factory=dict)
    has_gt: bool = True

    def __post_init__(self) -> None:
        pose = _matrix(self.vehicle_to_world, (4, 4), "vehicle_to_world") if self.has_gt else NO_POSE.copy()
        object.__setattr__(self, "vehicle_to_world", pose)
        object.__setattr__(self, "cameras", tuple(self.cameras))

    @property
    def pose(self) -> NDArray[np.float64]:
        """3-DoF ground truth (x_m, y_m, yaw_rad) in the store CRS; a UvilarError when ``has_gt`` is False."""
        if not self.has_gt:
            raise UvilarError(
                f"frame {self.frame_id} has no ground-truth pose (a GT-free sample set: only its "
                "recorded prior is known); use a set prepared with ground-truth poses for this"
            )
        p = se3_to_pose(self.vehicle_to_world)
        p[2] = float(wrap_angle(p[2]))
        return p

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame_id": self.frame_id,
            "source": self.source,
            "cameras": [c.to_dict() for c in self.cameras],
            "vehicle_to_world": self.vehicle_to_world.tolist() if self.has_gt else None,
            "pose": self.pose.tolist() if self.has_gt else None,
            "timestamp_s": self.timestamp_s,
            "sequence": self.sequence,
            "location": self.location,
            "meta": self.meta,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Frame:
        """The inverse of :meth:`to_dict`; ``vehicle_to_world: null`` is a frame without ground truth."""
        pose = d["vehicle_to_world"]
        return cls(
            frame_id=str(d["frame_id"]),
            source=str(d["source"]),
            cameras=tuple(Camera.from_dict(c) for c in d["cameras"]),
            vehicle_to_world=NO_POSE if pose is None else np.asarray(pose, dtype=np.float64),
            timestamp_s=float(d["timestamp_s"]),
            sequence=str(d["sequence"]),
            location=str(d["location"]),
            meta=dict(d.get("meta", {})),
            has_gt=pose is not None,
        )


@dataclass(frozen=True)
class Skipped:
    """A frame that was not made into a sample, and why (``reason`` is a short key)."""

    frame_id: str
    reason: str  # "missing_image", "outside_map", "invalid_pose", "missing_oxts", ...
    detail: str = ""

    def to_dict(self) -> dict[str, str]:
        return {"frame_id": self.frame_id, "reason": self.reason, "detail": self.detail}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Skipped:
        return cls(str(d["frame_id"]), str(d["reason"]), str(d.get("detail", "")))


@dataclass(frozen=True)
class AdapterFrames:
    """What a dataset adapter read: the input of :func:`uvilar.datasets.prepare.prepare_sample_set`.

    Every adapter (:func:`uvilar.datasets.nuscenes.nuscenes_frames`,
    :func:`uvilar.datasets.kitti.kitti_frames`, :func:`uvilar.datasets.custom.custom_frames`)
    returns one. ``frames``: the usable frames; ``skipped``: the others, each with its reason;
    ``split_of``: frame id → split name where the source assigns splits (nuScenes' official ones;
    empty otherwise); ``priors``: frame id → (x_m, y_m, yaw_rad) in the store CRS where the source
    fixes the priors (a KITTI split file's shifts, a GNSS log's fixes), None where they are to be
    drawn; ``prior_sigmas``: frame id → (sigma_m, sigma_yaw_rad) of a recorded prior (NaN where
    not recorded), for the frames whose source gives a σ.
    """

    frames: list[Frame]
    skipped: list[Skipped]
    split_of: dict[str, str] = field(default_factory=dict)
    priors: dict[str, NDArray[np.float64]] | None = None
    prior_sigmas: dict[str, NDArray[np.float64]] = field(default_factory=dict)
