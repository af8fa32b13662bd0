"""Where along U-ViLAR's pipeline the pose evidence survives: correction slopes per stage.

Each prediction row of U-ViLAR carries ``stage_pose`` (see :mod:`uvilar.engine.infer`): the pose
in the prior's crop frame after the raw votes (their argmax), the decoder's joint volume (its
mode), the marginal histograms (their means), the coarse pose and the fine pose. In the crop
frame the prior is the origin, so a stage's pose *is* its correction of the prior. For each
stage and DoF, the least-squares slope of that correction against the true one (the ground
truth in the crop frame) says how much of the prior's error the stage removes: 1 = all of it,
0 = it returns the prior whatever the images show; the Pearson correlation says how reliably.
A slope that drops from one stage to the next points at the stage that throws evidence away.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

STAGES = ("votes", "joint", "histograms", "coarse", "fine")
DOFS = (("x", 0), ("y", 1), ("yaw", 2))


def _fit(pred: NDArray[np.float64], truth: NDArray[np.float64]) -> tuple[float, float]:
    t, p = truth - truth.mean(), pred - pred.mean()
    var_t, var_p = float(t @ t), float(p @ p)
    slope = float(t @ p) / var_t if var_t > 0 else math.nan
    corr = float(t @ p) / math.sqrt(var_t * var_p) if var_t > 0 and var_p > 0 else math.nan
    return slope, corr


def stage_slopes(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Prediction rows with ``stage_pose`` and ``gt_pose_in_crop`` → {"<dof>_slope/<stage>": …,
    "<dof>_corr/<stage>": …} for x, y (crop axes) and yaw; empty when the rows carry no stages."""
    rows = [r for r in rows if "stage_pose" in r and "gt_pose_in_crop" in r]
    if not rows:
        return {}
    stages = np.array([r["stage_pose"] for r in rows], np.float64)  # [N, S, 3]
    gt = np.array([r["gt_pose_in_crop"] for r in rows], np.float64)  # [N, 3]
    out: dict[str, float] = {}
    for s in range(stages.shape[1]):
        name = STAGES[s] if s < len(STAGES) else f"stage{s}"
        for dof, d in DOFS:
            pred = stages[:, s, d]
            truth = gt[:, d]
            if d == 2:  # wrapped differences from the prior (0)
                pred, truth = np.arctan2(np.sin(pred), np.cos(pred)), np.arctan2(np.sin(truth), np.cos(truth))
            out[f"{dof}_slope/{name}"], out[f"{dof}_corr/{name}"] = _fit(pred, truth)
    return out


def format_stage_slopes(slopes: Mapping[str, float]) -> str:
    """A Markdown table: one row per stage, slope (corr) per DoF."""
    stages = [s for s in (*STAGES, *(k.split("/")[1] for k in slopes)) if f"yaw_slope/{s}" in slopes]
    stages = list(dict.fromkeys(stages))
    lines = ["| stage | x slope (corr) | y slope (corr) | yaw slope (corr) |", "|---|---|---|---|"]
    for s in stages:
        cells = [f"{slopes[f'{d}_slope/{s}']:.2f} ({slopes[f'{d}_corr/{s}']:.2f})" for d, _ in DOFS]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
