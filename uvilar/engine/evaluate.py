"""Evaluate predictions: the paper's tables, printed and written as JSON and Markdown.

``evaluate_predictions(PRED)`` writes next to the predictions::

    PRED/evaluation.json    {"summary": {...metrics...}, "images": "real" | "zero" | "shuffle",
                             "images_seed": int | null, "meta": {...}}
    PRED/evaluation.md      the two tables in Markdown (headed by the image mode unless real)
    PRED/per_frame.csv      frame_id, lateral_m, longitudinal_m, orientation_deg, position_m,
                            sigma_x_m, sigma_y_m, sigma_yaw_rad, u_x, u_y, u_yaw
    PRED/drive.png          errors and uncertainties along the sequence
    PRED/tracking.json|md   tracking runs (``uvilar track``, ``meta["tracking"]``) only: errors per
                            drive, lost frames and recovery, NEES (:func:`uvilar.metrics.tracking_summary`)

Every file is written atomically (:mod:`uvilar.io`: a temporary file fsynced, then renamed). The
summary holds ``sigma_coverage``: per DoF (x, y, yaw of the crop frame) the fraction of errors
within 1σ and 2σ of the σ the rows carry (calibrated where ``uvilar infer`` applied a calibration,
``calibration`` in the summary says which). ``calibration=FILE`` calibrates an uncalibrated PRED's
σ for the scoring (refused when PRED is calibrated already, or the file was fitted for another model).

Predictions are scored only against the ground truth of the sample set they were made on (the set
and split ``uvilar infer`` records in ``meta.json`` as ``data`` / ``split``, or ``data=`` given
here), never against the ``gt_pose_world`` a ``predictions.jsonl`` carries (a file can say
anything). Refused with one line naming the frame: a frame id given twice, a frame id that is not
in that split, a non-finite pose, a negative or non-finite σ. Frames of the split without a
prediction are counted (``num_missing``, the first ids in ``missing_frames``) and reported.

Only frames with ground truth in the set are scored. In a mixed set the others are left out of every file and counted as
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
from uvilar.geometry import relative
from uvilar.io import atomic_file, open_input, short, write_text_atomic
from uvilar.metrics import format_tables, format_tracking, pose_errors, summarize, tracking_summary


def image_mode(meta: dict[str, Any]) -> str:
    """The ``--images`` mode the predictions were made with (``real`` for those written before the option)."""
    return str(meta.get("images", "real"))


def has_ground_truth(row: dict[str, Any]) -> bool:
    """Whether a prediction row can be scored (it has a ground-truth pose)."""
    return bool(row.get("has_gt", True)) and row.get("gt_pose_world") is not None


MISSING_LISTED = 20  # frame ids of a split without a prediction listed in the summary


def _finite_vector(value: Any, size: int) -> list[float] | None:
    """``value`` as ``size`` finite floats, or None when it is not that."""
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    return [float(x) for x in v] if v.shape == (size,) and np.all(np.isfinite(v)) else None


def check_rows(rows: list[Any], rows_path: Path, truth: dict[str, Any], where: str) -> None:
    """A :class:`UvilarError` naming the first row of ``rows`` that cannot be scored: not an object,
    without a frame id, a frame id given twice or not in ``truth`` (the split's frames), a pose that is
    not 3 finite numbers, a σ that is not 3 finite numbers ≥ 0."""
    seen: dict[str, int] = {}
    for n, r in enumerate(rows, 1):
        if not isinstance(r, dict) or not isinstance(r.get("frame_id"), str):
            raise UvilarError(
                f"{rows_path} line {n} is not a prediction with a frame_id; predict again with `uvilar infer`"
            )
        fid = r["frame_id"]
        if fid in seen:
            raise UvilarError(
                f"{rows_path} lines {seen[fid]} and {n} both predict frame {short(fid)!r}; each frame "
                "is scored once: predict again with `uvilar infer`"
            )
        seen[fid] = n
        if fid not in truth:
            raise UvilarError(
                f"{rows_path} line {n}: frame {short(fid)!r} is not in {where}; predictions are scored "
                "only against the frames of the set they were made on: predict again with `uvilar infer`"
            )
        if _finite_vector(r.get("pose_world"), 3) is None:
            raise UvilarError(
                f"{rows_path} line {n}: frame {short(fid)!r} has pose_world {short(r.get('pose_world'))}, "
                "not 3 finite numbers; predict again with `uvilar infer` (a model that gives "
                "non-finite poses needs retraining)"
            )
        sigma = _finite_vector(r.get("sigma"), 3)
        if sigma is None or min(sigma) < 0:
            raise UvilarError(
                f"{rows_path} line {n}: frame {short(fid)!r} has sigma {short(r.get('sigma'))}, not 3 "
                "finite numbers ≥ 0; predict again with `uvilar infer`"
            )
        if _finite_vector(r.get("uncertainty"), 3) is None:
            raise UvilarError(
                f"{rows_path} line {n}: frame {short(fid)!r} has uncertainty "
                f"{short(r.get('uncertainty'))}, not 3 finite numbers; predict again with `uvilar infer`"
            )


def set_of(meta: dict[str, Any], pred: Path, data: str | None) -> tuple[str, str, str]:
    """(``--data`` spec, split, where it came from) of the set predictions ``pred`` were made on."""
    spec: Any
    if data is not None:
        spec, where = str(data), "--data"
    else:
        spec, where = meta.get("data"), f"{pred / 'meta.json'}"
        if not isinstance(spec, str) or not spec:
            raise UvilarError(
                f"{pred / 'meta.json'} does not say which sample set the predictions were made on; "
                "predict and evaluate in one step: `uvilar evaluate --checkpoint CKPT --data SET`"
            )
    split = meta.get("split")
    if not isinstance(split, str) or not split:
        raise UvilarError(
            f"{pred / 'meta.json'} does not say which split was predicted; predict again with `uvilar infer`"
        )
    return spec, split, where


def _calibrate_rows(meta: dict[str, Any], rows: list[dict[str, Any]], calibration: str | Path, pred: Path) -> Any:
    """Apply the calibration file ``calibration`` to an uncalibrated PRED's rows (in place); its description."""
    from uvilar.calibration import check_model, read_calibration

    if meta.get("calibration"):
        raise UvilarError(
            f"{pred} was predicted with a σ calibration already ({short(meta['calibration'].get('path'))}); "
            "evaluate it without --calibration, or predict again without one"
        )
    sha = meta.get("model_sha256")
    if not isinstance(sha, str):
        raise UvilarError(
            f"{pred / 'meta.json'} does not record the sha256 of its model, so a calibration cannot be "
            "checked against it; predict again with this uvilar (`uvilar infer --calibration FILE`)"
        )
    cal = read_calibration(calibration)
    check_model(cal, sha, str(meta.get("model") or meta.get("checkpoint") or pred))
    for r in rows:
        r["sigma"] = cal.apply(r["sigma"]).tolist()
    return cal.describe()


def sigma_coverage(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Per DoF (crop frame x, y, yaw) the fraction of errors within 1σ and 2σ of the rows' σ
    (:func:`uvilar.calibration.coverage`), the truth (``gt_pose_world``) taken into each row's crop frame."""
    from uvilar.calibration import coverage
    from uvilar.geometry import wrap_angle

    pred = np.array([r["pose_in_crop"] for r in rows], dtype=np.float64).reshape(-1, 3)
    gt = np.array([relative(r["prior_pose"], r["gt_pose_world"]) for r in rows], dtype=np.float64).reshape(-1, 3)
    e = pred - gt
    e[:, 2] = wrap_angle(e[:, 2])
    return coverage(e, np.array([r["sigma"] for r in rows], dtype=np.float64))


def evaluate_predictions(
    pred_dir: str | Path, plot: bool = True, data: str | None = None, calibration: str | Path | None = None
) -> dict[str, Any]:
    """Compute and write the metrics of a PRED directory's frames with ground truth; returns the summary dict.

    The ground truth is the set's (``data``, default the ``data`` recorded in ``meta.json``), for the
    split recorded there; the rows are checked first (:func:`check_rows`). ``calibration``: a σ
    calibration file for an uncalibrated PRED (module docstring)."""
    pred = Path(pred_dir)
    for name, kind in (("meta.json", "json"), ("predictions.jsonl", "jsonl")):  # not a FIFO, not unbounded
        if (pred / name).exists():
            open_input(pred / name, kind, "prediction file").close()
    meta, all_rows = read_predictions(pred)
    if not all_rows:
        raise UvilarError(f"{pred} holds no predictions; run `uvilar infer` on a non-empty split")
    spec, split, where = set_of(meta, pred, data)
    applied = meta.get("calibration")
    if calibration is not None:
        applied = _calibrate_rows(meta, all_rows, calibration, pred)
    from uvilar.engine.data import ground_truth_of

    truth = ground_truth_of(spec, split, where)
    check_rows(all_rows, pred / "predictions.jsonl", truth, f"split {split!r} of {short(spec)} (from {where})")
    predicted = {r["frame_id"] for r in all_rows}
    missing = [fid for fid in truth if fid not in predicted]
    # the set's ground truth, never the rows' own
    scored = [
        {**r, "gt_pose_world": [float(v) for v in gt], "has_gt": True}
        for r in all_rows
        if (gt := truth[r["frame_id"]]) is not None
    ]
    rows = [r for r in scored if has_ground_truth(r)]
    if not rows:
        raise UvilarError(
            f"nothing to score: none of the {len(all_rows)} frames in {pred} has ground truth; the "
            f"poses and σ in {pred / 'predictions.jsonl'} (from `uvilar infer`) are the result"
        )
    errs = pose_errors([r["pose_world"] for r in rows], [r["gt_pose_world"] for r in rows])
    summary = summarize(errs)
    summary["num_without_gt"] = len(all_rows) - len(rows)
    summary["num_missing"] = len(missing)
    summary["missing_frames"] = missing[:MISSING_LISTED]
    summary["ground_truth"] = {"data": spec, "split": split}
    summary["ms_per_frame_median"] = meta.get("ms_per_frame_median")
    if all(r.get("prior_pose") is not None and r.get("pose_in_crop") is not None for r in rows):
        summary["sigma_coverage"] = sigma_coverage(rows)
    summary["calibration"] = applied
    if "tracking" in meta:  # a tracking run: the filtered poses, scored per drive as well
        track = tracking_summary(rows)
        keys = (
            "num_drives",
            "lost_m",
            "lost_fraction",
            "losses",
            "recovered",
            "nees_mean",
            "nees_median",
            "nees_in_95",
            "nees_bounds_95",
            "gated_fraction",
            "gnss_gated_fraction",
            "drives_lost_for_good",
            "recovery_s_mean",
            "recovery_s_max",
            "declared_lost_fraction",
            "relocalizations",
        )
        summary["tracking"] = {k: track["overall"][k] for k in keys if k in track["overall"]}
        write_text_atomic(pred / "tracking.json", json.dumps(track, indent=1))
        write_text_atomic(pred / "tracking.md", format_tracking(track))
    images = image_mode(meta)
    write_text_atomic(
        pred / "evaluation.json",
        json.dumps(
            {"summary": summary, "images": images, "images_seed": meta.get("images_seed"), "meta": meta}, indent=2
        ),
    )
    head = "" if images == "real" else f"_Image-blind control: `--images {images}`._\n\n"
    write_text_atomic(pred / "evaluation.md", head + format_tables(summary, markdown=True))
    with atomic_file(pred / "per_frame.csv") as part, part.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "frame_id",
                "lateral_m",
                "longitudinal_m",
                "orientation_deg",
                "position_m",
                "sigma_x_m",
                "sigma_y_m",
                "sigma_yaw_rad",
                "u_x",
                "u_y",
                "u_yaw",
            ]
        )
        for k, r in enumerate(rows):
            w.writerow(
                [
                    r["frame_id"],
                    *(f"{errs[n][k]:.6f}" for n in ("lateral_m", "longitudinal_m", "orientation_deg", "position_m")),
                    *(f"{v:.6f}" for v in r["sigma"]),
                    *(f"{v:.6f}" for v in r["uncertainty"]),
                ]
            )
    if plot:
        from uvilar.engine.viz import plot_drive

        plot_drive(errs, np.array([r["uncertainty"] for r in rows]), pred / "drive.png")
    return summary


def print_summary(summary: dict[str, Any]) -> None:
    print(format_tables(summary))
    missing = summary.get("num_missing", 0)
    if missing:
        listed = summary.get("missing_frames", [])
        print(
            f"not predicted: {missing} frames of split {summary['ground_truth']['split']!r} have no prediction "
            f"(e.g. {', '.join(map(str, listed[:3]))}); their errors are not in the tables"
        )
    skipped = summary.get("num_without_gt", 0)
    if skipped:
        print(f"not scored: {skipped} frames without ground truth (their poses and σ are in predictions.jsonl)")
    cal = summary.get("calibration")
    print(f"σ calibration: {cal.get('path')}" if cal else "σ calibration: none (the model's own σ)")
    cov = summary.get("sigma_coverage")
    if cov:
        print(
            "σ coverage within 1σ / 2σ (68 % / 95 % if calibrated): "
            + ", ".join(f"{d} {100 * cov[f'{d}@1σ']:.0f} / {100 * cov[f'{d}@2σ']:.0f} %" for d in ("x", "y", "yaw"))
        )
    t = summary.get("tracking")
    if t:
        nees_txt = f", NEES mean {t['nees_mean']:.2f} (consistent: 3)" if "nees_mean" in t else ""
        print(
            f"tracking: {t['num_drives']} drives, lost {100 * t['lost_fraction']:.1f} % of frames "
            f"({t['losses']} losses, {t['recovered']} recovered, {t.get('drives_lost_for_good', 0)} drive(s) "
            f"lost for good){nees_txt}"
        )
