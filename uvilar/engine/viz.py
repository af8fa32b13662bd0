"""Pictures for a failing frame and for a drive (the paper's Figs. 5/6 in spirit).

Drawn on :func:`uvilar.figures.new_figure` (no pyplot, no global backend change).

* :func:`plot_frame` — the map crop with ground truth, prior and prediction; the perceptual
  uncertainty field U_P; the association P for a few visual cells over the map (with each
  cell's true position); the per-DoF histograms.
* :func:`plot_drive` — lateral / longitudinal / orientation error and the per-DoF
  uncertainties along a sequence of frames.
* :func:`figure_file_name` — a file name per frame id (``a/b``, ``a_b``, ``a b``, ``a:b`` get four).
* :class:`FrameFigures` — collects the first frames of an inference and draws them with
  :func:`plot_frame` (``uvilar infer --figures N``).
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from uvilar.figures import new_figure, save_figure
from uvilar.maps.colours import blend_classes
from uvilar.maps.grid import vehicle_to_crop_pixel

if TYPE_CHECKING:
    from uvilar.batch import Batch
    from uvilar.model.contract import Prediction


def figure_file_name(name: str, used: set[str], max_chars: int = 80) -> str:
    """A file name (without suffix) for ``name`` (a frame id or drive name), unique among ``used``
    (compared case-insensitively, for case-insensitive file systems) and added to it.

    A name that is already a safe file name is kept; any other becomes its safe form plus a short
    hash of the name itself (``a/b`` → ``a_b-<8 hex>``), so ids that differ only in the characters
    a file name cannot hold still get their own files, and the same id always the same file."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name).lstrip(".")[:max_chars] or "_"
    if safe != name:
        safe = f"{safe}-{hashlib.sha1(name.encode()).hexdigest()[:8]}"
    out, n = safe, 1
    while out.lower() in used:
        n += 1
        out = f"{safe}-{n}"
    used.add(out.lower())
    return out


def _arrow(ax: Any, pose: NDArray[np.float64], size_px: int, res_m: float, colour: str, label: str) -> None:
    i, j = vehicle_to_crop_pixel(pose[0], pose[1], size_px, res_m)
    length = 0.06 * size_px
    # heading: +x_vehicle points to −row, +y_vehicle to −column
    dj, di = -np.sin(pose[2]) * length, -np.cos(pose[2]) * length
    ax.arrow(
        float(j),
        float(i),
        float(dj),
        float(di),
        color=colour,
        width=0.004 * size_px,
        label=label,
        length_includes_head=True,
    )


def map_rgb(crop: NDArray[np.float32]) -> NDArray[np.float64]:
    """Multi-channel coverage [C, S, S] in [0, 1] → an RGB image [S, S, 3] in [0, 1] (one tab10
    colour per class over white: a batch's crop comes without its store's legend)."""
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    colours = [cmap(c % 10)[:3] for c in range(crop.shape[0])]
    return blend_classes(crop, colours, (1.0, 1.0, 1.0), full=1.0, opacity=0.8, dtype=np.float64)


def plot_frame(
    path: str | Path,
    map_crop: NDArray[np.float32],
    map_resolution_m: float,
    gt_in_crop: NDArray[np.float64],
    pred_in_crop: NDArray[np.float64],
    title: str = "",
    uncertainty_field: NDArray[np.float32] | None = None,
    assoc: list[tuple[NDArray[np.float32], NDArray[np.float64]]] | None = None,
    hists: dict[str, NDArray[np.float32]] | None = None,
) -> None:
    """One frame's figure. assoc: (P over the map BEV [Hm, Wm], true position (x, y) m) per cell."""
    s = map_crop.shape[-1]
    panels = 1 + (uncertainty_field is not None) + (1 if assoc else 0) + (1 if hists else 0)
    fig = new_figure(figsize=(4.2 * panels, 4.2))
    axes = fig.subplots(1, panels, squeeze=False)
    ax = axes[0, 0]
    ax.imshow(map_rgb(map_crop))
    _arrow(ax, np.zeros(3), s, map_resolution_m, "black", "prior")
    _arrow(ax, np.asarray(gt_in_crop), s, map_resolution_m, "tab:green", "ground truth")
    _arrow(ax, np.asarray(pred_in_crop), s, map_resolution_m, "tab:red", "prediction")
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title(title or "map crop (prior frame, heading up)", fontsize=9)
    k = 1
    if uncertainty_field is not None:
        im = axes[0, k].imshow(uncertainty_field, cmap="magma")
        fig.colorbar(im, ax=axes[0, k], fraction=0.046)
        axes[0, k].set_title("perceptual uncertainty U_P (visual BEV)", fontsize=9)
        k += 1
    if assoc:
        ax = axes[0, k]
        total = np.sum([a for a, _ in assoc], axis=0)
        ax.imshow(total, cmap="viridis")
        hm = total.shape[-1]
        res = s * map_resolution_m / hm
        for n, (_, xy) in enumerate(assoc):
            i, j = vehicle_to_crop_pixel(xy[0], xy[1], hm, res)
            ax.plot(float(j) - 0.5, float(i) - 0.5, "x", color="w", ms=8, mew=2)
            ax.annotate(str(n), (float(j), float(i)), color="w", fontsize=8)
        ax.set_title("association P of visual cells (× = true position)", fontsize=9)
        k += 1
    if hists:
        ax = axes[0, k]
        for name, p in hists.items():
            ax.plot(np.linspace(-1, 1, len(p)), p, label=name)
        ax.set(xlabel="bin (normalized range)", title="per-DoF pose histograms")
        ax.legend(fontsize=7)
    for a in axes[0, : 1 + (uncertainty_field is not None) + (1 if assoc else 0)]:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def plot_drive(errors: dict[str, NDArray[np.float64]], uncertainty: NDArray[np.float64], path: str | Path) -> None:
    """Errors (E_lat, E_lon, E_yaw) and uncertainties (U_x, U_y, U_yaw) per frame → PNG."""
    n = len(errors["lateral_m"])
    t = np.arange(n)
    fig = new_figure(figsize=(9, 5))
    axes = fig.subplots(2, 1, sharex=True)
    axes[0].plot(t, np.abs(errors["lateral_m"]), label="|E_lat| (m)")
    axes[0].plot(t, np.abs(errors["longitudinal_m"]), label="|E_lon| (m)")
    axes[0].plot(t, errors["orientation_deg"], label="E_yaw (°)")
    axes[0].set(ylabel="error", title="errors and uncertainties along the sequence")
    axes[0].legend(fontsize=8)
    if uncertainty.size:
        for d, name in enumerate(("U_x", "U_y", "U_yaw")):
            axes[1].plot(t, uncertainty[:, d], label=name)
    axes[1].set(xlabel="frame", ylabel="uncertainty")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


class FrameFigures:
    """The figures of ``uvilar infer --figures N``: :meth:`on_batch` (the ``on_batch`` hook of
    :func:`uvilar.engine.infer.predict_dataset`) keeps the first ``count`` frames' map crop,
    ground truth, prediction and the model's extras (U_P, the association, the histograms);
    :meth:`write` draws one :func:`plot_frame` per frame into ``ROOT/figures/`` (the
    ``extra_writer`` of :func:`uvilar.engine.infer.write_predictions`)."""

    def __init__(self, count: int) -> None:
        self.count = count
        self.frames: list[dict[str, Any]] = []

    def on_batch(self, batch: Batch, pred: Prediction) -> None:
        for i in range(len(batch["frame_id"])):
            if len(self.frames) >= self.count:
                return
            ex = {k: v[i].detach().float().cpu().numpy() for k, v in pred.extras.items()}
            self.frames.append(
                {
                    "id": batch["frame_id"][i],
                    "map": batch["map"][i].float().cpu().numpy(),
                    "res": float(batch["map_resolution_m"][i]),
                    "gt": batch["gt_pose_in_crop"][i].double().cpu().numpy(),
                    "pred": pred.pose_in_crop[i].double().cpu().numpy(),
                    "ex": ex,
                }
            )

    def write(self, root: Path) -> None:
        import torch

        from uvilar.model.warp import se2_apply

        used: set[str] = set()
        for f in self.frames:
            ex = f["ex"]
            assoc = None
            if "assoc_maps" in ex:  # each visual cell's true position: its crop point moved by the GT pose
                true_xy = se2_apply(
                    torch.from_numpy(f["gt"]).float().view(1, 3), torch.from_numpy(ex["assoc_points"]).float()
                ).numpy()
                assoc = list(zip(ex["assoc_maps"], true_xy.astype(np.float64), strict=True))
            unc = ex["uncertainty_field"][0] if "uncertainty_field" in ex else None
            hists = {k: ex[k] for k in ("hist_x", "hist_y", "hist_yaw") if k in ex}
            name = figure_file_name(str(f["id"]), used)  # frame ids hold '/': one file per frame all the same
            plot_frame(
                root / "figures" / f"{name}.png",
                f["map"],
                f["res"],
                f["gt"],
                f["pred"],
                title=str(f["id"]),
                uncertainty_field=unc,
                assoc=assoc,
                hists=hists,
            )
