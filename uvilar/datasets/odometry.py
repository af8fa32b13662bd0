"""Vehicle odometry between consecutive frames: measured rates → relative motion, with seeded noise.

A frame's odometry is the motion since the previous frame of its sequence, in the previous
frame's vehicle frame (x forward, y left): ``(dx_m, dy_m, dyaw_rad, dt_s)``; the first frame
of a sequence has none. It is what a car knows without a map: wheel speed and yaw rate
integrated over ``dt`` (a constant-curvature arc per interval, exact for a circular arc).

Where the rates come from (per sequence, :func:`sequence_odometry`):

* ``rates`` — the frames carry measured rates in ``meta``: ``odom_speed_mps`` and
  ``odom_yaw_rate_rps`` (KITTI: OXTS ``vf``/``vl`` and ``wu``; custom data: optional
  columns). The mean of the two ends of each interval is integrated, as recorded (they are
  real sensor readings; no noise is added).
* ``poses`` — otherwise the rates are derived from consecutive ground-truth poses
  (the simulator, nuScenes ego poses) and corrupted by :class:`OdometryNoise`: a per-sequence
  speed scale error and yaw-rate bias, plus white noise on both — the errors of wheel
  encoders and a MEMS gyro. With zero noise the integrated motion equals the true relative
  motion up to the interval's sideslip.

Every draw comes from ``default_rng([seed, hash(sequence)])``: a sequence's odometry does
not depend on the other sequences or on frame order.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from uvilar.config import parse_config
from uvilar.datasets.frames import Frame
from uvilar.errors import UvilarError
from uvilar.geometry import relative, wrap_angle

SPEED_KEY, YAW_RATE_KEY = "odom_speed_mps", "odom_yaw_rate_rps"


@dataclass(frozen=True)
class OdometryNoise:
    """Errors of rates derived from ground truth (the ``poses`` source); all ≥ 0.

    speed_scale_sd: std of the per-sequence relative scale error of the wheel speed (tyre radius);
    speed_sd_mps: white noise on the speed per interval; yaw_rate_bias_sd_rps: std of the
    per-sequence gyro bias; yaw_rate_sd_rps: white noise on the yaw rate per interval.
    """

    speed_scale_sd: float = 0.01
    speed_sd_mps: float = 0.05
    yaw_rate_bias_sd_rps: float = 0.002
    yaw_rate_sd_rps: float = 0.005

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not (np.isfinite(v) and v >= 0):
                raise UvilarError(f"odometry noise {k} = {v!r} must be a finite number ≥ 0")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> OdometryNoise:
        """From ``--odometry-param`` pairs or a manifest's record; unknown keys are refused."""
        return parse_config(cls, d, "odometry noise", "parameter")

    def params(self) -> dict[str, float]:
        return asdict(self)


def integrate_arc(
    speed_mps: NDArray[np.float64], yaw_rate_rps: NDArray[np.float64], dt_s: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Constant speed and yaw rate over each interval → [N, 3] motion (dx, dy, dyaw) in the frame
    at the interval's start: an arc of length v·dt turning by ω·dt (chord at half the turn)."""
    dyaw = yaw_rate_rps * dt_s
    half = 0.5 * dyaw
    chord = speed_mps * dt_s * np.sinc(half / np.pi)  # 2·sin(θ/2)/θ · v·dt
    return np.stack([chord * np.cos(half), chord * np.sin(half), dyaw], axis=-1)


def rates_from_poses(
    poses: NDArray[np.float64], dt_s: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Consecutive poses [N + 1, 3] and intervals [N] → (speed, yaw rate) [N] of the arc through them
    (signed: reversing gives a negative speed)."""
    rel = relative(poses[:-1], poses[1:])
    dyaw = rel[:, 2]
    chord = np.hypot(rel[:, 0], rel[:, 1])
    sign = np.where(rel[:, 0] < 0, -1.0, 1.0)
    length = sign * chord / np.sinc(0.5 * dyaw / np.pi)
    return length / dt_s, dyaw / dt_s


def _ordered(frames: Sequence[Frame]) -> dict[str, list[int]]:
    by_seq: dict[str, list[int]] = defaultdict(list)
    for i, f in enumerate(frames):
        by_seq[f.sequence].append(i)
    return {s: sorted(idx, key=lambda i: (frames[i].timestamp_s, frames[i].frame_id)) for s, idx in by_seq.items()}


def sequence_odometry(
    frames: Sequence[Frame], noise: OdometryNoise, seed: int, strict: bool = True
) -> tuple[list[NDArray[np.float64] | None], dict[str, int]]:
    """Odometry of every frame ((dx, dy, dyaw, dt) or None for a sequence's first frame) and how
    many sequences took each source ({"rates": n, "poses": m, "unordered": k}).

    Timestamps that do not increase within a sequence (odometry needs dt > 0) raise a
    UvilarError naming the frame, or with ``strict=False`` leave that sequence without odometry
    (counted as ``unordered``); non-finite measured rates raise, or with ``strict=False`` the
    sequence's odometry comes from its poses."""
    from uvilar.datasets.noise import stable_hash

    out: list[NDArray[np.float64] | None] = [None] * len(frames)
    sources = {"rates": 0, "poses": 0, "unordered": 0}
    for seq, idx in _ordered(frames).items():
        if len(idx) < 2:
            continue
        t = np.array([frames[i].timestamp_s for i in idx], dtype=np.float64)
        dt = np.diff(t)
        bad = np.flatnonzero(~(dt > 0))
        if bad.size:
            if not strict:
                sources["unordered"] += 1
                continue
            k = int(bad[0]) + 1
            raise UvilarError(
                f"sequence {seq!r}: frame {frames[idx[k]].frame_id} has timestamp {t[k]!r} not after "
                f"the previous frame's {t[k - 1]!r}; odometry needs increasing timestamps "
                "(fix the timestamps or give each drive its own sequence)"
            )
        measured = all(SPEED_KEY in frames[i].meta and YAW_RATE_KEY in frames[i].meta for i in idx)
        if measured:
            v = np.array([float(frames[i].meta[SPEED_KEY]) for i in idx])
            w = np.array([float(frames[i].meta[YAW_RATE_KEY]) for i in idx])
            nonfinite = np.flatnonzero(~(np.isfinite(v) & np.isfinite(w)))
            if nonfinite.size and strict:
                raise UvilarError(
                    f"frame {frames[idx[int(nonfinite[0])]].frame_id} has non-finite odometry rates "
                    f"({SPEED_KEY}, {YAW_RATE_KEY}); fix or drop them"
                )
            measured = not nonfinite.size  # not strict: fall back to the poses
        if measured:
            motion = integrate_arc(0.5 * (v[1:] + v[:-1]), 0.5 * (w[1:] + w[:-1]), dt)
            sources["rates"] += 1
        else:
            poses = np.array([frames[i].pose for i in idx])
            v, w = rates_from_poses(poses, dt)
            rng = np.random.default_rng([int(seed), stable_hash(f"odometry:{seq}")])
            scale = 1.0 + rng.normal(0.0, noise.speed_scale_sd)
            bias = rng.normal(0.0, noise.yaw_rate_bias_sd_rps)
            v = v * scale + rng.normal(0.0, noise.speed_sd_mps, size=v.shape)
            w = w + bias + rng.normal(0.0, noise.yaw_rate_sd_rps, size=w.shape)
            motion = integrate_arc(v, w, dt)
            sources["poses"] += 1
        for k in range(1, len(idx)):
            m = motion[k - 1]
            out[idx[k]] = np.array([m[0], m[1], float(wrap_angle(m[2])), dt[k - 1]])
    return out, sources


def odometry_record(noise: OdometryNoise, seed: int, sources: dict[str, int]) -> dict[str, Any]:
    """The manifest's ``odometry`` entry."""
    return {"name": "wheel_gyro", "seed": int(seed), "params": noise.params(), "sources": dict(sources)}
