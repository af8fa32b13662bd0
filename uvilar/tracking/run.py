"""Sequential localization along drives: a model's per-frame poses fused with odometry and GNSS.

``track_dataset`` runs every drive (frames of one ``sequence``, in time order) of a sample set
frame by frame:

1. At a drive's first frame the filter starts at the recorded GNSS prior (drawn by the set's
   noise model): with ``gnss="every-frame"`` with the covariance of one GNSS fix (the set's noise
   record, :func:`gnss_noise`), with ``"first-frame"`` with that of the set's search region (a
   uniform draw over ±r has σ = r/√3). ``start="reloc"`` (a benchmark setting) starts instead at a
   ``reloc``-sized offset (±30 m, ±30°) from the truth with the covariance of that region.
2. At frame t > 0 the filter predicts with the frame's odometry.
3. **Lost and found** (modes ``sigma`` / ``fixed``): the filter is *lost* when the χ² gate has
   rejected the model's last ``lost_after`` measurements in a row, or when its position σ exceeds the
   search region (``lost_sigma_m``, default the set's search radius: the model cannot be trusted to
   look farther). With ``relocalize`` it then restarts at the frame's GNSS fix (minus the bias
   estimate) with the fix's covariance and, with a relocalization model (``--reloc-checkpoint``: one
   trained for ``reloc``-sized priors), fuses that model's pose from a crop around the fix, ungated.
   The frame's row says ``status``: ``tracking``, ``relocalized`` or ``lost``.
4. **Closed loop** (``loop="closed"``, what a vehicle can do): the map crop is cut around the
   filter's prediction — not around ground truth plus noise. **Open loop** (``"open"``): around
   the recorded prior, as ``uvilar infer`` does; for comparison.
5. The model predicts a pose and σ in the crop; the filter fuses it (``mode``): ``sigma`` — R
   from the model's σ (calibrated by a :class:`~uvilar.calibration.Calibration`, then times
   ``sigma_scale`` per DoF); ``fixed`` — a constant R (the usual practice); ``none`` — no filter:
   the estimate is the measurement itself (and the next crop is centred on it moved by odometry);
   ``odometry`` — dead reckoning from the first GNSS prior, the model's output unused (the
   reference for what the camera adds).
6. **Correlated errors** (``correlation``): consecutive measurement errors are not independent —
   the crop is cut around the prediction, and a model that cannot see along a straight road returns
   the crop's centre, so its error repeats the filter's. ``independent`` fuses them as if they were;
   ``inflate`` multiplies each DoF's variance by (1 + ρ)/(1 − ρ), ρ the lag-1 autocorrelation of the
   normalized errors on validation drives (the calibration's, or ``rho``); ``intersect`` fuses by
   covariance intersection of the part of the state the measurement observes (consistent for any
   correlation with it, conservative; a GNSS bias learned before a turn is kept, see
   :func:`~uvilar.tracking.filter.SE2Filter.update`); ``echo`` takes the
   prediction z (crop frame) as z / c of the truth with σ·k / c, where c is the calibration's gain
   of the prediction on the true offset from the crop centre and k its residual scale (c → 0: the model
   only echoes its crop, and the measurement carries nothing along that DoF); ``echo-intersect``
   applies ``echo`` and fuses what is left by covariance intersection; ``split-intersect`` fuses by
   split covariance intersection (:meth:`~uvilar.tracking.filter.SE2Filter.update` with ``dependent``):
   a share d of each DoF's variance, d = max(|ρ|, 1 − c) from the calibration's lag-1 autocorrelation
   ρ and echo gain c (:func:`~uvilar.tracking.measurement.dependent_fraction`, which says why), is
   fused as possibly correlated with the prediction, the rest as independent — tighter than
   ``intersect`` where the model's errors are partly white; a DoF with c < 1/4, which the model does
   not see, carries nothing (its open-loop σ bounds nothing closed loop; without a calibration it is
   ``intersect``). The default is
   ``intersect``: it needs nothing but the model's σ and is consistent for any model; ``echo``, which
   needs the calibration's gain, is the sharper choice where that was fitted (benchmarks/results/tracking).
7. **GNSS every frame** (``gnss="every-frame"``, modes ``sigma`` / ``fixed``): the frame's recorded
   GNSS prior is a second measurement, with the noise of the set's record (``fine``/``reloc``:
   uniform, σ = bound/√3 in the vehicle frame; ``gaussian``: its σ; ``drift``: its white noise,
   with the Gauss–Markov bias (σ, τ of the record) as three more states, so that the filter learns
   the bias from the model's measurements and removes it from the fixes), gated like the model's.

8. **Odometry errors** (``odometry_errors``, off by default): the per-drive speed scale error and gyro
   bias of the odometry (the set's odometry record's σ) as two more states: modelled as white noise, a
   2 % scale error moves the pose 2 % of the distance along the road, where a camera blind along it and
   a biased receiver cannot see it; as states, the lateral measurements after a turn estimate it.

Rows follow the prediction format of :mod:`uvilar.engine.infer` (``pose_world`` is the
*filtered* pose, ``sigma`` its σ in the crop frame), so ``uvilar evaluate`` scores them, plus
``drive``, ``gnss_prior`` (the recorded prior), ``measurement_world`` / ``measurement_sigma``
(the model's own output; ``measurement_sigma_used``: the σ fused, after calibration and the
correlation handling), ``filter_cov`` (3×3 pose covariance, world), ``accepted`` (None where
nothing is fused: modes ``none`` / ``odometry``) and ``mahalanobis2``, ``gnss_accepted`` /
``gnss_mahalanobis2`` (None where no fix is fused), ``gnss_bias`` (the bias estimate or None),
``odometry_error`` (scale error, gyro bias or None) and
``status``.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from uvilar.batch import Batch, to_world
from uvilar.calibration import Calibration
from uvilar.config import config_to_dict
from uvilar.errors import UvilarError
from uvilar.geometry import compose, relative
from uvilar.model.contract import LocalizationModel
from uvilar.tracking.filter import MotionNoise, OdometryErrors, SE2Filter, measurement_covariance
from uvilar.tracking.gnss import GnssNoise, gnss_noise
from uvilar.tracking.measurement import ECHO_MODES, dependent_fraction, measurement, split_covariance

MODES = ("sigma", "fixed", "none", "odometry")
LOOPS = ("closed", "open")
GNSS_MODES = ("every-frame", "first-frame")
CORRELATIONS = ("independent", "inflate", "intersect", "echo", "echo-intersect", "split-intersect")
STARTS = ("gnss", "reloc")
RELOC_START_M, RELOC_START_DEG = 30.0, 30.0  # the paper's reloc preset: ±30 m, ±30°


@dataclass(frozen=True)
class TrackConfig:
    """How a drive is tracked (recorded in the run's meta; the module docstring says what each does)."""

    mode: str = "sigma"
    loop: str = "closed"
    fixed_sigma: tuple[float, float, float] = (0.5, 0.5, math.radians(1.0))  # m, m, rad (crop frame)
    sigma_floor: tuple[float, float, float] = (0.05, 0.05, math.radians(0.1))
    sigma_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)  # mode sigma: σ_used = scale · σ (after a calibration)
    gate_p: float | None = 0.999  # χ²(3) gate probability; None: every measurement is fused
    motion: MotionNoise = field(default_factory=MotionNoise)
    gnss: str = "every-frame"  # or "first-frame": the GNSS prior only starts the filter
    correlation: str = "intersect"  # consistent whatever the correlation; see the module docstring
    rho: tuple[float, float, float] | None = None  # correlation "inflate": ρ per DoF (None: the calibration's)
    lost_after: int = 3  # consecutive gated measurements that make the filter lost
    lost_sigma_m: float | None = None  # position σ that makes it lost (None: the set's search radius)
    relocalize: bool = True
    start: str = "gnss"  # or "reloc": a reloc-sized start (benchmark setting)
    start_seed: int = 0
    odometry_errors: bool = False  # the odometry's speed scale error and gyro bias as two more states

    def __post_init__(self) -> None:
        choices = (
            ("mode", self.mode, MODES),
            ("loop", self.loop, LOOPS),
            ("gnss", self.gnss, GNSS_MODES),
            ("correlation", self.correlation, CORRELATIONS),
            ("start", self.start, STARTS),
        )
        for what, value, allowed in choices:
            if value not in allowed:
                raise UvilarError(f"tracking {what} {value!r}; choose one of {', '.join(allowed)}")
        if len(self.fixed_sigma) != 3 or not all(math.isfinite(v) and v > 0 for v in self.fixed_sigma):
            raise UvilarError(f"fixed σ must be three positive numbers (m, m, rad), got {self.fixed_sigma}")
        if len(self.sigma_scale) != 3 or not all(math.isfinite(v) and v > 0 for v in self.sigma_scale):
            raise UvilarError(f"σ scale must be three positive numbers (x, y, yaw), got {self.sigma_scale}")
        if self.gate_p is not None and not 0 < self.gate_p < 1:
            raise UvilarError(f"gate probability must be in (0, 1) (or none), got {self.gate_p}")
        if self.rho is not None and (len(self.rho) != 3 or not all(math.isfinite(v) and 0 <= v < 1 for v in self.rho)):
            raise UvilarError(f"ρ must be three numbers in [0, 1) (x, y, yaw), got {self.rho}")
        if self.lost_after < 1:
            raise UvilarError(f"lost after {self.lost_after} gated frames; give a whole number ≥ 1")
        if self.lost_sigma_m is not None and not (math.isfinite(self.lost_sigma_m) and self.lost_sigma_m > 0):
            raise UvilarError(f"lost σ {self.lost_sigma_m} m must be a positive number of metres")

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)


def drives_of(samples: Sequence[Any]) -> dict[str, list[int]]:
    """Indices of the samples of each drive (``frame.sequence``), each in time order; raises for a
    drive whose timestamps do not increase."""
    out: dict[str, list[int]] = defaultdict(list)
    for i, s in enumerate(samples):
        out[s.frame.sequence].append(i)
    for seq, idx in out.items():
        idx.sort(key=lambda i: (samples[i].frame.timestamp_s, samples[i].frame.frame_id))
        t = [samples[i].frame.timestamp_s for i in idx]
        for k in range(1, len(t)):
            if not t[k] > t[k - 1]:
                raise UvilarError(
                    f"drive {seq!r}: frame {samples[idx[k]].frame.frame_id} (t = {t[k]}) is not after "
                    f"the previous frame (t = {t[k - 1]}); tracking needs increasing timestamps"
                )
    return dict(sorted(out.items()))


def _initial_covariance(radius_m: float, yaw_deg: float) -> NDArray[np.float64]:
    s = max(radius_m, 0.1) / math.sqrt(3.0)
    sy = math.radians(max(yaw_deg, 0.1)) / math.sqrt(3.0)
    return np.diag([s * s, s * s, sy * sy])


def _crop_sigma(cov: NDArray[np.float64], frame_yaw: float) -> list[float]:
    """σ (x, y, yaw) of a world covariance in the frame at heading ``frame_yaw``."""
    c, s = math.cos(frame_yaw), math.sin(frame_yaw)
    rot = np.array([[c, s], [-s, c]])  # world → frame
    xy = rot @ cov[:2, :2] @ rot.T
    return [math.sqrt(max(xy[0, 0], 0.0)), math.sqrt(max(xy[1, 1], 0.0)), math.sqrt(max(cov[2, 2], 0.0))]


def _position_sigma(cov: NDArray[np.float64]) -> float:
    """The largest position σ (m) of a pose covariance (the major semi-axis of its 1σ ellipse)."""
    return math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (cov[:2, :2] + cov[:2, :2].T))[-1]), 0.0))


def _reloc_start(sample: Any, seed: int, seq: str) -> NDArray[np.float64]:
    """A reloc-sized start: the truth (the recorded prior in a set without it) moved by a seeded
    uniform offset of ±30 m / ±30° in the vehicle frame."""
    from uvilar.datasets.noise import frame_rng

    rng = frame_rng(seed, f"reloc-start:{seq}")
    t, y = RELOC_START_M, math.radians(RELOC_START_DEG)
    base = sample.frame.pose if sample.frame.has_gt else sample.prior_pose
    return compose(base, np.array([rng.uniform(-t, t), rng.uniform(-t, t), rng.uniform(-y, y)]))


class _Drive:
    """One drive's filter and what the tracker keeps about it."""

    def __init__(self, filt: SE2Filter, gnss: GnssNoise) -> None:
        self.filt, self.gnss = filt, gnss
        self.status = "tracking"
        self.gnss_used = False  # this frame's fix went into a reset already


def _fuse_frame(
    drive: _Drive,
    config: TrackConfig,
    cal: Calibration | None,
    sample: Any,
    seq: str,
    k: int,
    centre: NDArray[np.float64],
    pose_crop: NDArray[np.float64],
    sigma: NDArray[np.float64],
    unc: NDArray[np.float64],
    ms: float,
) -> dict[str, Any]:
    """Fuse one frame's prediction (per ``config.mode``) and its GNSS fix into its drive's filter →
    the frame's row."""
    filt = drive.filt
    z_crop, sigma_used = measurement(config, cal, pose_crop, sigma)
    z = to_world(centre, z_crop)
    floor = np.asarray(config.sigma_floor, dtype=np.float64)
    r, r_dep = split_covariance(sigma_used, dependent_fraction(config, cal), float(centre[2]), floor)
    res_ok: bool | None
    gnss_ok: bool | None = None
    gnss_d2 = float("nan")
    if config.mode == "none":
        filt.x, filt.p = z.copy(), r.copy()
        res_ok, d2 = None, float("nan")  # nothing is fused, nothing gated
    elif config.mode == "odometry":
        res_ok, d2 = None, filt.mahalanobis2(z, r)
    else:
        # split-intersect with nothing known about the split (no calibration, no ρ) is plain CI
        split = config.correlation == "split-intersect" and (cal is not None or config.rho is not None)
        res = filt.update(
            z,
            r,
            intersect=config.correlation in ("intersect", "echo-intersect", "split-intersect"),
            dependent=r_dep if split else None,
        )
        res_ok, d2 = bool(res.accepted), res.mahalanobis2
        if config.gnss == "every-frame" and k > 0 and not drive.gnss_used:
            fix = np.asarray(sample.prior_pose, dtype=np.float64)
            g = filt.update_gnss(fix, drive.gnss.covariance(fix))
            gnss_ok, gnss_d2 = bool(g.accepted), g.mahalanobis2
    has_gt = bool(sample.frame.has_gt)
    gt = sample.frame.pose if has_gt else None
    bias = filt.bias
    return {
        "frame_id": sample.frame.frame_id,
        "drive": seq,
        "step": k,
        "timestamp_s": float(sample.frame.timestamp_s),
        "pose_world": filt.x.tolist(),
        "pose_in_crop": relative(centre, filt.x).tolist(),
        "prior_pose": np.asarray(centre, dtype=np.float64).tolist(),
        "sigma": _crop_sigma(filt.p, float(centre[2])),
        "uncertainty": unc.tolist(),
        "time_ms": ms,
        "gnss_prior": sample.prior_pose.tolist(),
        "measurement_world": to_world(centre, pose_crop).tolist(),
        "measurement_sigma": sigma.tolist(),
        "measurement_sigma_used": sigma_used.tolist(),
        "filter_cov": filt.p.tolist(),
        "accepted": res_ok,
        "mahalanobis2": d2,
        "gnss_accepted": gnss_ok,
        "gnss_mahalanobis2": gnss_d2,
        "gnss_bias": None if bias is None else bias.tolist(),
        "odometry_error": None if filt.odometry_error is None else filt.odometry_error.tolist(),
        "status": drive.status,
        "has_gt": has_gt,
        "gt_pose_world": gt.tolist() if gt is not None else None,
        "gt_pose_in_crop": relative(centre, gt).tolist() if gt is not None else None,
    }


def _odometry_errors(sset: Any) -> OdometryErrors:
    """The odometry error states' priors from the set's odometry record (the simulator's ``wheel_gyro``
    parameters), or the defaults (1 % scale, 0.002 rad/s) for odometry of unknown origin. A record whose
    values are not finite non-negative numbers is refused in one line (a shared set is not trusted)."""
    record = getattr(sset, "manifest", {}).get("odometry") or {}
    params = record.get("params") if isinstance(record, dict) else None
    params = params if isinstance(params, dict) else {}
    d = OdometryErrors()
    values = []
    for key, default, floor in (
        ("speed_scale_sd", d.scale_sd, 1e-4),
        ("yaw_rate_bias_sd_rps", d.gyro_bias_sd_rps, 1e-5),
    ):
        raw = params.get(key, default)
        try:
            value = float(raw)
        except (TypeError, ValueError):
            value = math.nan
        if isinstance(raw, bool) or not math.isfinite(value) or value < 0:
            raise UvilarError(
                f"the set's odometry record has {key} = {raw!r}, not a finite non-negative number; "
                "fix manifest.json's odometry.params or track without --odometry-states"
            )
        values.append(max(value, floor))
    return OdometryErrors(values[0], values[1])


def _start(config: TrackConfig, sset: Any, first: Any, seq: str, gnss: GnssNoise) -> _Drive:
    """A drive's filter at its first frame (module docstring, step 1)."""
    filtering = config.mode in ("sigma", "fixed")
    every = filtering and config.gnss == "every-frame"
    bias = gnss.bias if every else None
    odo = _odometry_errors(sset) if filtering and config.odometry_errors else None
    gate = config.gate_p if filtering else None
    fix = np.asarray(first.prior_pose, dtype=np.float64)
    if config.start == "reloc":
        cov = _initial_covariance(RELOC_START_M, RELOC_START_DEG)
        return _Drive(SE2Filter(_reloc_start(first, config.start_seed, seq), cov, config.motion, gate, bias, odo), gnss)
    if every:
        filt = SE2Filter(fix, gnss.covariance(fix), config.motion, gate, bias, odo)
        filt.reset_at(fix, gnss.covariance(fix))  # the pose at the fix, anti-correlated with the bias
        drive = _Drive(filt, gnss)
        drive.gnss_used = True  # the first fix started the filter: it is not fused a second time
        return drive
    cov = _initial_covariance(sset.search_radius_m, sset.search_yaw_deg)
    return _Drive(SE2Filter(fix, cov, config.motion, gate, bias, odo), gnss)


RelocModel = tuple[LocalizationModel, Any, Callable[[list[Any]], Batch]]  # (model, its dataset, collate)


def _check_lost(
    drive: _Drive,
    config: TrackConfig,
    cal: Calibration | None,
    sample: Any,
    index: int,
    lost_sigma_m: float,
    reloc: RelocModel | None,
    device: torch.device,
) -> None:
    """Lost and found (module docstring, step 3): set ``drive.status`` and relocalize when lost."""
    filt = drive.filt
    lost = filt.rejected_in_a_row >= config.lost_after or _position_sigma(filt.p) > lost_sigma_m
    if not lost:
        drive.status = "tracking"
        return
    if not config.relocalize:
        drive.status = "lost"
        return
    fix = np.asarray(sample.prior_pose, dtype=np.float64)
    filt.reset_at(fix, drive.gnss.covariance(fix))
    drive.gnss_used, drive.status = True, "relocalized"
    if reloc is not None:
        model, dataset, collate = reloc
        batch = collate([dataset.item(index, prior_pose=filt.x)])
        batch = {key: v.to(device) if isinstance(v, torch.Tensor) else v for key, v in batch.items()}
        pred = model.predict(model(batch))
        centre = filt.x
        pose = pred.pose_in_crop.double().cpu().numpy()[0]
        sigma = pred.sigma.double().cpu().numpy()[0]
        sig = cal.apply(sigma) if cal is not None else sigma
        gate, filt.gate = filt.gate, None  # the relocalization model's answer is taken whatever the fix said
        filt.update(to_world(centre, pose), measurement_covariance(sig, float(centre[2]), config.sigma_floor))
        filt.gate = gate
        filt.rejected_in_a_row = 0


@torch.no_grad()
def track_dataset(
    model: LocalizationModel,
    dataset: Any,
    collate_fn: Callable[[list[Any]], Batch],
    config: TrackConfig,
    device: str | torch.device = "cpu",
    quiet: bool = False,
    drives: Sequence[str] | None = None,
    batch_drives: int = 8,
    calibration: Calibration | None = None,
    reloc: RelocModel | None = None,
    max_frames: int | None = None,
) -> list[dict[str, Any]]:
    """Track every drive of ``dataset`` (a :class:`~uvilar.datasets.loader.LocalizationDataset`);
    one row per frame, drive by drive in time order (see the module docstring). ``drives``: only
    these sequences (``max_frames``: only the first frames of each); ``batch_drives``: drives stepped
    together, one batch per step; ``calibration``:
    the model's σ calibration; ``reloc``: a relocalization model with its own view of the dataset."""
    if not hasattr(dataset, "item") or not hasattr(dataset, "samples"):
        raise UvilarError(
            "tracking needs a sample set (a directory from `uvilar datasets prepare|simulate`), not synthetic data"
        )
    if config.correlation in ECHO_MODES and calibration is None:
        raise UvilarError(
            f"--correlation {config.correlation} needs the model's σ calibration (its echo gain): fit one with "
            "`uvilar calibrate` and pass --calibration FILE"
        )
    samples = dataset.samples
    groups = drives_of(samples)
    if drives is not None:
        unknown = sorted(set(drives) - set(groups))
        if unknown:
            raise UvilarError(f"drive(s) {unknown} not in the split; it has {sorted(groups)[:5]}…")
        groups = {k: v for k, v in groups.items() if k in set(drives)}
    if max_frames is not None:
        groups = {k: v[:max_frames] for k, v in groups.items()}
    missing = [
        samples[idx[k]].frame.frame_id
        for idx in groups.values()
        for k in range(1, len(idx))
        if samples[idx[k]].odometry is None
    ]
    if missing:
        raise UvilarError(
            f"{len(missing)} frames have no odometry (e.g. {missing[0]}); tracking needs a sample set "
            "with odometry — prepare or simulate it again with this uvilar (format version 2)"
        )
    sset = dataset.sample_set
    gnss = gnss_noise(sset.noise, sset.search_radius_m, sset.search_yaw_deg)
    lost_sigma_m = config.lost_sigma_m if config.lost_sigma_m is not None else max(float(sset.search_radius_m), 0.5)
    filtering = config.mode in ("sigma", "fixed")
    dev = torch.device(device)
    was_training = model.training
    model.eval()
    if reloc is not None:
        reloc[0].eval()
    rows: list[dict[str, Any]] = []
    bar = tqdm(total=sum(len(v) for v in groups.values()), desc="track", unit="frame", disable=quiet)
    names = list(groups)
    # drives advance in lockstep, ``batch_drives`` at a time: frame k of each in one batch (eval mode:
    # a frame's output does not depend on its batch-mates)
    for c0 in range(0, len(names), max(1, batch_drives)):
        chunk = names[c0 : c0 + max(1, batch_drives)]
        state = {seq: _start(config, sset, samples[groups[seq][0]], seq, gnss) for seq in chunk}
        for k in range(max(len(groups[seq]) for seq in chunk)):
            active = [seq for seq in chunk if k < len(groups[seq])]
            centres, items = {}, []
            for seq in active:
                sample = samples[groups[seq][k]]
                drive = state[seq]
                if k > 0:
                    drive.filt.predict(sample.odometry)
                    drive.gnss_used = False
                if filtering:
                    _check_lost(drive, config, calibration, sample, groups[seq][k], lost_sigma_m, reloc, dev)
                centres[seq] = drive.filt.x.copy() if config.loop == "closed" else sample.prior_pose
                items.append(dataset.item(groups[seq][k], prior_pose=centres[seq]))
            batch = collate_fn(items)
            batch = {key: v.to(dev) if isinstance(v, torch.Tensor) else v for key, v in batch.items()}
            t0 = time.perf_counter()
            pred = model.predict(model(batch))
            ms = 1000.0 * (time.perf_counter() - t0) / len(active)
            poses_crop = pred.pose_in_crop.double().cpu().numpy()
            sigmas = pred.sigma.double().cpu().numpy()
            uncs = pred.uncertainty.double().cpu().numpy()
            for b, seq in enumerate(active):
                rows.append(
                    _fuse_frame(
                        state[seq],
                        config,
                        calibration,
                        samples[groups[seq][k]],
                        seq,
                        k,
                        centres[seq],
                        poses_crop[b],
                        sigmas[b],
                        uncs[b],
                        ms,
                    )
                )
                bar.update(1)
    order = {seq: n for n, seq in enumerate(names)}
    rows.sort(key=lambda r: (order[r["drive"]], r["step"]))
    bar.close()
    model.train(was_training)
    return rows


def run_tracking(
    checkpoint: str | Path | None,
    data: str | Path,
    split: str,
    out: str | Path,
    config: TrackConfig,
    device: str = "cpu",
    force: bool = False,
    quiet: bool = False,
    figures: int = 6,
    stores: Mapping[str, str | Path] | None = None,
    data_root: str | Path | None = None,
    model_overrides: Sequence[str] = (),
    runtime: str = "torch",
    model_path: str | Path | None = None,
    calibration: str | Path | None = "auto",
    reloc_checkpoint: str | Path | None = None,
    max_drives: int | None = None,
    max_frames: int | None = None,
) -> Path:
    """``uvilar track``: load a checkpoint, track the split's drives, write TRACK/ (the prediction
    format of :mod:`uvilar.engine.infer` with ``meta["tracking"]`` and ``meta["calibration"]``, plus
    ``tracking.json`` / ``tracking.md`` and ``figures/drive_*.png``); returns its path.

    ``stores`` / ``data_root``: where the set's tile stores and images are now (``--store``,
    ``--data-root``); ``model_overrides``: ``model.config.KEY=VALUE`` (``--set``); ``runtime="onnxruntime"``
    tracks with the exported model ``model_path`` instead of ``checkpoint``
    (:func:`uvilar.engine.infer.load_inference_model`); ``calibration``: the σ calibration
    (:func:`uvilar.engine.infer.calibration_for`: a file, ``"auto"`` or None); ``reloc_checkpoint``:
    a relocalization model (torch) used when the filter is lost; ``max_drives`` / ``max_frames``: only
    the first drives (by name) and the first frames of each (a quick look at a large set)."""
    import json

    from uvilar.engine.data import open_dataset
    from uvilar.engine.infer import (
        calibration_for,
        check_data,
        load_inference_model,
        recorded_data,
        write_predictions,
    )
    from uvilar.engine.outputs import check_replaceable_predictions, prediction_lock
    from uvilar.io import write_text_atomic
    from uvilar.metrics import format_tracking, tracking_summary
    from uvilar.tracking.plot import plot_tracking_run

    check_replaceable_predictions(out, force)  # before the work: only a prediction folder is replaced
    if str(data).startswith("synthetic:"):
        raise UvilarError(
            "tracking needs a sample set with drives and odometry, not synthetic data; "
            "make one with `uvilar datasets simulate`"
        )
    with prediction_lock(out):  # one writer per TRACK, from before the work to the swap
        model, info = load_inference_model(checkpoint, model_path, runtime, device, model_overrides)
        cal = calibration_for(info, calibration)
        dataset, collate = open_dataset(str(data), split, info["data_config"], stores=stores, data_root=data_root)
        check_data(model, info, dataset, collate, f"--data {data}")
        reloc: RelocModel | None = None
        reloc_meta = None
        if reloc_checkpoint is not None:
            rmodel, rinfo = load_inference_model(reloc_checkpoint, None, "torch", device)
            rdata, rcollate = open_dataset(str(data), split, rinfo["data_config"], stores=stores, data_root=data_root)
            check_data(rmodel, rinfo, rdata, rcollate, f"--data {data}")
            reloc = (rmodel, rdata, rcollate)
            reloc_meta = {k: rinfo["meta"][k] for k in ("model_name", "checkpoint", "step", "model_sha256")}
        names = sorted(drives_of(dataset.samples)) if hasattr(dataset, "samples") else []
        rows = track_dataset(
            model,
            dataset,
            collate,
            config,
            device=device,
            quiet=quiet,
            drives=None if max_drives is None else names[:max_drives],
            calibration=cal,
            reloc=reloc,
            max_frames=max_frames,
        )
        # only frames with ground truth are scored (a drive recorded with a GNSS log alone has none):
        # its filtered poses and σ are the result
        scored = [r for r in rows if r["has_gt"]]
        if scored:
            summary = tracking_summary(scored)
            summary["num_without_gt"] = len(rows) - len(scored)
            text = format_tracking(summary)
            if len(scored) < len(rows):
                text += f"\nNot scored: {len(rows) - len(scored)} frames without ground truth.\n"
        else:
            summary = {"num_frames": len(rows), "num_without_gt": len(rows), "scored": False}
            text = (
                f"# Tracking\n\n{len(rows)} frames tracked, none with ground truth: nothing to score. "
                "The filtered poses and σ are in predictions.jsonl.\n"
            )
        summary["calibration"] = None if cal is None else cal.describe()
        if not quiet and len(scored) < len(rows):
            print(f"not scored: {len(rows) - len(scored)} of {len(rows)} frames have no ground truth")

        def extra(root: Path) -> None:
            write_text_atomic(root / "tracking.json", json.dumps(summary, indent=1))
            write_text_atomic(root / "tracking.md", text)
            if figures > 0 and scored:
                drives_with_gt = {r["drive"] for r in scored}
                plot_tracking_run([r for r in scored if r["drive"] in drives_with_gt], root / "figures", figures)

        meta = {
            **info["meta"],
            "data": recorded_data(data),
            "split": split,
            "device": device,
            "images": "real",
            "calibration": None if cal is None else cal.describe(),
            "tracking": {**config.to_dict(), "reloc_model": reloc_meta},
        }
        return write_predictions(rows, out, meta, force=force, extra_writer=extra)
