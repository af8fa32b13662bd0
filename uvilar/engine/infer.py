"""Inference over a dataset and the prediction format.

``uvilar infer`` writes a directory (atomically: a temp dir renamed at the end)::

    PRED/meta.json          {"format": "uvilar-predictions/1", model_name, model_config,
                             checkpoint, device, num_frames, ms_per_frame_mean/median, ...}
    PRED/predictions.jsonl  one JSON object per frame:
        frame_id
        pose_world      [x_m, y_m, yaw_rad]  predicted vehicle pose in the store CRS
        pose_in_crop    [x_m, y_m, yaw_rad]  the same in the prior's crop frame (x fwd, y left)
        prior_pose      [x_m, y_m, yaw_rad]  the prior (store CRS)
        gt_pose_world, gt_pose_in_crop       ground truth (when the data has it)
        sigma           [m, m, rad]          one standard deviation per DoF (x, y, yaw, crop frame)
        uncertainty     [3]                  the model's per-DoF uncertainty (U-ViLAR: entropy, nats)
        time_ms         model time of the frame (batch time / batch size)
        stage_pose      [[x_m, y_m, yaw_rad], …]  U-ViLAR only: the pose (crop frame) after each stage —
                        raw votes, joint volume, marginal histograms, coarse, fine (uvilar.model.diagnostics)
        image_source    (``--images shuffle`` only) the frame whose camera images this frame was given

``meta.json`` records the image mode as ``images`` (``real`` | ``zero`` | ``shuffle``, with
``images_seed`` for ``shuffle``; see :func:`uvilar.engine.data.image_control`).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from uvilar.batch import Batch, to_world
from uvilar.errors import UvilarError
from uvilar.model.contract import LocalizationModel

FORMAT = "uvilar-predictions/1"


def _batch_to(batch: Batch, device: torch.device) -> Batch:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


@torch.no_grad()
def predict_dataset(
    model: LocalizationModel, dataset: Dataset[Any], collate_fn: Callable[[list[Any]], Batch], batch_size: int = 4,
    device: str | torch.device = "cpu", quiet: bool = False, max_batches: int | None = None,
    on_batch: Callable[[Batch, Any], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the model in eval mode; one row per frame (see the module docstring)."""
    dev = torch.device(device)
    was_training = model.training
    model.eval()
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_fn)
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
        has_gt = "gt_pose" in batch
        for i, fid in enumerate(batch["frame_id"]):
            row = {"frame_id": str(fid), "pose_world": world[i].tolist(), "pose_in_crop": pose_crop[i].tolist(),
                   "prior_pose": prior[i].tolist(), "sigma": pred.sigma[i].double().cpu().tolist(),
                   "uncertainty": pred.uncertainty[i].double().cpu().tolist(), "time_ms": ms}
            if "image_source_id" in batch:
                row["image_source"] = str(batch["image_source_id"][i])
            if "stage_pose" in pred.extras:  # U-ViLAR: the pose after each stage (crop frame), for diagnostics
                row["stage_pose"] = pred.extras["stage_pose"][i].double().cpu().tolist()
            if has_gt:
                row["gt_pose_world"] = batch["gt_pose"][i].double().cpu().tolist()
                row["gt_pose_in_crop"] = batch["gt_pose_in_crop"][i].double().cpu().tolist()
            rows.append(row)
    model.train(was_training)
    return rows


def write_predictions(
    rows: list[dict[str, Any]], out_dir: str | Path, meta: dict[str, Any], force: bool = False,
    extra_writer: Callable[[Path], None] | None = None,
) -> Path:
    """Write PRED/ (see the module docstring); refuses an existing PRED unless ``force``.

    ``extra_writer(tmp_dir)`` may add files (figures) before the directory appears under its name."""
    out = Path(out_dir)
    if out.exists() and not force:
        raise UvilarError(f"{out} already exists; choose another --out or pass --force to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    times = np.array([r["time_ms"] for r in rows]) if rows else np.zeros(0)
    meta = {"format": FORMAT, **meta, "num_frames": len(rows),
            "ms_per_frame_mean": float(times.mean()) if times.size else None,
            "ms_per_frame_median": float(np.median(times)) if times.size else None}
    with (tmp / "predictions.jsonl").open("w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    if extra_writer is not None:
        extra_writer(tmp)
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return out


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
