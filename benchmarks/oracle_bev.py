"""The information ceiling of a sample set: how well a *perfect* bird's-eye view localizes.

For each frame the template is the simulated world's own class coverage (the map as the world
differs from it: elements missing, displaced, extra — what the camera photographs) sampled on the
visual BEV grid at the true pose, inside the camera's field of view and ground reach. It is
matched against the map (the tile store) by exhaustive search over the prior's box (coarse grid,
then a fine one around the best), scoring the sum of squared class differences. What this oracle
cannot recover, no model that sees the same BEV can: e.g. the longitudinal position on a straight
road, or the heading where the view holds only a few metres of road edge.

    .venv/bin/python benchmarks/oracle_bev.py --set out/bench_v3/sets/bayreuth-fine-test \\
        --store out/bench_v3/stores/bayreuth.zarr [--bev-res 1.0] [--no-perturb] [--classes road,building]
        [--feature-stride 8 --image-size 96,192]   # the BEV as blurred as a feature map of that stride sees it
    .venv/bin/python benchmarks/oracle_bev.py --set out/bench_v3/sets/bayreuth-reloc-test \
        --store out/bench_v3/stores/bayreuth.zarr   # reloc: ±30 m / ±30°, refined from the 8 best coarse poses

Occlusion is ignored (the oracle sees behind buildings), so the figures are an upper bound.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from uvilar.maps.store import open_store
from uvilar.sim.world import WorldConfig, build_world, read_coverage


def bev_points(res: float, x_range: tuple[float, float], y_half: float, fov_deg: float, min_x: float) -> np.ndarray:
    """Vehicle-frame cell centres [N, 2] (x forward, y left) inside the camera's view."""
    xs = np.arange(x_range[0] + res / 2, x_range[1], res)
    ys = np.arange(-y_half + res / 2, y_half, res)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], -1)
    keep = (np.abs(np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))) <= fov_deg / 2) & (pts[:, 0] >= min_x)
    return pts[keep]


def smear_points(pts: np.ndarray, cam_x: float, cam_h: float, fx: float, fy: float, samples: int = 7) -> np.ndarray:
    """Where a camera's feature map cannot tell a BEV cell from its neighbours: for each cell [N, 2] the
    ground points [N, S², 2] that fall in the same feature pixel (±½ a pixel in row and column around
    the cell's projection; ``fx``, ``fy``: focal lengths in feature pixels, the camera at ``cam_x``
    forward, ``cam_h`` up, looking ahead). Far cells share a feature row over tens of metres of
    range: a BEV lifted from that feature map has the same value over all of them."""
    r = pts[:, 0] - cam_x
    v = fy * cam_h / r  # feature rows below the horizon
    u = fx * pts[:, 1] / r  # feature columns left of the centre
    d = np.linspace(-0.5, 0.5, samples)
    vv = np.clip(v[:, None, None] + d[None, :, None], 1e-3, None)
    uu = u[:, None, None] + d[None, None, :]
    rr = fy * cam_h / vv  # range of each sub-row
    xs = cam_x + np.broadcast_to(rr, (len(pts), samples, samples))
    ys = uu * rr / fx
    return np.stack([xs, ys], -1).reshape(len(pts), samples * samples, 2)


def to_pixels(world_xy: torch.Tensor, grid) -> torch.Tensor:
    """World metres [..., 2] → grid_sample coordinates in [-1, 1] of a north-up raster."""
    col = (world_xy[..., 0] - grid.origin_x_m) / grid.resolution_m
    row = (grid.origin_y_m - world_xy[..., 1]) / grid.resolution_m
    return torch.stack([2 * col / grid.width_px - 1, 2 * row / grid.height_px - 1], -1)


def place(pose: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Poses [K, 3] (x, y, yaw) × vehicle points [N, 2] → world points [K, N, 2]."""
    c, s = torch.cos(pose[:, 2:3]), torch.sin(pose[:, 2:3])
    return torch.stack([pose[:, :1] + c * pts[:, 0] - s * pts[:, 1], pose[:, 1:2] + s * pts[:, 0] + c * pts[:, 1]], -1)


def search(
    raster: torch.Tensor,
    grid,
    template: torch.Tensor,
    pts: torch.Tensor,
    centre: torch.Tensor,
    half_m: float,
    half_rad: float,
    steps: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Best pose on a steps³ grid of ±half around centre [3], and the score volume."""
    ox = torch.linspace(-half_m, half_m, steps, dtype=torch.float64)
    oyaw = torch.linspace(-half_rad, half_rad, steps, dtype=torch.float64)
    yy, xx, aa = torch.meshgrid(ox, ox, oyaw, indexing="ij")
    cand = centre + torch.stack([xx.ravel(), yy.ravel(), aa.ravel()], -1)
    scores = []
    for chunk in cand.split(2048):
        g = to_pixels(place(chunk, pts), grid).float().unsqueeze(0)  # [1, K, N, 2]
        m = F.grid_sample(raster, g, align_corners=False, padding_mode="zeros")[0]  # [C, K, N]
        scores.append(-((m - template.T.unsqueeze(1)) ** 2).sum((0, 2)))
    s = torch.cat(scores)
    return cand[int(s.argmax())], s


def locate(
    raster: torch.Tensor,
    grid,
    template: torch.Tensor,
    pts: torch.Tensor,
    prior: torch.Tensor,
    box_m: float,
    box_rad: float,
    hypotheses: int = 8,
) -> torch.Tensor:
    """Coarse-to-fine search of the prior's box: a 23³ grid, then 13³ grids around the best.

    A box whose coarse step exceeds 0.25 m (``reloc``: 2.9 m / 2.9° over ±30 m / ±30°) is refined
    level by level (each 13³ grid spans ± one step of the last) from each of the ``hypotheses``
    best coarse poses, so that a basin narrower than a coarse step is not lost to a wider one."""
    half_m, half_rad = box_m * 1.1, box_rad * 1.1
    best, s = search(raster, grid, template, pts, prior, half_m, half_rad, 23)
    step_m, step_rad = 2 * half_m / 22, 2 * half_rad / 22
    if step_m <= 0.25:  # the fine box: one more level
        return search(raster, grid, template, pts, best, 0.15, math.radians(0.15), 13)[0]
    ox = torch.linspace(-half_m, half_m, 23, dtype=torch.float64)
    oyaw = torch.linspace(-half_rad, half_rad, 23, dtype=torch.float64)
    yy, xx, aa = torch.meshgrid(ox, ox, oyaw, indexing="ij")
    cand = prior + torch.stack([xx.ravel(), yy.ravel(), aa.ravel()], -1)
    finals = []
    for start in cand[s.topk(hypotheses).indices]:
        c, hm, hr = start, step_m, step_rad
        while hm > 0.15:
            c, sc = search(raster, grid, template, pts, c, hm, hr, 13)
            hm, hr = 2 * hm / 12, 2 * hr / 12
        c, sc = search(raster, grid, template, pts, c, 0.15, math.radians(0.15), 13)
        finals.append((float(sc.max()), c))
    return max(finals, key=lambda t: t[0])[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", type=Path, required=True)
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--bev-res", type=float, default=1.0)
    ap.add_argument("--reach-m", type=float, default=32.0)
    ap.add_argument("--fov-deg", type=float, default=None, help="default: from the first camera's intrinsics")
    ap.add_argument("--no-perturb", action="store_true", help="the world = the map (sanity check: errors ≈ 0)")
    ap.add_argument("--classes", default="", help="comma list of class names to match on (default: all)")
    ap.add_argument(
        "--feature-stride",
        type=int,
        default=0,
        help="smear the perfect BEV as a feature map of this stride would (0: no smearing)",
    )
    ap.add_argument("--image-size", default="96,192", help="H,W the images are resized to (with --feature-stride)")
    ap.add_argument("--max-frames", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    store = open_store(args.store)
    manifest = json.loads((args.set / "manifest.json").read_text())
    box_m = float(manifest.get("search_radius_m") or 2.0)
    box_rad = math.radians(float(manifest.get("search_yaw_deg") or 2.0))
    rows = [json.loads(line) for line in (args.set / "samples.jsonl").read_text().splitlines() if line.strip()]
    if args.max_frames:
        rows = rows[: args.max_frames]
    by_drive: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_drive[r["frame"]["sequence"]].append(r)
    cam = rows[0]["frame"]["cameras"][0]
    k = np.array(cam["intrinsics"])
    fov = args.fov_deg or 2 * math.degrees(math.atan(cam["width_px"] / 2 / k[0, 0]))
    c2v = np.array(cam["cam_to_vehicle"])
    below = (cam["height_px"] - k[1, 2]) / k[1, 1]  # the lowest pixel ray's slope below the optical axis
    min_x = c2v[0, 3] + c2v[2, 3] / max(below, 1e-3)
    pts = torch.from_numpy(bev_points(args.bev_res, (0.0, args.reach_m), args.reach_m / 2, fov, min_x))
    smear = None
    if args.feature_stride:
        h_img, w_img = (int(v) for v in args.image_size.split(","))
        fx = k[0, 0] * w_img / cam["width_px"] / args.feature_stride
        fy = k[1, 1] * h_img / cam["height_px"] / args.feature_stride
        smear = torch.from_numpy(smear_points(pts.numpy(), c2v[0, 3], c2v[2, 3], fx, fy))
    names = store.class_names
    chans = [names.index(c) for c in args.classes.split(",") if c] if args.classes else list(range(len(names)))
    cfg = (
        WorldConfig(missing_fraction=0.0, displaced_fraction=0.0, extra_fraction=0.0)
        if args.no_perturb
        else WorldConfig(
            **{
                k2: v
                for k2, v in manifest["options"].get("world", {}).items()
                if k2 in WorldConfig.__dataclass_fields__ and not isinstance(v, list)
            }
        )
    )
    errs = []
    rng = np.random.default_rng(args.seed)
    for frames in by_drive.values():
        poses = np.array([f["frame"]["pose"] for f in frames])
        world = build_world(store, poses, rng, cfg)
        cov_map = read_coverage(store, world.grid)
        raster = torch.from_numpy(cov_map[..., chans]).permute(2, 0, 1).float().div(255).unsqueeze(0)
        wraster = torch.from_numpy(world.coverage[..., chans]).permute(2, 0, 1).float().div(255).unsqueeze(0)
        for f in frames:
            gt = torch.tensor(f["frame"]["pose"], dtype=torch.float64)
            prior = torch.tensor(f["prior_pose"], dtype=torch.float64)
            if smear is None:
                g = to_pixels(place(gt.view(1, 3), pts), world.grid).float().unsqueeze(0)
                template = F.grid_sample(wraster, g, align_corners=False)[0, :, 0].T  # [N, C]
            else:  # each cell: the mean over the ground its feature pixel covers
                n, ss = smear.shape[:2]
                g = to_pixels(place(gt.view(1, 3), smear.reshape(-1, 2)), world.grid).float().unsqueeze(0)
                template = F.grid_sample(wraster, g, align_corners=False)[0, :, 0].view(-1, n, ss).mean(-1).T
            best = locate(raster, world.grid, template, pts, prior, box_m, box_rad)
            d = (best - gt).numpy()
            yaw_err = math.atan2(math.sin(d[2]), math.cos(d[2]))
            fwd = np.array([math.cos(gt[2]), math.sin(gt[2])])
            lon, lat = float(d[:2] @ fwd), float(d[0] * -fwd[1] + d[1] * fwd[0])
            dp = (prior - gt).numpy()
            errs.append(
                [
                    lat,
                    lon,
                    math.degrees(yaw_err),
                    float(dp[:2] @ np.array([-fwd[1], fwd[0]])),
                    float(dp[:2] @ fwd),
                    math.degrees(math.atan2(math.sin(dp[2]), math.cos(dp[2]))),
                ]
            )
        e = np.abs(np.array(errs))
        print(
            f"{len(errs)} frames: oracle MAE lat {e[:, 0].mean():.3f} m lon {e[:, 1].mean():.3f} m "
            f"ori {e[:, 2].mean():.3f}°  (prior {e[:, 3].mean():.3f} / {e[:, 4].mean():.3f} / {e[:, 5].mean():.3f})",
            flush=True,
        )
    e = np.array(errs)
    a = np.abs(e)
    out = {
        "frames": len(errs),
        "bev_res_m": args.bev_res,
        "feature_stride": args.feature_stride,
        "image_size": args.image_size if args.feature_stride else None,
        "fov_deg": fov,
        "min_ground_x_m": min_x,
        "perturbed": not args.no_perturb,
        "classes": [names[c] for c in chans],
        "mae": {"lateral_m": a[:, 0].mean(), "longitudinal_m": a[:, 1].mean(), "orientation_deg": a[:, 2].mean()},
        "median": {
            "lateral_m": np.median(a[:, 0]),
            "longitudinal_m": np.median(a[:, 1]),
            "orientation_deg": np.median(a[:, 2]),
        },
        "recall@1": {
            "lateral": (a[:, 0] < 1).mean() * 100,
            "longitudinal": (a[:, 1] < 1).mean() * 100,
            "orientation": (a[:, 2] < 1).mean() * 100,
        },
        "prior_mae": {"lateral_m": a[:, 3].mean(), "longitudinal_m": a[:, 4].mean(), "orientation_deg": a[:, 5].mean()},
        "yaw_corr": float(np.corrcoef(e[:, 5] - e[:, 2], e[:, 5])[0, 1]),
    }
    print(json.dumps(out, indent=1, default=float))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
