"""The paper's localization metrics (DESIGN.md conventions).

Per frame: longitudinal error = position error along the ground-truth heading, lateral error =
perpendicular to it (left positive), orientation error = smallest absolute angle difference,
position error = Euclidean. Over a set: MAE and RMSE of |lateral|, |longitudinal| (m) and
orientation (°); Recall@1/3/5 m lateral and longitudinal, Recall@1/3/5° orientation, position
Recall@1/3/5 m — the percentage of frames strictly below the threshold.

Of the predicted σ: :func:`uncertainty_correlation` (does σ rank the frames by their error,
Spearman's ρ) and :func:`uncertainty_calibration` (the fraction of errors within 1σ and 2σ).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uvilar.geometry import wrap_angle

THRESHOLDS = (1.0, 3.0, 5.0)


def pose_errors(pred_pose: ArrayLike, gt_pose: ArrayLike) -> dict[str, NDArray[np.float64]]:
    """Per-frame errors of poses [N, 3] (x m, y m, yaw rad) in one frame (world or crop).

    Returns lateral_m, longitudinal_m (signed, in the GT vehicle frame), orientation_deg
    (absolute, ≤ 180) and position_m, each [N].
    """
    p = np.asarray(pred_pose, dtype=np.float64).reshape(-1, 3)
    g = np.asarray(gt_pose, dtype=np.float64).reshape(-1, 3)
    dx, dy = p[:, 0] - g[:, 0], p[:, 1] - g[:, 1]
    c, s = np.cos(g[:, 2]), np.sin(g[:, 2])
    return {
        "lateral_m": -s * dx + c * dy,
        "longitudinal_m": c * dx + s * dy,
        "orientation_deg": np.degrees(np.abs(wrap_angle(p[:, 2] - g[:, 2]))),
        "position_m": np.hypot(dx, dy),
    }


def recall(errors: ArrayLike, threshold: float) -> float:
    """Percentage of |errors| strictly below ``threshold``."""
    e = np.abs(np.asarray(errors, dtype=np.float64))
    return float(100.0 * np.mean(e < threshold)) if e.size else float("nan")


def summarize(errors: Mapping[str, ArrayLike]) -> dict[str, Any]:
    """The paper's tables from per-frame errors (as returned by :func:`pose_errors`)."""
    lat = np.abs(np.asarray(errors["lateral_m"], dtype=np.float64))
    lon = np.abs(np.asarray(errors["longitudinal_m"], dtype=np.float64))
    ori = np.abs(np.asarray(errors["orientation_deg"], dtype=np.float64))
    pos = np.asarray(errors["position_m"], dtype=np.float64)
    out: dict[str, Any] = {"num_frames": int(lat.size)}
    for name, e in (("lateral_m", lat), ("longitudinal_m", lon), ("orientation_deg", ori)):
        out[f"{name}_mae"] = float(e.mean()) if e.size else float("nan")
        out[f"{name}_rmse"] = float(np.sqrt((e**2).mean())) if e.size else float("nan")
    for t in THRESHOLDS:
        out[f"lateral_recall@{t:g}m"] = recall(lat, t)
        out[f"longitudinal_recall@{t:g}m"] = recall(lon, t)
        out[f"orientation_recall@{t:g}deg"] = recall(ori, t)
        out[f"position_recall@{t:g}m"] = recall(pos, t)
    return out


def format_tables(summary: dict[str, Any], markdown: bool = False) -> str:
    """The two paper tables (errors; recalls) as aligned text or Markdown."""
    err_head = ["", "MAE", "RMSE"]
    err_rows = [
        ["lateral (m)", summary["lateral_m_mae"], summary["lateral_m_rmse"]],
        ["longitudinal (m)", summary["longitudinal_m_mae"], summary["longitudinal_m_rmse"]],
        ["orientation (°)", summary["orientation_deg_mae"], summary["orientation_deg_rmse"]],
    ]
    rec_head = ["recall (%)", *(f"@{t:g}" for t in THRESHOLDS)]
    rec_rows = [
        ["lateral (m)", *(summary[f"lateral_recall@{t:g}m"] for t in THRESHOLDS)],
        ["longitudinal (m)", *(summary[f"longitudinal_recall@{t:g}m"] for t in THRESHOLDS)],
        ["orientation (°)", *(summary[f"orientation_recall@{t:g}deg"] for t in THRESHOLDS)],
        ["position (m)", *(summary[f"position_recall@{t:g}m"] for t in THRESHOLDS)],
    ]

    def fmt(rows: list[list[Any]], digits: int) -> list[list[str]]:
        return [[r[0], *(f"{v:.{digits}f}" for v in r[1:])] for r in rows]

    blocks = []
    for head, rows in ((err_head, fmt(err_rows, 3)), (rec_head, fmt(rec_rows, 2))):
        if markdown:
            lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            lines += ["| " + " | ".join(r) + " |" for r in rows]
        else:
            widths = [max(len(str(x[k])) for x in [head, *rows]) for k in range(len(head))]
            lines = [
                "  ".join(
                    str(x).rjust(w) if k else str(x).ljust(w) for k, (x, w) in enumerate(zip(r, widths, strict=True))
                )
                for r in [head, *rows]
            ]
        blocks.append("\n".join(lines))
    title = f"{summary['num_frames']} frames"
    return (f"**{title}**\n\n" if markdown else f"{title}\n") + "\n\n".join(blocks) + "\n"


def rank_average(values: ArrayLike) -> NDArray[np.float64]:
    """Ranks 1…n of ``values`` (float[n]), tied values sharing the mean of their ranks:
    ``[10, 20, 20, 30] → [1, 2.5, 2.5, 4]``."""
    x = np.asarray(values, np.float64).ravel()
    order = np.argsort(x, kind="stable")
    xs = x[order]
    starts = np.flatnonzero(np.r_[True, xs[1:] != xs[:-1]])
    ends = np.r_[starts[1:], x.size]
    ranks = np.empty(x.size)
    ranks[order] = np.repeat((starts + ends + 1) / 2.0, ends - starts)  # mean of ranks start+1 … end
    return ranks


def spearman(a: ArrayLike, b: ArrayLike) -> float:
    """Spearman's rank correlation of two equally long samples: the Pearson correlation of their
    tie-averaged ranks (as ``scipy.stats.spearmanr``); NaN when either is constant."""
    ra, rb = rank_average(a), rank_average(b)
    if ra.size != rb.size:
        raise ValueError(f"spearman needs samples of one length, got {ra.size} and {rb.size}")
    da, db = ra - ra.mean(), rb - rb.mean()
    denom = math.sqrt(float(da @ da) * float(db @ db))
    return float(da @ db) / denom if denom > 0 else float("nan")


def _errors_and_sigmas(
    rows: Sequence[Mapping[str, Any]],
) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Per DoF: (absolute error [N], predicted σ [N]) of prediction rows — position (σ_xy =
    √(σx² + σy²)), lateral and longitudinal (σx, σy of the crop frame projected onto the true
    heading), orientation (°, σ_yaw in rad)."""
    errs = pose_errors([r["pose_world"] for r in rows], [r["gt_pose_world"] for r in rows])
    sigma = np.array([r["sigma"] for r in rows], np.float64).reshape(-1, 3)
    # σ is along the crop (prior) axes; the errors along the true heading, Δ away from them
    delta = np.array([r["gt_pose_in_crop"][2] for r in rows], np.float64)
    c2, s2 = np.cos(delta) ** 2, np.sin(delta) ** 2
    var_x, var_y = sigma[:, 0] ** 2, sigma[:, 1] ** 2
    return {
        "position": (np.abs(errs["position_m"]), np.hypot(sigma[:, 0], sigma[:, 1])),
        "lateral": (np.abs(errs["lateral_m"]), np.sqrt(s2 * var_x + c2 * var_y)),
        "longitudinal": (np.abs(errs["longitudinal_m"]), np.sqrt(c2 * var_x + s2 * var_y)),
        "orientation": (np.abs(errs["orientation_deg"]), sigma[:, 2]),
    }


def uncertainty_correlation(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Spearman rank correlation of predicted σ with the absolute error: position (σ_xy =
    √(σx² + σy²)), lateral and longitudinal (σx, σy of the crop frame projected onto the true
    heading) and orientation (σ_yaw); NaN when the σ or the errors are all equal (a model
    without uncertainty)."""
    return {
        name: float("nan") if np.ptp(s) == 0 or np.ptp(e) == 0 else spearman(s, e)
        for name, (e, s) in _errors_and_sigmas(rows).items()
    }


def uncertainty_calibration(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Fraction of frames whose absolute error lies within 1σ and within 2σ, per DoF (lateral,
    longitudinal — σx, σy of the crop frame projected onto the true heading — and orientation).
    A calibrated Gaussian σ gives 0.683 and 0.954; lower = overconfident, higher = underconfident.
    Keys ``<dof>@1σ`` and ``<dof>@2σ``."""
    pairs = _errors_and_sigmas(rows)
    out: dict[str, float] = {}
    for name in ("lateral", "longitudinal", "orientation"):
        e, sd = pairs[name]
        if name == "orientation":
            sd = np.degrees(sd)
        for k in (1, 2):
            out[f"{name}@{k}σ"] = float(np.mean(e < k * sd)) if e.size else float("nan")
    return out
