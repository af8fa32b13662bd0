"""Inference over a dataset and the prediction format.

:func:`run_infer` is ``uvilar infer``: a checkpoint's model over a split of a sample set (or
synthetic data) into a prediction directory; :func:`predict_dataset` runs a model over any
dataset, :func:`write_predictions` / :func:`read_predictions` write and read the format.

``uvilar infer`` writes a directory (atomically: a temp dir renamed at the end; ``--force`` replaces
only a prediction folder uvilar wrote, see :mod:`uvilar.engine.outputs`)::

    PRED/meta.json          {"format": "uvilar-predictions/1", model_name, model_config,
                             checkpoint, device, num_frames, ms_per_frame_mean/median, ...}
    PRED/predictions.jsonl  one JSON object per frame:
        frame_id
        pose_world      [x_m, y_m, yaw_rad]  predicted vehicle pose in the store CRS
        pose_in_crop    [x_m, y_m, yaw_rad]  the same in the prior's crop frame (x fwd, y left)
        prior_pose      [x_m, y_m, yaw_rad]  the prior (store CRS)
        has_gt          whether the frame has ground truth
        gt_pose_world, gt_pose_in_crop       ground truth; null for a frame without it (a GT-free set
                        from a GNSS log: the pose and σ are the result, there is no error to report)
        lat_deg, lon_deg, heading_deg        ``pose_world`` in WGS84 (heading: compass, clockwise from
                        north, as the custom table's ``heading_deg``), for frames of a sample set whose
                        store CRS pyproj can convert; absent otherwise (synthetic data, local frames)
        sigma           [m, m, rad]          one standard deviation per DoF (x, y, yaw, crop frame)
        uncertainty     [3]                  the model's per-DoF uncertainty (U-ViLAR: entropy, nats)
        time_ms         model time of the frame (batch time / batch size)
        stage_pose      [[x_m, y_m, yaw_rad], …]  U-ViLAR only: the pose (crop frame) after each stage —
                        raw votes, joint volume, marginal histograms, coarse, fine (uvilar.model.diagnostics)
        image_source    (``--images shuffle`` only) the frame whose camera images this frame was given

With ``--runtime onnxruntime --model MODEL.onnx`` (an export of :mod:`uvilar.deploy`) the rows are the
same but ``stage_pose`` (the graph returns the pose, σ and uncertainty only), and ``meta.json`` adds
``runtime``, ``model``, ``providers`` and ``quantization`` (``checkpoint`` / ``step``: what was exported).

``meta.json`` records the image mode as ``images`` (``real`` | ``zero`` | ``shuffle``, with
``images_seed`` for ``shuffle``; see :func:`uvilar.engine.data.image_control`), the sha256 of the
model file as ``model_sha256``, and the σ calibration applied as ``calibration`` (null for none; see
:mod:`uvilar.calibration`): with one, each row's ``sigma`` is the calibrated σ and
``sigma_uncalibrated`` the model's own.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from uvilar.batch import Batch, gt_mask, to_world
from uvilar.calibration import Calibration
from uvilar.engine.outputs import PREDICTIONS_FORMAT
from uvilar.errors import UvilarError
from uvilar.io import atomic_file, write_text_atomic
from uvilar.model.contract import LocalizationModel

_log = logging.getLogger(__name__)

FORMAT = PREDICTIONS_FORMAT


def _batch_to(batch: Batch, device: torch.device) -> Batch:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def run_infer(
    checkpoint: str | Path | None,
    data: str,
    split: str,
    out: str | Path,
    *,
    device: str = "cpu",
    batch_size: int = 4,
    force: bool = False,
    quiet: bool = False,
    figures: int = 0,
    images: str = "real",
    images_seed: int = 0,
    stores: dict[str, str] | None = None,
    data_root: str | None = None,
    overrides: Sequence[str] = (),
    runtime: str = "torch",
    model_path: str | Path | None = None,
    calibration: str | Path | None = "auto",
) -> Path:
    """Predict every frame of ``split`` of ``data`` (a sample set directory or ``synthetic:N``) with
    the model of ``checkpoint`` into the prediction directory ``out`` (see the module docstring);
    returns its path.

    The data is read the way the model was trained on it (the checkpoint's data config: image size,
    crop resolution, cameras); ``stores`` / ``data_root`` say where the set's tile stores and images
    are now; ``images`` is an image-blind control (:func:`uvilar.engine.data.image_control`);
    ``overrides`` are ``model.config.KEY=VALUE`` items; ``figures`` draws the first N frames into
    ``out/figures/`` (:class:`uvilar.engine.viz.FrameFigures`). ``force`` replaces only a prediction
    folder uvilar wrote; one writer per ``out`` at a time (:func:`uvilar.engine.outputs.prediction_lock`).

    ``runtime="onnxruntime"`` runs the exported model ``model_path`` (:mod:`uvilar.deploy`) instead
    of ``checkpoint``: the data is read with the data config recorded in it and refused when it is
    not what the model was exported for (classes, resolution, cameras, sizes).

    ``calibration``: a σ calibration file to apply (:mod:`uvilar.calibration`; refused when fitted
    for another model), ``"auto"`` (the default: ``CKPT.calibration.json`` beside the model when it
    was fitted for it) or None / ``"none"``.
    """
    from uvilar.engine.data import image_control, open_dataset
    from uvilar.engine.outputs import check_replaceable_predictions, prediction_lock
    from uvilar.engine.viz import FrameFigures

    check_replaceable_predictions(out, force)  # before the work: only a prediction folder is replaced
    with prediction_lock(out):  # one writer per PRED, from before the work to the swap
        model, info = load_inference_model(checkpoint, model_path, runtime, device, overrides)
        cal = calibration_for(info, calibration)
        dataset, collate = open_dataset(data, split, info["data_config"], stores=stores, data_root=data_root)
        check_data(model, info, dataset, collate, f"--data {data}")
        dataset, collate = image_control(dataset, collate, images, images_seed)  # the image-blind controls
        drawn = FrameFigures(figures) if figures > 0 else None
        rows = predict_dataset(
            model,
            dataset,
            collate,
            batch_size=batch_size,
            device=device,
            quiet=quiet,
            on_batch=drawn.on_batch if drawn else None,
        )
        warn_non_finite(rows)
        apply_calibration(rows, cal)
        meta = {
            **info["meta"],
            "calibration": None if cal is None else cal.describe(),
            "data": recorded_data(data),
            "split": split,
            "device": device,
            "images": images,
            "images_seed": images_seed if images == "shuffle" else None,
        }
        return write_predictions(rows, out, meta, force=force, extra_writer=drawn.write if drawn else None)


def recorded_data(data: str | Path) -> str:
    """``--data`` as PRED/meta.json records it: a sample set's absolute path (``uvilar evaluate PRED`` finds
    the set's ground truth from any directory), ``synthetic:N`` as given."""
    text = str(data)
    return text if text.startswith("synthetic:") else os.path.abspath(text)


def calibration_for(info: dict[str, Any], calibration: str | Path | None) -> Calibration | None:
    """The σ calibration to apply to the outputs of the model ``info`` describes (from
    :func:`load_inference_model`): ``calibration`` resolved by :func:`uvilar.calibration.resolve_calibration`
    against the model file's sha256 (an export also accepts the checkpoint it was made from)."""
    from uvilar.calibration import resolve_calibration

    return resolve_calibration(calibration, info["source"], info["meta"]["model_sha256"], info.get("also_sha256", ()))


def apply_calibration(rows: list[dict[str, Any]], cal: Calibration | None) -> None:
    """Calibrate each row's ``sigma`` in place (the model's own kept as ``sigma_uncalibrated``)."""
    if cal is None:
        return
    _log.info("σ calibration %s applied (scale %s, floor %s)", cal.path, list(cal.scale), list(cal.floor))
    for r in rows:
        r["sigma_uncalibrated"] = r["sigma"]
        r["sigma"] = cal.apply(r["sigma"]).tolist()


def load_inference_model(
    checkpoint: str | Path | None,
    model_path: str | Path | None,
    runtime: str,
    device: str,
    overrides: Sequence[str] = (),
) -> tuple[LocalizationModel, dict[str, Any]]:
    """The model ``uvilar infer`` / ``track`` run and what they record of it: (model, info) with
    ``info["data_config"]`` (how to read the data), ``info["class_names"]`` and ``info["meta"]`` (the
    prediction folder's model fields: model_name, model_config, model_overrides, checkpoint, step;
    with onnxruntime also runtime, model and providers; ``model_sha256``: of the file run).
    ``runtime``: ``torch`` (``checkpoint``) or ``onnxruntime`` (``model_path``, an export of
    :mod:`uvilar.deploy`; ``info["also_sha256"]``: the sha256 of the checkpoint it was exported
    from, where that file is still there, which its σ calibration may have been fitted for)."""
    from uvilar.calibration import model_sha256
    from uvilar.engine.checkpoint import model_from_checkpoint
    from uvilar.engine.config import DataConfig

    if runtime == "torch":
        if checkpoint is None or model_path is not None:
            raise UvilarError(
                "the torch runtime runs a checkpoint: give --checkpoint CKPT (an exported MODEL.onnx "
                "runs with --runtime onnxruntime --model MODEL.onnx)"
            )
        model, ckpt = model_from_checkpoint(str(checkpoint), device, overrides)
        meta = {
            "model_name": ckpt["model_name"],
            "model_config": model.config.to_dict() if overrides else ckpt["model_config"],
            "model_overrides": list(overrides),
            "checkpoint": str(checkpoint),
            "step": ckpt["step"],
            "model_sha256": model_sha256(checkpoint),
        }
        return model, {
            "data_config": DataConfig.from_dict(ckpt.get("data_config")),
            "class_names": ckpt.get("class_names"),
            "source": str(checkpoint),
            "meta": meta,
        }
    if runtime != "onnxruntime":
        raise UvilarError(f"runtime {runtime!r}; choose torch or onnxruntime")
    if model_path is None or checkpoint is not None:
        raise UvilarError(
            "--runtime onnxruntime runs an exported model: give --model MODEL.onnx (from `uvilar "
            "export`) instead of --checkpoint"
        )
    if overrides:
        raise UvilarError(
            "--set changes a model config, which an exported model has compiled in; export the "
            "checkpoint again with the changed config, or run it with --runtime torch"
        )
    from uvilar.deploy.runtime import OnnxModel

    dev = torch.device(device)
    providers = ["CUDAExecutionProvider", "CPUExecutionProvider"] if dev.type == "cuda" else ["CPUExecutionProvider"]
    if dev.type not in ("cpu", "cuda"):
        raise UvilarError(f"--device {device}: onnxruntime runs on cpu or cuda here")
    onnx_model = OnnxModel(model_path, providers=providers)
    m = onnx_model.meta
    step = m.get("step")
    meta = {
        "model_name": m["model_name"],
        "model_config": m["model_config"],
        "model_overrides": [],
        "checkpoint": m.get("checkpoint"),
        "step": int(step) if step and step.isdigit() else step,
        "runtime": "onnxruntime",
        "model": str(model_path),
        "providers": onnx_model.providers,
        "quantization": m.get("quantization", "none"),
        "model_sha256": model_sha256(model_path),
    }
    exported_from = m.get("checkpoint")
    also = []
    if isinstance(exported_from, str) and exported_from and Path(exported_from).is_file():
        also.append(model_sha256(exported_from))
    return onnx_model, {
        "data_config": DataConfig.from_dict(m["data_config"]),
        "class_names": m["class_names"],
        "source": str(model_path),
        "meta": meta,
        "also_sha256": also,
    }


def check_data(
    model: LocalizationModel,
    info: dict[str, Any],
    dataset: Dataset[Any],
    collate: Callable[[list[Any]], Batch],
    data: str,
) -> None:
    """Refuse ``dataset`` when the model was not trained (or exported) for it: its map classes, and for
    an exported model (:class:`uvilar.deploy.runtime.OnnxModel`) the crop resolution, the cameras, the
    image and the crop size of its first frame."""
    from uvilar.engine.checkpoint import check_class_names, class_names_of

    classes = class_names_of(dataset)
    check_class_names(info["class_names"], classes, info["source"], data)
    check = getattr(model, "check_data", None)
    if check is not None and len(dataset) > 0:  # type: ignore[arg-type]
        check(collate([dataset[0]]), classes, data)


def warn_non_finite(rows: list[dict[str, Any]]) -> None:
    """One warning (the ``uvilar.engine.infer`` logger) when some frames' pose or σ is NaN / inf (never silently)."""
    bad = [
        r["frame_id"] for r in rows if not (np.all(np.isfinite(r["pose_world"])) and np.all(np.isfinite(r["sigma"])))
    ]
    if bad:
        _log.warning(
            "%d of %d frames have a non-finite pose or σ (e.g. %s); check their priors, images and map crops",
            len(bad),
            len(rows),
            bad[0],
        )


@torch.no_grad()
def predict_dataset(
    model: LocalizationModel,
    dataset: Dataset[Any],
    collate_fn: Callable[[list[Any]], Batch],
    batch_size: int = 4,
    device: str | torch.device = "cpu",
    quiet: bool = False,
    max_batches: int | None = None,
    on_batch: Callable[[Batch, Any], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the model in eval mode; one row per frame (see the module docstring)."""
    dev = torch.device(device)
    was_training = model.training
    model.eval()
    # its own generator: an inference (a validation during training) must not draw from the global
    # RNG, or a run resumed after a validation would not continue the same random sequence
    loader = DataLoader(
        dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_fn, generator=torch.Generator()
    )
    rows: list[dict[str, Any]] = []
    total = len(loader) if max_batches is None else min(len(loader), max_batches)
    for k, batch in enumerate(tqdm(loader, total=total, desc="infer", unit="batch", disable=quiet)):
        if max_batches is not None and k >= max_batches:
            break
        batch = _batch_to(batch, dev)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        pred = model.predict(model(batch))
        if dev.type == "cuda":
            torch.cuda.synchronize()
        ms = 1000.0 * (time.perf_counter() - t0) / len(batch["frame_id"])
        if on_batch is not None:
            on_batch(batch, pred)
        pose_crop = pred.pose_in_crop.double().cpu().numpy()
        prior = batch["prior_pose"].double().cpu().numpy()
        world = to_world(prior, pose_crop)
        has_gt = gt_mask(batch).cpu().tolist() if "gt_pose" in batch else [False] * len(batch["frame_id"])
        for i, fid in enumerate(batch["frame_id"]):
            row = {
                "frame_id": str(fid),
                "pose_world": world[i].tolist(),
                "pose_in_crop": pose_crop[i].tolist(),
                "prior_pose": prior[i].tolist(),
                "has_gt": bool(has_gt[i]),
                "sigma": pred.sigma[i].double().cpu().tolist(),
                "uncertainty": pred.uncertainty[i].double().cpu().tolist(),
                "time_ms": ms,
            }
            if "image_source_id" in batch:
                row["image_source"] = str(batch["image_source_id"][i])
            if "stage_pose" in pred.extras:  # U-ViLAR: the pose after each stage (crop frame), for diagnostics
                row["stage_pose"] = pred.extras["stage_pose"][i].double().cpu().tolist()
            row["gt_pose_world"] = batch["gt_pose"][i].double().cpu().tolist() if has_gt[i] else None
            row["gt_pose_in_crop"] = batch["gt_pose_in_crop"][i].double().cpu().tolist() if has_gt[i] else None
            rows.append(row)
    model.train(was_training)
    add_lonlat(rows, frame_crs(dataset))
    return rows


def frame_crs(dataset: Any) -> dict[str, str]:
    """frame id → its store's CRS, for a dataset over a sample set (a ``LocalizationDataset``, or a
    wrapper of one that keeps it as ``.base``); empty for others (synthetic data)."""
    ds = dataset
    while ds is not None and not hasattr(ds, "sample_set"):
        ds = getattr(ds, "base", None)
    if ds is None:
        return {}
    crs = {key: str(rec.get("crs")) for key, rec in ds.sample_set.manifest["stores"].items()}
    return {s.frame.frame_id: crs[s.store] for s in ds.samples}


def add_lonlat(rows: list[dict[str, Any]], crs_of: dict[str, str]) -> None:
    """Add ``lat_deg``, ``lon_deg``, ``heading_deg`` (compass) of ``pose_world`` to the rows whose frame's
    CRS pyproj converts to WGS84; the heading is carried by a point 10 m ahead (as
    :mod:`uvilar.datasets.crs` does the other way)."""
    from pyproj import Geod
    from pyproj.exceptions import ProjError

    from uvilar.proj import transform_xy, transformer

    by_crs: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        if r["frame_id"] in crs_of:
            by_crs.setdefault(crs_of[r["frame_id"]], []).append(r)
    for crs, group in by_crs.items():
        pose = np.array([r["pose_world"] for r in group], dtype=np.float64).reshape(-1, 3)
        ahead = pose[:, :2] + 10.0 * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], 1)
        try:
            t = transformer(crs, "EPSG:4326")
            lon, lat = transform_xy(t, pose[:, 0], pose[:, 1])
            lon2, lat2 = transform_xy(t, ahead[:, 0], ahead[:, 1])
            azimuth, _, _ = Geod(ellps="WGS84").inv(list(lon), list(lat), list(lon2), list(lat2))
        except (UvilarError, ProjError):  # a local or unknown CRS: no geographic position to give
            continue
        for r, a, b, h in zip(group, lat, lon, np.atleast_1d(azimuth), strict=True):
            if np.isfinite(a) and np.isfinite(b) and np.isfinite(h):
                r.update(lat_deg=float(a), lon_deg=float(b), heading_deg=float(h) % 360.0)


def write_predictions(
    rows: list[dict[str, Any]],
    out_dir: str | Path,
    meta: dict[str, Any],
    force: bool = False,
    extra_writer: Callable[[Path], None] | None = None,
) -> Path:
    """Write PRED/ (see the module docstring) atomically; refuses an existing PRED unless ``force``,
    and then replaces only a prediction folder uvilar wrote
    (:func:`uvilar.engine.outputs.check_replaceable_predictions`).

    ``extra_writer(tmp_dir)`` may add files (figures) before the directory appears under its name."""
    from uvilar.engine.outputs import check_replaceable_predictions, replace_dir

    check_replaceable_predictions(out_dir, force)
    times = np.array([r["time_ms"] for r in rows]) if rows else np.zeros(0)
    meta = {
        "format": FORMAT,
        **meta,
        "num_frames": len(rows),
        "ms_per_frame_mean": float(times.mean()) if times.size else None,
        "ms_per_frame_median": float(np.median(times)) if times.size else None,
    }

    def fill(tmp: Path) -> None:
        with atomic_file(tmp / "predictions.jsonl") as part, part.open("w") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
        if extra_writer is not None:
            extra_writer(tmp)
        write_text_atomic(tmp / "meta.json", json.dumps(meta, indent=2))

    return replace_dir(out_dir, fill, force=force)


def read_predictions(pred_dir: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(meta, rows) of a PRED directory written by :func:`write_predictions`."""
    p = Path(pred_dir)
    meta_path, rows_path = p / "meta.json", p / "predictions.jsonl"
    if not meta_path.is_file() or not rows_path.is_file():
        raise UvilarError(f"{p} is not a prediction directory (meta.json + predictions.jsonl); run `uvilar infer`")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != FORMAT:
        raise UvilarError(f"{meta_path} has format {meta.get('format')!r}, expected {FORMAT!r}")
    rows = [json.loads(line) for line in rows_path.read_text().splitlines() if line.strip()]
    return meta, rows
