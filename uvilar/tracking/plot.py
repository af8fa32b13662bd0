"""Pictures of a tracked drive: the trajectories, and the errors with their ±2σ bands against time.

Drawn on :func:`uvilar.figures.new_figure` (no pyplot, no global backend change), written
atomically.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from uvilar.figures import new_figure, save_figure
from uvilar.geometry import wrap_angle


def _frame_sigma(cov: NDArray[np.float64], yaw: float) -> tuple[float, float, float]:
    """σ (longitudinal, lateral, yaw) of a world covariance in the frame at heading ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, s], [-s, c]])
    xy = rot @ cov[:2, :2] @ rot.T
    return math.sqrt(max(xy[0, 0], 0)), math.sqrt(max(xy[1, 1], 0)), math.sqrt(max(cov[2, 2], 0))


def plot_tracked_drive(rows: Sequence[Mapping[str, Any]], path: str | Path, title: str = "") -> Path:
    """One drive's rows (from :func:`uvilar.tracking.run.track_dataset`) → PNG: left the trajectories
    (ground truth, GNSS prior, per-frame measurements, filtered) in metres from the start; right the
    filtered lateral / longitudinal / heading errors with ±2σ of the filter against time."""
    rs = sorted(rows, key=lambda r: r.get("step", 0))
    gt = np.array([r["gt_pose_world"] for r in rs])
    est = np.array([r["pose_world"] for r in rs])
    meas = np.array([r["measurement_world"] for r in rs])
    gnss = np.array([r["gnss_prior"] for r in rs])
    t = np.array([r.get("timestamp_s", k) for k, r in enumerate(rs)], dtype=np.float64)
    t = t - t[0]
    o = gt[0, :2]
    fig = new_figure(figsize=(12, 5.5))
    grid = fig.add_gridspec(3, 2, width_ratios=(1.1, 1.0))
    ax = fig.add_subplot(grid[:, 0])
    ax.plot(gt[:, 0] - o[0], gt[:, 1] - o[1], "k-", lw=2, label="ground truth")
    ax.plot(gnss[:, 0] - o[0], gnss[:, 1] - o[1], "x", color="tab:orange", ms=5, label="GNSS prior")
    ax.plot(meas[:, 0] - o[0], meas[:, 1] - o[1], ".", color="tab:blue", ms=6, label="per-frame model")
    ax.plot(est[:, 0] - o[0], est[:, 1] - o[1], "-", color="tab:green", lw=1.5, label="filtered")
    rejected = np.array([r.get("accepted") is False for r in rs])
    if rejected.any():
        ax.plot(
            meas[rejected, 0] - o[0],
            meas[rejected, 1] - o[1],
            "o",
            mfc="none",
            color="tab:red",
            ms=8,
            label="gated out",
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title or str(rs[0].get("drive", "")))
    dx, dy = est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1]
    c, s = np.cos(gt[:, 2]), np.sin(gt[:, 2])
    errors = {
        "longitudinal (m)": c * dx + s * dy,
        "lateral (m)": -s * dx + c * dy,
        "heading (°)": np.degrees(wrap_angle(est[:, 2] - gt[:, 2])),
    }
    sig = np.array([_frame_sigma(np.asarray(r["filter_cov"]), float(g[2])) for r, g in zip(rs, gt, strict=True)])
    bands = {"longitudinal (m)": sig[:, 0], "lateral (m)": sig[:, 1], "heading (°)": np.degrees(sig[:, 2])}
    for k, (name, e) in enumerate(errors.items()):
        a = fig.add_subplot(grid[k, 1])
        a.fill_between(t, -2 * bands[name], 2 * bands[name], color="tab:green", alpha=0.2, label="±2σ (filter)")
        a.plot(t, e, "-", color="tab:green", label="filtered error")
        a.axhline(0, color="k", lw=0.5)
        a.set_ylabel(name, fontsize=8)
        if k == 0:
            a.legend(fontsize=7, loc="upper right")
        if k == 2:
            a.set_xlabel("time (s)")
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def plot_tracking_run(rows: Sequence[Mapping[str, Any]], out_dir: str | Path, max_drives: int = 6) -> list[Path]:
    """The first ``max_drives`` drives of a run → ``OUT/drive_<name>.png``."""
    by: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        by.setdefault(str(r.get("drive", "")), []).append(r)
    paths = []
    from uvilar.engine.viz import figure_file_name

    used: set[str] = set()
    for name in sorted(by)[:max_drives]:
        safe = figure_file_name(str(name), used)  # one file per drive, whatever its name holds
        paths.append(plot_tracked_drive(by[name], Path(out_dir) / f"drive_{safe}.png", name))
    return paths
