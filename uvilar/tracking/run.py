"""Sequential localization along drives: a model's per-frame poses fused with odometry.

``track_dataset`` runs every drive (frames of one ``sequence``, in time order) of a sample set
frame by frame:

1. At a drive's first frame the filter starts at the recorded GNSS prior (drawn by the set's
   noise model) with the covariance of the set's search region (a uniform draw over ±r has
   σ = r/√3).
2. At frame t > 0 the filter predicts with the frame's odometry.
3. **Closed loop** (``loop="closed"``, what a vehicle can do): the map crop is cut around the
   filter's prediction — not around ground truth plus noise. **Open loop** (``"open"``): around
   the recorded prior, as ``uvilar infer`` does; for comparison.
4. The model predicts a pose and σ in the crop; the filter fuses it (``mode``): ``sigma`` — R
   from the model's σ (times ``sigma_scale`` per DoF: a calibration); ``fixed`` — a constant R (the usual
   practice); ``none`` — no filter: the
   estimate is the measurement itself (and the next crop is centred on it moved by odometry);
   ``odometry`` — dead reckoning from the first GNSS prior, the model's output unused (the
   reference for what the camera adds).

Rows follow the prediction format of :mod:`uvilar.engine.infer` (``pose_world`` is the
*filtered* pose, ``sigma`` its σ in the crop frame), so ``uvilar evaluate`` scores them, plus
``drive``, ``gnss_prior`` (the recorded prior), ``measurement_world`` / ``measurement_sigma``
(the model's own output), ``filter_cov`` (3×3, world), ``accepted`` (None where nothing is
fused: modes ``none`` / ``odometry``) and ``mahalanobis2``.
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
from uvilar.config import config_to_dict
from uvilar.errors import UvilarError
from uvilar.geometry import relative
from uvilar.model.contract import LocalizationModel
from uvilar.tracking.filter import MotionNoise, SE2Filter, measurement_covariance

MODES = ("sigma", "fixed", "none", "odometry")
LOOPS = ("closed", "open")


@dataclass(frozen=True)
class TrackConfig:
    """How a drive is tracked (recorded in the run's meta)."""

    mode: str = "sigma"
    loop: str = "closed"
    fixed_sigma: tuple[float, float, float] = (0.5, 0.5, math.radians(1.0))  # m, m, rad (crop frame)
    sigma_floor: tuple[float, float, float] = (0.05, 0.05, math.radians(0.1))
    sigma_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)  # mode sigma: σ_used = scale · σ (a per-DoF calibration)
    gate_p: float | None = 0.999  # χ²(3) gate probability; None: every measurement is fused
    motion: MotionNoise = field(default_factory=MotionNoise)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise UvilarError(f"tracking mode {self.mode!r}; choose one of {', '.join(MODES)}")
        if self.loop not in LOOPS:
            raise UvilarError(f"tracking loop {self.loop!r}; choose one of {', '.join(LOOPS)}")
        if len(self.fixed_sigma) != 3 or not all(math.isfinite(v) and v > 0 for v in self.fixed_sigma):
            raise UvilarError(f"fixed σ must be three positive numbers (m, m, rad), got {self.fixed_sigma}")
        if len(self.sigma_scale) != 3 or not all(math.isfinite(v) and v > 0 for v in self.sigma_scale):
            raise UvilarError(f"σ scale must be three positive numbers (x, y, yaw), got {self.sigma_scale}")
        if self.gate_p is not None and not 0 < self.gate_p < 1:
            raise UvilarError(f"gate probability must be in (0, 1) (or none), got {self.gate_p}")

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


def _step(
    filt: SE2Filter,
    config: TrackConfig,
    sample: Any,
    seq: str,
    k: int,
    centre: NDArray[np.float64],
    pose_crop: NDArray[np.float64],
    sigma: NDArray[np.float64],
    unc: NDArray[np.float64],
    ms: float,
) -> dict[str, Any]:
    """Fuse one frame's prediction into its drive's filter (per ``config.mode``) → the frame's row."""
    z = to_world(centre, pose_crop)
    sigma_used = np.asarray(config.fixed_sigma) if config.mode == "fixed" else sigma * np.asarray(config.sigma_scale)
    r = measurement_covariance(sigma_used, float(centre[2]), config.sigma_floor)
    res_ok: bool | None
    if config.mode == "none":
        filt.x, filt.p = z.copy(), r.copy()
        res_ok, d2 = None, float("nan")  # nothing is fused, nothing gated
    elif config.mode == "odometry":
        nu = filt.innovation(z)
        res_ok, d2 = None, float(nu @ np.linalg.solve(filt.p + r, nu))
    else:
        res = filt.update(z, r)
        res_ok, d2 = bool(res.accepted), res.mahalanobis2
    has_gt = bool(sample.frame.has_gt)
    gt = sample.frame.pose if has_gt else None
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
        "measurement_world": z.tolist(),
        "measurement_sigma": sigma.tolist(),
        "filter_cov": filt.p.tolist(),
        "accepted": res_ok,
        "mahalanobis2": d2,
        "has_gt": has_gt,
        "gt_pose_world": gt.tolist() if gt is not None else None,
        "gt_pose_in_crop": relative(centre, gt).tolist() if gt is not None else None,
    }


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
) -> list[dict[str, Any]]:
    """Track every drive of ``dataset`` (a :class:`~uvilar.datasets.loader.LocalizationDataset`);
    one row per frame, drive by drive in time order (see the module docstring). ``drives``: only
    these sequences; ``batch_drives``: drives stepped together, one batch per step."""
    if not hasattr(dataset, "item") or not hasattr(dataset, "samples"):
        raise UvilarError(
            "tracking needs a sample set (a directory from `uvilar datasets prepare|simulate`), not synthetic data"
        )
    samples = dataset.samples
    groups = drives_of(samples)
    if drives is not None:
        unknown = sorted(set(drives) - set(groups))
        if unknown:
            raise UvilarError(f"drive(s) {unknown} not in the split; it has {sorted(groups)[:5]}…")
        groups = {k: v for k, v in groups.items() if k in set(drives)}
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
    dev = torch.device(device)
    was_training = model.training
    model.eval()
    rows: list[dict[str, Any]] = []
    bar = tqdm(total=sum(len(v) for v in groups.values()), desc="track", unit="frame", disable=quiet)
    names = list(groups)
    # drives advance in lockstep, ``batch_drives`` at a time: frame k of each in one batch (eval mode:
    # a frame's output does not depend on its batch-mates)
    for c0 in range(0, len(names), max(1, batch_drives)):
        chunk = names[c0 : c0 + max(1, batch_drives)]
        filters = {}
        for seq in chunk:
            first = samples[groups[seq][0]]
            filters[seq] = SE2Filter(
                first.prior_pose,
                _initial_covariance(sset.search_radius_m, sset.search_yaw_deg),
                config.motion,
                config.gate_p if config.mode in ("sigma", "fixed") else None,
            )
        for k in range(max(len(groups[seq]) for seq in chunk)):
            active = [seq for seq in chunk if k < len(groups[seq])]
            centres, items = {}, []
            for seq in active:
                sample = samples[groups[seq][k]]
                if k > 0:
                    filters[seq].predict(sample.odometry)
                centres[seq] = filters[seq].x.copy() if config.loop == "closed" else sample.prior_pose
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
                    _step(
                        filters[seq],
                        config,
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
) -> Path:
    """``uvilar track``: load a checkpoint, track the split's drives, write TRACK/ (the prediction
    format of :mod:`uvilar.engine.infer` with ``meta["tracking"]``, plus ``tracking.json`` /
    ``tracking.md`` and ``figures/drive_*.png``); returns its path.

    ``stores`` / ``data_root``: where the set's tile stores and images are now (``--store``,
    ``--data-root``); ``model_overrides``: ``model.config.KEY=VALUE`` (``--set``); ``runtime="onnxruntime"``
    tracks with the exported model ``model_path`` instead of ``checkpoint``
    (:func:`uvilar.engine.infer.load_inference_model`)."""
    import json

    from uvilar.engine.data import open_dataset
    from uvilar.engine.infer import (
        check_data,
        load_inference_model,
        recorded_data,
        write_predictions,
    )
    from uvilar.engine.outputs import check_replaceable_predictions, prediction_lock
    from uvilar.tracking.metrics import format_tracking, tracking_summary
    from uvilar.tracking.plot import plot_tracking_run

    check_replaceable_predictions(out, force)  # before the work: only a prediction folder is replaced
    if str(data).startswith("synthetic:"):
        raise UvilarError(
            "tracking needs a sample set with drives and odometry, not synthetic data; "
            "make one with `uvilar datasets simulate`"
        )
    with prediction_lock(out):  # one writer per TRACK, from before the work to the swap
        model, info = load_inference_model(checkpoint, model_path, runtime, device, model_overrides)
        dataset, collate = open_dataset(str(data), split, info["data_config"], stores=stores, data_root=data_root)
        check_data(model, info, dataset, collate, f"--data {data}")
        rows = track_dataset(model, dataset, collate, config, device=device, quiet=quiet)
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
        if not quiet and len(scored) < len(rows):
            print(f"not scored: {len(rows) - len(scored)} of {len(rows)} frames have no ground truth")

        def extra(root: Path) -> None:
            (root / "tracking.json").write_text(json.dumps(summary, indent=1))
            (root / "tracking.md").write_text(text)
            if figures > 0 and scored:
                drives_with_gt = {r["drive"] for r in scored}
                plot_tracking_run([r for r in scored if r["drive"] in drives_with_gt], root / "figures", figures)

        meta = {
            **info["meta"],
            "data": recorded_data(data),
            "split": split,
            "device": device,
            "images": "real",
            "tracking": config.to_dict(),
        }
        return write_predictions(rows, out, meta, force=force, extra_writer=extra)
