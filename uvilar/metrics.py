"""The paper's localization metrics (DESIGN.md conventions).

Per frame: longitudinal error = position error along the ground-truth heading, lateral error =
perpendicular to it (left positive), orientation error = smallest absolute angle difference,
position error = Euclidean. Over a set: MAE and RMSE of |lateral|, |longitudinal| (m) and
orientation (°); Recall@1/3/5 m lateral and longitudinal, Recall@1/3/5° orientation, position
Recall@1/3/5 m — the percentage of frames strictly below the threshold.

Of the predicted σ: :func:`uncertainty_correlation` (does σ rank the frames by their error,
Spearman's ρ) and :func:`uncertainty_calibration` (the fraction of errors within 1σ and 2σ).

Of tracking runs (``uvilar track``; here rather than in :mod:`uvilar.tracking` so that evaluation
and tracking share them without importing each other): χ² quantiles, NEES and its interval
(:func:`nees`, :func:`nees_bounds`) and :func:`tracking_summary` — errors per drive, lost frames,
losses and their recovery time, drives lost for good, relocalizations, NEES.

* ``lost``: a frame whose position error exceeds ``lost_m`` (5 m); a *loss* is a run of lost
  frames, *recovered* when a frame within ``lost_m`` follows it in the same drive (its recovery
  time: from the first lost frame to that one); a drive that ends lost is *lost for good*.
* NEES = eᵀ P⁻¹ e with e = truth ⊖ estimate and P the filter's pose covariance: for a consistent
  estimator its mean over N frames lies in the χ²(3N)/N interval (``nees_bounds``; frames of one
  drive are not independent, so the interval is a yardstick, not a test), and 95 % of the frames
  lie inside the per-frame interval [χ²₃(0.025), χ²₃(0.975)]; far above: over-confident.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uvilar.geometry import wrap_angle

THRESHOLDS = (1.0, 3.0, 5.0)
LOST_M = 5.0  # a tracked frame farther than this from the truth is lost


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


# χ² and NEES (tracking consistency)


def _gamma_p(a: float, x: float) -> float:
    """Regularized lower incomplete gamma P(a, x) (series for x < a + 1, else Lentz's continued fraction)."""
    if x <= 0:
        return 0.0
    log_pre = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1:
        term = total = 1.0 / a
        n = a
        for _ in range(10_000):
            n += 1
            term *= x / n
            total += term
            if abs(term) < abs(total) * 1e-15:
                break
        return min(1.0, total * math.exp(log_pre))
    tiny = 1e-300
    b = x + 1 - a
    c, d = 1 / tiny, 1 / b
    h = d
    for i in range(1, 10_000):
        an = -i * (i - a)
        b += 2
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1 / d
        delta = d * c
        h *= delta
        if abs(delta - 1) < 1e-15:
            break
    return max(0.0, 1.0 - math.exp(log_pre) * h)


def chi2_cdf(x: float, dof: int) -> float:
    """P(χ²(dof) ≤ x)."""
    return _gamma_p(dof / 2.0, x / 2.0)


def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of χ²(dof): Wilson–Hilferty's start refined by bisection on the exact CDF."""
    if not 0 < p < 1 or dof < 1:
        raise ValueError(f"chi2_quantile needs 0 < p < 1 and dof ≥ 1, got {p}, {dof}")
    k = float(dof)
    guess = max(k * (1 - 2 / (9 * k) + _normal_quantile(p) * math.sqrt(2 / (9 * k))) ** 3, 1e-12)
    lo, hi = guess / 2, guess * 2 + 10
    while chi2_cdf(lo, dof) > p:
        lo /= 2
    while chi2_cdf(hi, dof) < p:
        hi *= 2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10 * max(1.0, mid):
            break
    return 0.5 * (lo + hi)


def _normal_quantile(p: float) -> float:
    """Φ⁻¹(p) by Acklam's rational approximation (relative error < 1.2e-9)."""
    a = (
        -3.969683028665376e01,
        2.209460984245205e02,
        -2.759285104469687e02,
        1.383577518672690e02,
        -3.066479806614716e01,
        2.506628277459239e00,
    )
    b = (
        -5.447609879822406e01,
        1.615858368580409e02,
        -1.556989798598866e02,
        6.680131188771972e01,
        -1.328068155288572e01,
    )
    c = (
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e00,
        -2.549732539343734e00,
        4.374664141464968e00,
        2.938163982698783e00,
    )
    d = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00, 3.754408661907416e00)
    lo = 0.02425
    if p < lo:
        q = math.sqrt(-2 * math.log(p))
        return (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / (
            (((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1
        )
    if p > 1 - lo:
        return -_normal_quantile(1 - p)
    q = p - 0.5
    r = q * q
    return (
        (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5])
        * q
        / (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1)
    )


def nees(error: ArrayLike, covariance: ArrayLike) -> float:
    """Normalized estimation error squared eᵀ P⁻¹ e of one estimate (error = truth ⊖ estimate)."""
    e = np.asarray(error, dtype=np.float64).reshape(3)
    return float(e @ np.linalg.solve(np.asarray(covariance, dtype=np.float64).reshape(3, 3), e))


def nees_bounds(num: int, dof: int = 3, p: float = 0.95) -> tuple[float, float]:
    """Two-sided ``p`` interval of the mean NEES over ``num`` independent consistent estimates."""
    if num < 1:
        raise ValueError("nees_bounds needs num ≥ 1")
    lo, hi = (1 - p) / 2, (1 + p) / 2
    return chi2_quantile(lo, dof * num) / num, chi2_quantile(hi, dof * num) / num


def _loss_runs(lost: NDArray[np.bool_], times_s: NDArray[np.float64]) -> tuple[int, int, list[float], bool]:
    """(runs of lost frames, runs followed by a found frame, recovery time of each recovered run (s,
    from its first lost frame to the found one), whether the sequence ends lost)."""
    runs = recovered = 0
    recovery: list[float] = []
    k, n = 0, len(lost)
    while k < n:
        if lost[k]:
            runs += 1
            first = k
            while k < n and lost[k]:
                k += 1
            if k < n:
                recovered += 1
                recovery.append(float(times_s[k] - times_s[first]))
        else:
            k += 1
    return runs, recovered, recovery, bool(n and lost[-1])


def _nees_values(rows: Sequence[Mapping[str, Any]]) -> NDArray[np.float64]:
    values = []
    for r in rows:
        e = np.asarray(r["gt_pose_world"], dtype=np.float64) - np.asarray(r["pose_world"], dtype=np.float64)
        e[2] = float(wrap_angle(e[2]))
        values.append(nees(e, r["filter_cov"]))
    return np.asarray(values, dtype=np.float64)


def _tracking_block(rows: Sequence[Mapping[str, Any]], lost_m: float) -> dict[str, Any]:
    errs = pose_errors([r["pose_world"] for r in rows], [r["gt_pose_world"] for r in rows])
    out = summarize(errs)
    lost = errs["position_m"] > lost_m
    out["lost_fraction"] = float(lost.mean()) if lost.size else float("nan")
    if rows and all("filter_cov" in r for r in rows):
        v = _nees_values(rows)
        out["nees_mean"] = float(v.mean())
        out["nees_median"] = float(np.median(v))
        lo, hi = chi2_quantile(0.025, 3), chi2_quantile(0.975, 3)
        out["nees_in_95"] = float(np.mean((v >= lo) & (v <= hi)))  # a consistent filter: 0.95
        out["nees_bounds_95"] = list(nees_bounds(len(rows)))
    fused = [r["accepted"] for r in rows if r.get("accepted") is not None]
    if fused:
        out["gated_fraction"] = float(np.mean([not a for a in fused]))
    gnss = [r["gnss_accepted"] for r in rows if r.get("gnss_accepted") is not None]
    if gnss:
        out["gnss_gated_fraction"] = float(np.mean([not a for a in gnss]))
    status = [r.get("status") for r in rows if r.get("status") is not None]
    if status:
        out["declared_lost_fraction"] = float(np.mean([s == "lost" for s in status]))
        out["relocalizations"] = int(sum(s == "relocalized" for s in status))
    return out


def tracking_summary(rows: Sequence[Mapping[str, Any]], lost_m: float = LOST_M) -> dict[str, Any]:
    """{"overall": {...}, "drives": {drive: {...}}} of tracking rows (each with ``drive``, ``step``,
    ``timestamp_s``, ``pose_world``, ``gt_pose_world`` and, from :func:`uvilar.tracking.run.track_dataset`,
    ``filter_cov``, ``accepted``, ``gnss_accepted``, ``status``): per drive and overall the paper's
    errors, ``lost_fraction``, ``losses`` / ``recovered`` / ``recovery_s`` (each recovered loss),
    ``lost_for_good``, NEES mean with its 95 % interval and the fraction of frames inside the per-frame
    interval, the gated fractions, the frames the tracker declared lost and its relocalizations."""
    by_drive: dict[str, list[Mapping[str, Any]]] = defaultdict(list)
    for r in rows:
        by_drive[str(r.get("drive", ""))].append(r)
    drives: dict[str, dict[str, Any]] = {}
    runs = recovered = for_good = 0
    recovery_all: list[float] = []
    for d, rs in sorted(by_drive.items()):
        rs = sorted(rs, key=lambda r: r.get("step", 0))
        block = _tracking_block(rs, lost_m)
        pos = pose_errors([r["pose_world"] for r in rs], [r["gt_pose_world"] for r in rs])["position_m"]
        times = np.array([float(r.get("timestamp_s", r.get("step", 0))) for r in rs], dtype=np.float64)
        a, b, rec, ends_lost = _loss_runs(pos > lost_m, times)
        block.update(losses=a, recovered=b, recovery_s=rec, lost_for_good=ends_lost)
        drives[d] = block
        runs, recovered, for_good = runs + a, recovered + b, for_good + int(ends_lost)
        recovery_all += rec
    overall = _tracking_block(rows, lost_m)
    overall.update(
        losses=runs,
        recovered=recovered,
        drives_lost_for_good=for_good,
        recovery_s_mean=float(np.mean(recovery_all)) if recovery_all else None,
        recovery_s_max=float(np.max(recovery_all)) if recovery_all else None,
        lost_m=lost_m,
        num_drives=len(by_drive),
    )
    return {"overall": overall, "drives": drives}


def format_tracking(summary: Mapping[str, Any]) -> str:
    """Markdown: one line overall, then one per drive."""
    head = (
        "| drive | frames | lat MAE | lon MAE | ori MAE | pos R@1m | lost | recovery (s) | NEES mean | gated |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )

    def line(name: str, s: Mapping[str, Any]) -> str:
        nees_m = s.get("nees_mean")
        nees_txt = "—" if nees_m is None else f"{nees_m:.2f}"
        gated_txt = "—" if "gated_fraction" not in s else f"{100 * s['gated_fraction']:.1f} %"
        rec = s.get("recovery_s")
        if rec is None:
            rec = [] if s.get("recovery_s_max") is None else [s["recovery_s_max"]]
        rec_txt = "—" if not rec else f"{max(rec):.1f}"
        if s.get("lost_for_good") or s.get("drives_lost_for_good"):
            rec_txt += " (lost at the end)"
        return (
            f"| {name} | {s['num_frames']} | {s['lateral_m_mae']:.2f} | {s['longitudinal_m_mae']:.2f} | "
            f"{s['orientation_deg_mae']:.2f} | {s['position_recall@1m']:.1f} | {100 * s['lost_fraction']:.1f} % | "
            f"{rec_txt} | {nees_txt} | {gated_txt} |\n"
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
    text += (
        f"Lost (position error > {o['lost_m']:g} m): {o['losses']} time(s), recovered {o['recovered']}, "
        f"{o.get('drives_lost_for_good', 0)} drive(s) lost for good."
    )
    if "relocalizations" in o:
        text += f" The tracker relocalized {o['relocalizations']} time(s)."
    return text + "\n"
