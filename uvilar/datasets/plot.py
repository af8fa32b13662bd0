"""A plot of a sample set's trajectories (ground truth and priors) over its map."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uvilar.datasets.samples import SampleSet, poses_array, remote_stores_allowed
from uvilar.figures import new_figure, save_figure
from uvilar.maps.store import open_store

MAX_BACKGROUND_PX = 2048  # largest map background rendered (per side), to bound memory


def plot_sample_set(ss: SampleSet, out_path: str | Path, max_background_m: float = 2000.0) -> Path:
    """Write a PNG per store panel: map coverage (max over classes), GT tracks, priors.

    The background is the store cropped north-up around the tracks; areas wider than
    ``max_background_m`` are drawn without background (the tracks alone).
    """
    keys = sorted({s.store for s in ss.samples})
    fig = new_figure(figsize=(6 * len(keys), 6), layout="constrained")
    axes = fig.subplots(1, len(keys), squeeze=False)
    for ax, key in zip(axes[0], keys, strict=True):
        samples = [s for s in ss.samples if s.store == key]
        # frames without ground truth (a GNSS log alone) are drawn by their priors only
        with_gt = [s for s in samples if s.frame.has_gt]
        gt, prior = poses_array(with_gt, "gt"), poses_array(samples, "prior")
        known = np.concatenate([gt[:, :2], prior[:, :2]])
        lo = known.min(0) - ss.crop_size_m / 2
        hi = known.max(0) + ss.crop_size_m / 2
        side = float(max(hi - lo))
        centre = (lo + hi) / 2
        where = ss.stores[key]
        # a URL store only where the user allows remote stores (a shared set names the host)
        if side <= max_background_m and (
            (isinstance(where, str) and remote_stores_allowed())
            or (isinstance(where, Path) and (where / "zarr.json").is_file())
        ):
            store = open_store(ss.stores[key], cache_mb=32)
            res = max(store.resolution_m, side / MAX_BACKGROUND_PX)
            # yaw = pi/2: a north-up crop (see uvilar.maps.grid)
            crop = store.crop(float(centre[0]), float(centre[1]), np.pi / 2, side, resolution_m=res)
            extent = (centre[0] - side / 2, centre[0] + side / 2, centre[1] - side / 2, centre[1] + side / 2)
            ax.imshow(crop.max(axis=0), cmap="Greys", extent=extent, origin="upper", vmin=0, vmax=255 * 2)
        for seq in sorted({s.frame.sequence for s in with_gt}):
            idx = [i for i, s in enumerate(with_gt) if s.frame.sequence == seq]
            order = sorted(idx, key=lambda i: with_gt[i].frame.timestamp_s)
            ax.plot(gt[order, 0], gt[order, 1], "-", lw=1.5, label=f"{seq} (GT)" if len(keys) < 8 else None)
        ax.scatter(prior[:, 0], prior[:, 1], s=6, c="tab:red", label="priors")
        ax.quiver(gt[:, 0], gt[:, 1], np.cos(gt[:, 2]), np.sin(gt[:, 2]), angles="xy", scale=40, width=0.003)
        ax.set_aspect("equal")
        no_gt = f", {len(samples) - len(with_gt)} without ground truth" if len(with_gt) < len(samples) else ""
        ax.set_title(f"store {key!r}: {len(samples)} samples{no_gt}, noise {ss.noise['name']}")
        ax.set_xlabel("x (m, east)")
        ax.set_ylabel("y (m, north)")
        ax.legend(fontsize=7, loc="best")
    return save_figure(fig, out_path, dpi=110)
