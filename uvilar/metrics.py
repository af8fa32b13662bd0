"""The paper's localization metrics (DESIGN.md conventions).

Per frame: longitudinal error = position error along the ground-truth heading, lateral error =
perpendicular to it (left positive), orientation error = smallest absolute angle difference,
position error = Euclidean. Over a set: MAE and RMSE of |lateral|, |longitudinal| (m) and
orientation (°); Recall@1/3/5 m lateral and longitudinal, Recall@1/3/5° orientation, position
Recall@1/3/5 m — the percentage of frames strictly below the threshold.
"""

from __future__ import annotations

from collections.abc import Mapping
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
            lines = ["  ".join(str(x).rjust(w) if k else str(x).ljust(w) for k, (x, w) in enumerate(zip(r, widths, strict=True)))
                     for r in [head, *rows]]
        blocks.append("\n".join(lines))
    title = f"{summary['num_frames']} frames"
    return (f"**{title}**\n\n" if markdown else f"{title}\n") + "\n\n".join(blocks) + "\n"
