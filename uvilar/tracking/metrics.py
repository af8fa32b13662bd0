"""Metrics of tracking runs: the paper's errors per drive and overall, lost frames, recovery, NEES.

* ``lost``: a frame whose position error exceeds ``lost_m`` (5 m); a *loss* is a run of lost
  frames, *recovered* when a frame within ``lost_m`` follows it in the same drive.
* NEES = eᵀ P⁻¹ e with e = truth ⊖ estimate and P the filter's covariance: for a consistent
  estimator its mean over N frames lies in the χ²(3N)/N interval (``nees_bounds``); far above
  means σ is over-confident, far below under-confident.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from uvilar.geometry import wrap_angle
from uvilar.metrics import pose_errors, summarize
from uvilar.tracking.filter import chi2_quantile, nees, nees_bounds

LOST_M = 5.0


def _losses(lost: NDArray[np.bool_]) -> tuple[int, int]:
    """(runs of lost frames, runs followed by a found frame)."""
    runs = recovered = 0
    k, n = 0, len(lost)
    while k < n:
        if lost[k]:
            runs += 1
            while k < n and lost[k]:
                k += 1
            recovered += int(k < n)
        else:
            k += 1
    return runs, recovered


def _block(rows: Sequence[Mapping[str, Any]], lost_m: float) -> dict[str, Any]:
    errs = pose_errors([r["pose_world"] for r in rows], [r["gt_pose_world"] for r in rows])
    out = summarize(errs)
    lost = errs["position_m"] > lost_m
    out["lost_fraction"] = float(lost.mean()) if lost.size else float("nan")
    if all("filter_cov" in r for r in rows):
        values = []
        for r in rows:
            e = np.asarray(r["gt_pose_world"], dtype=np.float64) - np.asarray(r["pose_world"], dtype=np.float64)
            e[2] = float(wrap_angle(e[2]))
            values.append(nees(e, r["filter_cov"]))
        v = np.asarray(values)
        out["nees_mean"] = float(v.mean())
        out["nees_median"] = float(np.median(v))
        lo, hi = chi2_quantile(0.025, 3), chi2_quantile(0.975, 3)
        out["nees_in_95"] = float(np.mean((v >= lo) & (v <= hi)))  # a consistent filter: 0.95
    fused = [r["accepted"] for r in rows if r.get("accepted") is not None]
    if fused:
        out["gated_fraction"] = float(np.mean([not a for a in fused]))
    return out


def tracking_summary(rows: Sequence[Mapping[str, Any]], lost_m: float = LOST_M) -> dict[str, Any]:
    """{"overall": {...}, "drives": {drive: {...}}, losses, recovered, nees bounds} of tracking rows
    (each with ``drive`` and, from :func:`uvilar.tracking.run.track_dataset`, ``filter_cov``)."""
    by_drive: dict[str, list[Mapping[str, Any]]] = defaultdict(list)
    for r in rows:
        by_drive[str(r.get("drive", ""))].append(r)
    drives = {d: _block(rs, lost_m) for d, rs in sorted(by_drive.items())}
    runs = recovered = 0
    for rs in by_drive.values():
        rs = sorted(rs, key=lambda r: r.get("step", 0))
        pos = pose_errors([r["pose_world"] for r in rs], [r["gt_pose_world"] for r in rs])["position_m"]
        a, b = _losses(pos > lost_m)
        runs, recovered = runs + a, recovered + b
    overall = _block(rows, lost_m)
    overall.update(losses=runs, recovered=recovered, lost_m=lost_m, num_drives=len(by_drive))
    if "nees_mean" in overall:
        overall["nees_bounds_95"] = list(nees_bounds(len(rows)))
    return {"overall": overall, "drives": drives}


def format_tracking(summary: Mapping[str, Any]) -> str:
    """Markdown: one line overall, then one per drive."""
    head = (
        "| drive | frames | lat MAE | lon MAE | ori MAE | pos R@1m | lost | NEES mean | gated |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )

    def line(name: str, s: Mapping[str, Any]) -> str:
        nees_m = s.get("nees_mean")
        nees_txt = "—" if nees_m is None else f"{nees_m:.2f}"
        gated_txt = "—" if "gated_fraction" not in s else f"{100 * s['gated_fraction']:.1f} %"
        return (
            f"| {name} | {s['num_frames']} | {s['lateral_m_mae']:.2f} | {s['longitudinal_m_mae']:.2f} | "
            f"{s['orientation_deg_mae']:.2f} | {s['position_recall@1m']:.1f} | {100 * s['lost_fraction']:.1f} % | "
            f"{nees_txt} | {gated_txt} |\n"
        )

    o = summary["overall"]
    text = head + line("**all**", o) + "".join(line(d, s) for d, s in summary["drives"].items())
    if "nees_bounds_95" in o:
        lo, hi = o["nees_bounds_95"]
        text += (
            f"\nNEES: mean {o['nees_mean']:.2f} (a consistent filter: 3, 95 % interval of the mean "
            f"[{lo:.2f}, {hi:.2f}]); {100 * o['nees_in_95']:.0f} % of frames inside the per-frame 95 % "
            "interval. "
        )
    text += f"Lost (position error > {o['lost_m']:g} m): {o['losses']} time(s), recovered {o['recovered']}.\n"
    return text
