"""Evaluate predictions: the paper's tables, printed and written as JSON and Markdown.

``evaluate_predictions(PRED)`` writes next to the predictions::

    PRED/evaluation.json    {"summary": {...metrics...}, "images": "real" | "zero" | "shuffle",
                             "images_seed": int | null, "meta": {...}}
    PRED/evaluation.md      the two tables in Markdown (headed by the image mode unless real)
    PRED/per_frame.csv      frame_id, lateral_m, longitudinal_m, orientation_deg, position_m,
                            sigma_x_m, sigma_y_m, sigma_yaw_rad, u_x, u_y, u_yaw
    PRED/drive.png          errors and uncertainties along the sequence
    PRED/tracking.json|md   tracking runs (``uvilar track``, ``meta["tracking"]``) only: errors per
                            drive, lost frames and recovery, NEES (:mod:`uvilar.tracking.metrics`)

Only frames with ground truth are scored (``has_gt``; rows without ``gt_pose_world`` or with it
null). In a mixed set the others are left out of every file and counted as
``num_without_gt`` in the summary. Predictions with no ground truth at all (a GT-free set from
a GNSS log) have nothing to score: :func:`evaluate_predictions` raises a UvilarError, so
``uvilar evaluate`` prints that one line and exits with status 1; the result of such a run is
``PRED/predictions.jsonl`` from ``uvilar infer`` (poses and σ per frame).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from uvilar.engine.infer import read_predictions
from uvilar.errors import UvilarError
from uvilar.io import write_text_atomic
from uvilar.metrics import format_tables, pose_errors, summarize


def image_mode(meta: dict[str, Any]) -> str:
    """The ``--images`` mode the predictions were made with (``real`` for those written before the option)."""
    return str(meta.get("images", "real"))


def has_ground_truth(row: dict[str, Any]) -> bool:
    """Whether a prediction row can be scored (it has a ground-truth pose)."""
    return bool(row.get("has_gt", True)) and row.get("gt_pose_world") is not None


def evaluate_predictions(pred_dir: str | Path, plot: bool = True) -> dict[str, Any]:
    """Compute and write the metrics of a PRED directory's frames with ground truth; returns the summary dict."""
    pred = Path(pred_dir)
    meta, all_rows = read_predictions(pred)
    if not all_rows:
        raise UvilarError(f"{pred} holds no predictions; run `uvilar infer` on a non-empty split")
    rows = [r for r in all_rows if has_ground_truth(r)]
    if not rows:
        raise UvilarError(f"nothing to score: none of the {len(all_rows)} frames in {pred} has ground truth; the "
                          f"poses and σ in {pred / 'predictions.jsonl'} (from `uvilar infer`) are the result")
    errs = pose_errors([r["pose_world"] for r in rows], [r["gt_pose_world"] for r in rows])
    summary = summarize(errs)
    summary["num_without_gt"] = len(all_rows) - len(rows)
    summary["ms_per_frame_median"] = meta.get("ms_per_frame_median")
    if "tracking" in meta:  # a tracking run: the filtered poses, scored per drive as well
        from uvilar.tracking.metrics import format_tracking, tracking_summary

        track = tracking_summary(rows)
        keys = ("num_drives", "lost_m", "lost_fraction", "losses", "recovered", "nees_mean", "nees_median",
                "nees_in_95", "nees_bounds_95", "gated_fraction")
        summary["tracking"] = {k: track["overall"][k] for k in keys if k in track["overall"]}
        write_text_atomic(pred / "tracking.json", json.dumps(track, indent=1))
        (pred / "tracking.md").write_text(format_tracking(track))
    images = image_mode(meta)
    write_text_atomic(pred / "evaluation.json", json.dumps(
        {"summary": summary, "images": images, "images_seed": meta.get("images_seed"), "meta": meta}, indent=2))
    head = "" if images == "real" else f"_Image-blind control: `--images {images}`._\n\n"
    (pred / "evaluation.md").write_text(head + format_tables(summary, markdown=True))
    with (pred / "per_frame.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame_id", "lateral_m", "longitudinal_m", "orientation_deg", "position_m",
                    "sigma_x_m", "sigma_y_m", "sigma_yaw_rad", "u_x", "u_y", "u_yaw"])
        for k, r in enumerate(rows):
            w.writerow([r["frame_id"], *(f"{errs[n][k]:.6f}" for n in
                                         ("lateral_m", "longitudinal_m", "orientation_deg", "position_m")),
                        *(f"{v:.6f}" for v in r["sigma"]), *(f"{v:.6f}" for v in r["uncertainty"])])
    if plot:
        from uvilar.engine.viz import plot_drive

        plot_drive(errs, np.array([r["uncertainty"] for r in rows]), pred / "drive.png")
    return summary


def print_summary(summary: dict[str, Any]) -> None:
    print(format_tables(summary))
    skipped = summary.get("num_without_gt", 0)
    if skipped:
        print(f"not scored: {skipped} frames without ground truth (their poses and σ are in predictions.jsonl)")
    t = summary.get("tracking")
    if t:
        nees_txt = f", NEES mean {t['nees_mean']:.2f} (consistent: 3)" if "nees_mean" in t else ""
        print(f"tracking: {t['num_drives']} drives, lost {100 * t['lost_fraction']:.1f} % of frames "
              f"({t['losses']} losses, {t['recovered']} recovered){nees_txt}")
