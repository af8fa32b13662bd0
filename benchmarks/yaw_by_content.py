"""Where the heading evidence is: a model's yaw correction, split by how much building the camera's view holds.

    .venv/bin/python benchmarks/yaw_by_content.py --store out/bench_v3/stores/bayreuth.zarr \\
        out/bench_v3/eval/uvilar-fine out/bench_v3/eval/baseline-fine

For every predicted frame, the map's building cells inside the front camera's BEV (1–32 m ahead, the
81° field of view of the simulated KITTI rig, sampled every metre at the true pose) are counted; the
frames are split into terciles of that count, and per tercile the Pearson correlation of the
predicted yaw correction (prediction − prior) with the true one (truth − prior) and the orientation
MAE of the model and of the prior are printed. For the optimal linear read-out the orientation RMSE
is σ_prior·√(1 − corr²), so the correlation says how much heading a model can recover.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from uvilar.maps.store import TileStore


def building_cells(
    store: TileStore, x: float, y: float, yaw: float, reach_m: float = 32.0, half_fov_tan: float = 0.85
) -> int:
    """Map building cells (1 m steps) in the camera's view at (x, y, yaw)."""
    g, bi = store.grid, store.class_index("building")
    half = math.ceil((reach_m + 8) / g.resolution_m)
    col0 = int((x - g.origin_x_m) / g.resolution_m) - half
    row0 = int((g.origin_y_m - y) / g.resolution_m) - half
    win = np.asarray(store.read(row0, col0, 2 * half, 2 * half))[bi] > 127
    u, v = np.meshgrid(np.arange(1.0, reach_m), np.arange(-reach_m / 2, reach_m / 2), indexing="ij")
    keep = np.abs(v) <= u * half_fov_tan
    u, v = u[keep], v[keep]
    px, py = x + u * math.cos(yaw) - v * math.sin(yaw), y + u * math.sin(yaw) + v * math.cos(yaw)
    cols = ((px - g.origin_x_m) / g.resolution_m).astype(int) - col0
    rows = ((g.origin_y_m - py) / g.resolution_m).astype(int) - row0
    return int(win[rows, cols].sum())


def main() -> int:
    from uvilar.engine.infer import read_predictions
    from uvilar.geometry import wrap_angle
    from uvilar.maps.store import open_store

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--store", type=Path, required=True, help="the test city's tile store")
    p.add_argument("predictions", type=Path, nargs="+", help="`uvilar evaluate` output folders")
    args = p.parse_args()
    store = open_store(args.store)
    print("| predictions | frames | building cells (median) | yaw corr | ori MAE | prior ori MAE |")
    print("|---|---|---|---|---|---|")
    for pred in args.predictions:
        rows = read_predictions(pred)[1]
        nb = np.array([building_cells(store, *r["gt_pose_world"]) for r in rows])
        gt, prior, est = (np.array([r[k][2] for r in rows]) for k in ("gt_pose_world", "prior_pose", "pose_world"))
        t, z = np.degrees(wrap_angle(gt - prior)), np.degrees(wrap_angle(est - prior))
        q1, q2 = np.quantile(nb, [1 / 3, 2 / 3])
        for name, sel in (("fewest", nb <= q1), ("middle", (nb > q1) & (nb <= q2)), ("most", nb > q2)):
            if sel.sum() < 3:
                continue
            corr = float(np.corrcoef(t[sel], z[sel])[0, 1])
            print(
                f"| {pred.name} ({name} buildings) | {int(sel.sum())} | {int(np.median(nb[sel]))} | {corr:.2f} | "
                f"{np.mean(np.abs(t[sel] - z[sel])):.3f}° | {np.mean(np.abs(t[sel])):.3f}° |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
