"""The demo's report: metric tables side by side and pictures, as Markdown (``scripts/demo.sh``).

:func:`write_report` (``uvilar demo --set SET --pred U-ViLAR=PRED_A --pred baseline=PRED_B
--out REPORT``) reads the sample set and the ``uvilar evaluate`` outputs
(``PRED/evaluation.json``, ``PRED/predictions.jsonl``) and writes::

    REPORT/report.md          tables (one column per model), uncertainty–error correlation, figures
    REPORT/map.png            the map with the training and held-out trajectories
    REPORT/frames.png         a few held-out frames: image; map with GT / prior / predictions ± 1σ
    REPORT/drive.png          error and predicted σ along the longest held-out drive
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from uvilar.datasets.samples import SampleSet, poses_array, read_sample_set
from uvilar.engine.infer import read_predictions
from uvilar.errors import UvilarError
from uvilar.figures import new_figure, save_figure
from uvilar.io import read_image, read_input_bytes, write_bytes_atomic, write_text_atomic
from uvilar.maps.colours import blend_classes, class_colours
from uvilar.maps.store import TileStore, open_store
from uvilar.metrics import THRESHOLDS, pose_errors, summarize, uncertainty_correlation

COLOURS = ("tab:blue", "tab:red", "tab:purple", "tab:brown")
TABLE_ROWS = [
    ("lateral MAE (m)", "lateral_m_mae"),
    ("longitudinal MAE (m)", "longitudinal_m_mae"),
    ("orientation MAE (°)", "orientation_deg_mae"),
]
TABLE_ROWS += [(f"lateral R@{t:g} m (%)", f"lateral_recall@{t:g}m") for t in THRESHOLDS]
TABLE_ROWS += [(f"longitudinal R@{t:g} m (%)", f"longitudinal_recall@{t:g}m") for t in THRESHOLDS]
TABLE_ROWS += [(f"orientation R@{t:g}° (%)", f"orientation_recall@{t:g}deg") for t in THRESHOLDS]
TABLE_ROWS += [(f"position R@{t:g} m (%)", f"position_recall@{t:g}m") for t in THRESHOLDS]


def compare_table(summaries: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown table: one row per metric of the paper, one column per model."""
    names = list(summaries)
    lines = ["| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, key in [*TABLE_ROWS, ("frames", "num_frames"), ("ms / frame (median)", "ms_per_frame_median")]:
        cells = []
        for n in names:
            v = summaries[n].get(key)
            cells.append("–" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _save(fig: Any, path: Path) -> None:
    save_figure(fig, path, dpi=100, bbox_inches="tight")


def _class_rgb(store: TileStore, coverage: NDArray[np.uint8]) -> NDArray[np.float64]:
    """Coverage [C, H, W] → RGB [H, W, 3] in 0 … 1, the store's legend colours over white."""
    return blend_classes(
        coverage, class_colours(store.metadata.classes) / 255.0, (1.0, 1.0, 1.0), opacity=0.85, dtype=np.float64
    )


def _north_up(store: TileStore, x: float, y: float, size_m: float, res_m: float) -> NDArray[np.float64]:
    return _class_rgb(store, store.crop(x, y, np.pi / 2, size_m, res_m))  # yaw π/2: north-up crop


MAP_MARGIN_M = 40.0  # map around the drives in each panel
MAX_PANEL_M = 400.0  # nearby drives share a panel while it stays at most this wide
MAX_MAP_PANELS = 12  # beyond this, panels grow past MAX_PANEL_M rather than multiply


@dataclass(frozen=True)
class MapPanel:
    """A square, north-up map window (``x0, y0, x1, y1`` metres) and the drives it shows."""

    box_m: tuple[float, float, float, float]
    drives: tuple[str, ...]

    @property
    def size_m(self) -> float:
        return self.box_m[2] - self.box_m[0]

    @property
    def centre_m(self) -> tuple[float, float]:
        return (self.box_m[0] + self.box_m[2]) / 2, (self.box_m[1] + self.box_m[3]) / 2


def square_box(points: NDArray[np.float64], margin_m: float) -> tuple[float, float, float, float]:
    """The smallest square box (``x0, y0, x1, y1``) holding ``points`` (float[N, 2], metres) with at
    least ``margin_m`` on every side, centred on the points' bounding box."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    half = float(max(hi - lo)) / 2 + margin_m
    cx, cy = (lo + hi) / 2
    return float(cx - half), float(cy - half), float(cx + half), float(cy + half)


def map_panels(
    drives: Mapping[str, NDArray[np.float64]],
    margin_m: float = MAP_MARGIN_M,
    max_panel_m: float = MAX_PANEL_M,
    max_panels: int = MAX_MAP_PANELS,
) -> list[MapPanel]:
    """Zoomed map windows for a set of drives (name → positions float[N, 2], metres), so that a
    100 m drive is never a dot on a city-wide map.

    Each panel is the :func:`square_box` of its drives' points plus ``margin_m``. Drives are
    grouped bottom-up, always joining the two groups whose joint panel is smallest, while that
    panel is at most ``max_panel_m`` wide — or while there are more than ``max_panels`` groups.
    Panels are ordered by their first drive's name.
    """
    names = sorted(drives)
    if not names:
        raise UvilarError("no drives to draw on the map; the sample set is empty")
    groups = [[n] for n in names]
    # per group: the bounding box (x0, y0, x1, y1) of its points
    boxes = np.array([[*drives[n].min(axis=0), *drives[n].max(axis=0)] for n in names], np.float64)
    while len(groups) > 1:
        lo = np.minimum(boxes[:, None, :2], boxes[None, :, :2])
        hi = np.maximum(boxes[:, None, 2:], boxes[None, :, 2:])
        side = (hi - lo).max(axis=-1) + 2 * margin_m
        np.fill_diagonal(side, np.inf)
        i, j = (int(k) for k in np.unravel_index(int(np.argmin(side)), side.shape))
        if side[i, j] > max_panel_m and len(groups) <= max_panels:
            break
        i, j = min(i, j), max(i, j)
        groups[i] += groups.pop(j)
        boxes[i] = [*np.minimum(boxes[i, :2], boxes[j, :2]), *np.maximum(boxes[i, 2:], boxes[j, 2:])]
        boxes = np.delete(boxes, j, axis=0)
    panels = [MapPanel(square_box(np.concatenate([drives[n] for n in g]), margin_m), tuple(sorted(g))) for g in groups]
    return sorted(panels, key=lambda p: p.drives[0])


def map_figure(ss: SampleSet, store: TileStore, path: Path, max_panel_px: int = 900) -> list[MapPanel]:
    """The map around the drives with each drive's trajectory (held-out drives in colour): one
    panel zoomed to each group of nearby drives (:func:`map_panels`), read north-up from the
    store at about ``max_panel_px`` per side. Returns the panels."""
    gt = poses_array(ss.samples, "gt")
    by_seq: dict[str, list[int]] = {}
    for k, s in enumerate(ss.samples):
        by_seq.setdefault(s.frame.sequence, []).append(k)
    panels = map_panels({seq: gt[idx, :2] for seq, idx in by_seq.items()})
    cols = min(len(panels), math.ceil(math.sqrt(len(panels))), 4)
    rows = math.ceil(len(panels) / cols)
    side_in = 9.0 if len(panels) == 1 else 4.5
    fig = new_figure(figsize=(side_in * cols, side_in * rows + 0.4), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    labelled: set[str] = set()
    for ax, panel in zip(axes.flat, panels, strict=False):
        cx, cy = panel.centre_m
        size = panel.size_m
        res = max(store.resolution_m, size / max_panel_px)
        x0, y0, x1, y1 = (v - c for v, c in zip(panel.box_m, (cx, cy, cx, cy), strict=True))
        ax.imshow(_north_up(store, cx, cy, size, res), extent=(x0, x1, y0, y1))
        for seq in panel.drives:
            idx = by_seq[seq]
            split = ss.samples[idx[0]].split
            p = gt[idx, :2] - np.array([cx, cy])
            held_out = split not in ("train",)
            colour = "tab:red" if held_out else "tab:blue"
            ax.plot(
                p[:, 0],
                p[:, 1],
                "-",
                lw=2.5 if held_out else 1.5,
                color=colour,
                label=split if split not in labelled else None,
                alpha=0.9,
            )
            labelled.add(split)
            ax.plot(*p[0], "o", color=colour, ms=4)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_xlabel(f"east (m) from {cx:.0f}")
        ax.set_ylabel(f"north (m) from {cy:.0f}")
        names = ", ".join(d.rsplit("/", 1)[-1] for d in panel.drives)
        ax.set_title(names if len(names) <= 60 else f"{len(panel.drives)} drives", fontsize=9)
    for ax in axes.flat[len(panels) :]:
        ax.set_axis_off()
    fig.legend(loc="outside upper right", fontsize=9)
    fig.suptitle(
        f"{len(by_seq)} simulated drives ({', '.join(f'{k} {v}' for k, v in ss.splits.items())} frames)"
        + (f" in {len(panels)} map windows" if len(panels) > 1 else "")
    )
    _save(fig, path)
    return panels


SIGMA_MULTIPLES = (1, 2, 3, 5, 10, 20)


def sigma_multiple(sigmas_m: Sequence[float], window_m: float, min_fraction: float = 0.04) -> int:
    """The smallest of :data:`SIGMA_MULTIPLES` at which the median σ drawn as an ellipse of ±k·σ has a
    radius of at least ``min_fraction`` of the window: small σ would otherwise vanish under the arrows."""
    finite = [s for s in sigmas_m if math.isfinite(s) and s > 0]
    if not finite:
        return 1
    median = float(np.median(finite))
    for k in SIGMA_MULTIPLES:
        if k * median >= min_fraction * window_m:
            return k
    return SIGMA_MULTIPLES[-1]


def _ellipse(ax: Any, centre: NDArray[np.float64], sigma: Sequence[float], yaw: float, colour: str, k: int = 1) -> None:
    from matplotlib.patches import Ellipse

    sx, sy = float(sigma[0]), float(sigma[1])
    # σ are along the crop (prior) frame's axes; 2kσ wide = ±kσ
    for fill, alpha in ((True, 0.18), (False, 1.0)):
        ax.add_patch(
            Ellipse(
                (float(centre[0]), float(centre[1])),
                2 * k * sx,
                2 * k * sy,
                angle=float(np.degrees(yaw)),
                fill=fill,
                color=colour,
                lw=1.8,
                alpha=alpha,
            )
        )


def _arrow(ax: Any, p: NDArray[np.float64], colour: str, label: str, length: float = 4.0) -> None:
    ax.arrow(
        p[0],
        p[1],
        length * np.cos(p[2]),
        length * np.sin(p[2]),
        color=colour,
        width=0.35,
        length_includes_head=True,
        label=label,
    )


def _centred(pose: NDArray[np.float64], origin: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([pose[0] - origin[0], pose[1] - origin[1], pose[2]])


def frames_figure(
    ss: SampleSet,
    preds: Mapping[str, Mapping[str, Mapping[str, Any]]],
    store: TileStore,
    path: Path,
    count: int = 3,
    window_m: float = 16.0,
) -> tuple[list[str], int]:
    """Held-out frames: the camera image and the map with GT, prior and each model's prediction ± k·σ
    (one legend for all panels); returns the frames drawn and k (:func:`sigma_multiple`)."""
    from matplotlib.lines import Line2D

    common = [fid for fid in next(iter(preds.values())) if all(fid in p for p in preds.values())]
    if not common:
        raise UvilarError("the prediction directories share no frame; evaluate the models on the same split")
    picks = [common[int(k)] for k in np.linspace(0, len(common) - 1, min(count, len(common)))]
    by_id = {s.frame.frame_id: s for s in ss.samples}
    # one multiple for every model, chosen for the most confident one (the smallest median σ), so that each reads
    medians = [float(np.median([v for fid in picks for v in rows[fid]["sigma"][:2]])) for rows in preds.values()]
    k_sigma = max(sigma_multiple([m], window_m) for m in medians)
    fig = new_figure(figsize=(13, 4.6 * len(picks) + 0.6))
    axes = fig.subplots(len(picks), 2, squeeze=False, gridspec_kw={"width_ratios": [2.2, 1]})
    colours = {name: COLOURS[k % len(COLOURS)] for k, name in enumerate(preds)}
    for row, fid in enumerate(picks):
        s = by_id[fid]
        cam = s.frame.cameras[0]
        img = read_image(ss.image_path(cam))
        axes[row, 0].imshow(cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img is not None else np.zeros((8, 8, 3)))
        axes[row, 0].set_title(f"{fid} — {cam.name}")
        axes[row, 0].axis("off")
        gt = s.frame.pose
        ax = axes[row, 1]
        half = window_m / 2
        ax.imshow(_north_up(store, gt[0], gt[1], window_m, store.resolution_m), extent=(-half, half, -half, half))
        _arrow(ax, _centred(gt, gt), "tab:green", "ground truth")
        _arrow(ax, _centred(s.prior_pose, gt), "tab:orange", "prior")
        for name, rows in reversed(list(preds.items())):  # the first model drawn last, on top
            r = rows[fid]
            p = _centred(np.asarray(r["pose_world"], np.float64), gt)
            _ellipse(ax, p, r["sigma"], float(s.prior_pose[2]), colours[name], k_sigma)
            _arrow(ax, p, colours[name], name)
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.set_title(f"map, north up (m); ellipses: predicted ±{k_sigma}σ")
    handles = [
        Line2D([], [], color="tab:green", lw=4, label="ground truth"),
        Line2D([], [], color="tab:orange", lw=4, label="prior (input)"),
    ]
    handles += [Line2D([], [], color=c, lw=4, label=f"{n} (ellipse ±{k_sigma}σ)") for n, c in colours.items()]
    fig.legend(
        handles=handles,
        loc="upper center",
        ncol=min(len(handles), 4),
        fontsize=9,
        frameon=False,
        bbox_to_anchor=(0.5, 1.0),
    )
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.5 / (4.6 * len(picks) + 0.6)))
    _save(fig, path)
    return picks, k_sigma


def drive_figure(preds: Mapping[str, Sequence[Mapping[str, Any]]], path: Path) -> str:
    """Position error and predicted σ_xy along the longest held-out drive, one line pair per model."""
    first = next(iter(preds.values()))
    seqs: dict[str, int] = {}
    for r in first:
        seq = r["frame_id"].rsplit("/", 1)[0]
        seqs[seq] = seqs.get(seq, 0) + 1
    seq = max(seqs, key=lambda k: seqs[k])
    fig = new_figure(figsize=(10, 4))
    ax = fig.add_subplot()
    for k, (name, rows) in enumerate(preds.items()):
        mine = [r for r in rows if r["frame_id"].rsplit("/", 1)[0] == seq]
        errs = pose_errors([r["pose_world"] for r in mine], [r["gt_pose_world"] for r in mine])
        sig = np.array([np.hypot(r["sigma"][0], r["sigma"][1]) for r in mine])
        c = COLOURS[k % len(COLOURS)]
        ax.plot(errs["position_m"], "-o", color=c, ms=3, label=f"{name}: position error")
        ax.plot(sig, "--", color=c, label=f"{name}: predicted σ_xy")
    ax.set_xlabel(f"frame of {seq}")
    ax.set_ylabel("metres")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, path)
    return seq


def tracking_section(tracks: Mapping[str, str | Path], out: Path) -> list[str]:
    """Report lines for tracking runs (``uvilar track`` directories): one table row each and the first
    drive's figure of each, copied next to the report."""

    from uvilar.tracking.metrics import tracking_summary

    lines = [
        "## Sequential localization (`uvilar track`)",
        "",
        "Each held-out drive tracked frame by frame: an EKF predicts with odometry, the map crop is cut "
        "around that prediction (closed loop) and the model's pose and σ update the filter. NEES is the "
        "consistency of the filter's covariance (a consistent filter: 3).",
        "",
        "| run | mode | lat MAE (m) | lon MAE (m) | ori MAE (°) | pos R@1m (%) | lost (%) | NEES mean |",
        "|---|---|---|---|---|---|---|---|",
    ]
    figures = []
    for name, track in tracks.items():
        meta, rows = read_predictions(track)
        if "tracking" not in meta:
            raise UvilarError(f"{track} is not a tracking run; make one with `uvilar track`")
        o = tracking_summary(rows)["overall"]
        t = meta["tracking"]
        nees_txt = f"{o['nees_mean']:.2f}" if "nees_mean" in o else "—"
        lines.append(
            f"| {name} | {t['mode']}, {t['loop']} loop | {o['lateral_m_mae']:.2f} | "
            f"{o['longitudinal_m_mae']:.2f} | {o['orientation_deg_mae']:.2f} | {o['position_recall@1m']:.1f} | "
            f"{100 * o['lost_fraction']:.1f} | {nees_txt} |"
        )
        first = sorted((Path(track) / "figures").glob("drive_*.png"))
        if first:
            dest = out / f"track-{''.join(ch if ch.isalnum() else '_' for ch in name)}.png"
            write_bytes_atomic(dest, read_input_bytes(first[0], "image", "tracking figure"))
            figures.append((name, dest.name))
    lines.append("")
    for name, fig in figures:
        lines += [f"{name}: trajectories and the filtered errors with ±2σ:", "", f"![{name}]({fig})", ""]
    return lines


def write_report(
    out_dir: str | Path,
    set_dir: str | Path,
    preds: Mapping[str, str | Path],
    *,
    title: str = "U-ViLAR demo",
    notes: Sequence[str] = (),
    tracks: Mapping[str, str | Path] | None = None,
    metrics_notes: Sequence[str] = (),
) -> Path:
    """Write ``report.md`` and its figures to ``out_dir``; returns the report's path. ``tracks``:
    tracking runs (name → ``uvilar track`` directory) for a sequential-localization section;
    ``metrics_notes``: lines under the metric table (what the comparison means, its budget)."""
    from uvilar.maps.outputs import check_outside_inputs

    ss = read_sample_set(set_dir)  # before the report folder is made: a wrong --set leaves nothing behind
    out = Path(out_dir)
    # the report never lands in what it reads: the set (its images), its stores, the prediction folders
    inputs = [Path(set_dir), *(Path(p) for p in ss.stores.values() if "://" not in str(p))]
    check_outside_inputs(out, [*inputs, *map(Path, preds.values()), *map(Path, (tracks or {}).values())])
    out.mkdir(parents=True, exist_ok=True)
    store = open_store(next(iter(ss.stores.values())))
    summaries, rows = {}, {}
    for name, pred in preds.items():
        ev = Path(pred) / "evaluation.json"
        if not ev.is_file():
            raise UvilarError(f"{ev} is missing; run `uvilar evaluate` on {pred} first")
        summaries[name] = json.loads(ev.read_text())["summary"]
        rows[name] = read_predictions(pred)[1]
    corr = {name: uncertainty_correlation(r) for name, r in rows.items()}
    # the prior itself, as a reference column: a model that learnt nothing scores about this
    first = next(iter(rows.values()))
    summaries["prior (input)"] = summarize(
        pose_errors([r["prior_pose"] for r in first], [r["gt_pose_world"] for r in first])
    )
    map_figure(ss, store, out / "map.png")
    picks, k_sigma = frames_figure(
        ss, {n: {r["frame_id"]: r for r in rs} for n, rs in rows.items()}, store, out / "frames.png"
    )
    seq = drive_figure(rows, out / "drive.png")
    m = ss.manifest
    lines = [
        f"# {title}",
        "",
        *notes,
        "",
        f"Sample set `{ss.path}`: {m['num_samples']} frames, splits {m['splits']}, rig "
        f"{m['source'].get('rig')}, noise `{m['noise']['name']}` (±{ss.search_radius_m:g} m, "
        f"±{ss.search_yaw_deg:g}°), map crop {ss.crop_size_m:g} m.",
        "",
        "## Metrics on the held-out drives",
        "",
        compare_table(summaries),
        *metrics_notes,
        *([""] if metrics_notes else []),
        "## Does the predicted uncertainty follow the error?",
        "",
        "Spearman rank correlation between the predicted σ and the actual error, per frame "
        "(1 = perfectly ordered, 0 = unrelated):",
        "",
        "| model | position (σ_xy vs error) | orientation (σ_yaw vs error) |",
        "|---|---|---|",
    ]
    lines += [f"| {n} | {c['position']:.2f} | {c['orientation']:.2f} |" for n, c in corr.items()]
    lines += [
        "",
        "## The map and the drives",
        "",
        "![map](map.png)",
        "",
        "## Held-out frames",
        "",
        f"Frames {', '.join(f'`{p}`' for p in picks)}; each model's ellipse is its "
        f"predicted ±{k_sigma}σ (σ × {k_sigma}, so that the smallest read at this scale):",
        "",
        "![frames](frames.png)",
        "",
        "## Error and uncertainty along a drive",
        "",
        f"`{seq}`:",
        "",
        "![drive](drive.png)",
        "",
    ]
    if tracks:
        lines += tracking_section(tracks, out)
    path = out / "report.md"
    write_text_atomic(path, "\n".join(lines))
    summary = {"metrics": summaries, "uncertainty_correlation": corr}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=1))
    return path
