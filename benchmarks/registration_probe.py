"""What U-ViLAR's refinement (eqs. 12–14) adds: the posterior over the candidates, read out several ways.

    .venv/bin/python benchmarks/registration_probe.py --set out/bench_accuracy/sets/bayreuth-fine-test \\
        out/bench_accuracy/runs/uvilar-fine/checkpoints/last.pt out/bench_accuracy/runs/uvilar-fine-s1/...

For each checkpoint the test split is run once (eval mode) and, per frame, the registration's posterior
over its Ds × Hs × Ws candidates is kept. Printed per checkpoint: the orientation (and lateral /
longitudinal) MAE, recall at 1° and the correction's slope and correlation (prediction − prior against
truth − prior; 1 = the whole correction, 0 = the prior returned) of

* ``coarse``: the coarse pose, the window's centre (eq. 11; what the refinement starts from);
* ``fine``: the posterior mean (the model's output);
* ``argmax``: the candidate of highest posterior;
* ``yaw median``: the median of the posterior's yaw marginal (the MAE-optimal read-out of it);
* ``hist mean``: the mean of the coarse yaw histogram (eq. 10);

how informative the posterior is: the share of frames whose argmax is the window's centre, the
median largest yaw-marginal probability and entropy (log Ds = uniform), and the median spread
(max − min) of D_fused over the yaw candidates at the centre position. A refinement that works moves
``fine`` away from ``coarse`` towards the truth; one that sees nothing returns the centre. Last, the
yaw evidence of the learned features themselves: eq. 12's cost at the *true* position over the true yaw
± 3° (0.5° steps) — features that hold heading put its minimum at the truth. For a template-matching
baseline checkpoint only that counterpart is printed: its score over its rotations at the true cell.
U-ViLAR's line of statistics also counts the visible association rows whose eq. 5 ReLU passes nothing
(every pre-activation ≤ 0: P exactly uniform, no gradient to S), the paper-literal variant's collapse.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def correction_fit(pred: Array, truth: Array) -> tuple[float, float]:
    """Least-squares slope and Pearson correlation of ``pred`` against ``truth`` (corrections from the prior)."""
    t = truth - truth.mean()
    p = pred - pred.mean()
    slope = float((t * p).sum() / max(float((t * t).sum()), 1e-30))
    den = math.sqrt(float((t * t).sum()) * float((p * p).sum()))
    return slope, float((t * p).sum() / den) if den > 0 else 0.0


def readouts(
    candidates: Array, posterior: Array, fine: Array, coarse: Array, hist_yaw: Array, yaw_range_rad: float
) -> tuple[dict[str, Array], dict[str, float]]:
    """Per-frame poses [N, 3] (crop frame, the prior at 0) of each read-out, and the posterior's shape.

    candidates [N, Ds, Hs, Ws, 3], posterior [N, Ds, Hs, Ws], fine / coarse [N, 3], hist_yaw [N, Nφ] over
    ±``yaw_range_rad``. Returns ({name: [N, 3]}, {statistic: value})."""
    n, ds = posterior.shape[:2]
    flat = candidates.reshape(n, -1, 3)
    best = posterior.reshape(n, -1).argmax(-1)
    argmax = flat[np.arange(n), best]
    pyaw = posterior.reshape(n, ds, -1).sum(-1)
    yaws = candidates[:, :, 0, 0, 2]
    # the marginal as mass spread evenly over each candidate's bin: the cdf at the bin edges
    half = 0.5 * (yaws[:, 1:2] - yaws[:, :1]) if ds > 1 else np.zeros((n, 1))
    edges = np.concatenate([yaws[:, :1] - half, yaws + half], -1)
    cdf = np.concatenate([np.zeros((n, 1)), np.cumsum(pyaw, -1)], -1)
    median = np.array([np.interp(0.5, cdf[i], edges[i]) for i in range(n)])
    centres = np.linspace(-yaw_range_rad, yaw_range_rad, hist_yaw.shape[1])
    hist_mean = (hist_yaw * centres).sum(-1)
    out = {
        "coarse": coarse,
        "fine": fine,
        "argmax": argmax,
        "yaw median": np.concatenate([fine[:, :2], median[:, None]], -1),
        "hist mean": np.concatenate([coarse[:, :2], hist_mean[:, None]], -1),
    }
    centre_index = (
        (ds // 2) * (posterior.shape[2] * posterior.shape[3])
        + (posterior.shape[2] // 2) * posterior.shape[3]
        + posterior.shape[3] // 2
    )
    ent = -(pyaw * np.log(np.clip(pyaw, 1e-12, None))).sum(-1)
    stats = {
        "argmax at the centre %": 100.0 * float(np.mean(best == centre_index)),
        "yaw max prob (median)": float(np.median(pyaw.max(-1))),
        "yaw entropy (median)": float(np.median(ent)),
        "uniform entropy": math.log(ds),
    }
    return out, stats


SWEEP_DEG = np.linspace(-3.0, 3.0, 13)  # yaw offsets from the truth of the true-position sweep


def true_position_sweep(model: Any, o: dict[str, Any], gt: Any, map_resolution_m: Any) -> Any:
    """D of eq. 12 (the visibility-weighted mean over the visual cells) at the true position and the
    true yaw + :data:`SWEEP_DEG` → [B, len(SWEEP_DEG)]: do the learned features prefer the true heading
    when the position is known?"""
    import torch
    import torch.nn.functional as F

    from uvilar.model.registration import visible_first

    b = gt.shape[0]
    offs = torch.from_numpy(np.radians(SWEEP_DEG)).float()
    cand = gt.view(b, 1, 1, 1, 3).repeat(1, len(offs), 1, 1, 1)
    cand[..., 2] = cand[..., 2] + offs.view(1, -1, 1, 1)
    weights = o["visible"].flatten(1).float()
    keep, pts = visible_first(weights > 0, model.vis_points)
    fv = o["fv"]
    fv_keep = torch.gather(F.normalize(fv.flatten(2), dim=1), 2, keep.unsqueeze(1).expand(-1, fv.shape[1], -1))
    valid = o["map_valid_bev"].unsqueeze(1).float()
    d = model.reg.cost(
        fv_keep, F.normalize(o["fm"], dim=1), pts, torch.gather(weights, 1, keep), valid, map_resolution_m, cand
    )
    return d[:, :, 0, 0]


def dead_association_rows(model: Any, o: dict[str, Any]) -> Any:
    """Per visible association row, whether eq. 5's ReLU passes nothing: every pre-activation of the 1×1
    conv on [S, tile(U_P)] is ≤ 0, so S_uncert is 0, P exactly uniform and no gradient reaches S → bool [n]
    (empty without the uncertainty mix or on pooled association cells)."""
    ga = model.ga
    if ga.mix is None or "uncertainty_field" not in o or model.stride != 1:
        return np.zeros(0, dtype=bool)
    valid = o["map_valid_bev"].flatten(1).bool()
    s_uncert, _ = ga(o["fv"].float(), o["fm"].float(), o["uncertainty_field"].float(), valid)  # the model's own eq. 5
    dead = s_uncert.masked_fill(~valid.unsqueeze(1), 0.0).amax(-1) <= 0
    return dead[o["visible"].flatten(1)].numpy()


def run(checkpoint: Path, set_dir: Path, batch_size: int) -> dict[str, Any]:
    """The model's registration outputs over the test split → arrays by name."""
    import torch
    from torch.utils.data import DataLoader

    import uvilar

    loaded = uvilar.load_model(checkpoint)
    if loaded.name not in ("uvilar", "template-matching"):
        raise SystemExit(f"{checkpoint}: a {loaded.name} checkpoint; this probe reads U-ViLAR or the baseline")
    data = uvilar.open_dataset(set_dir, "test", loaded)
    model = loaded.model.eval()
    if loaded.name == "template-matching":
        return baseline_true_cell(model, data, batch_size)
    keys = ("candidates", "posterior", "pose_fine", "pose_coarse", "hist_yaw", "cost")
    acc: dict[str, list[Any]] = {k: [] for k in (*keys, "gt", "sweep", "dead_rows")}
    loader = DataLoader(data.dataset, batch_size=batch_size, shuffle=False, collate_fn=data.collate)
    with torch.no_grad():
        for batch in loader:
            o = model(batch)
            if "posterior" not in o:
                raise SystemExit(f"{checkpoint}: the refinement is off (registration: false); nothing to probe")
            for k in keys:
                acc[k].append(o[k].double().numpy())
            gt = batch["gt_pose_in_crop"].float()
            acc["gt"].append(gt.double().numpy())
            acc["sweep"].append(true_position_sweep(model, o, gt, batch["map_resolution_m"].float()).double().numpy())
            acc["dead_rows"].append(dead_association_rows(model, o))
    arrays = {k: np.concatenate(v) for k, v in acc.items()}
    arrays["yaw_range_rad"] = math.radians(float(model.config.pose_range_deg))
    return arrays


def baseline_true_cell(model: Any, data: Any, batch_size: int) -> dict[str, Any]:
    """The template-matching baseline's counterpart of the sweep: its score over its rotations at the
    true position's cell → the argmax rotation's yaw error [N] (radians)."""
    import torch
    from torch.utils.data import DataLoader

    from uvilar.model.warp import crop_cell_index

    errors = []
    loader = DataLoader(data.dataset, batch_size=batch_size, shuffle=False, collate_fn=data.collate)
    with torch.no_grad():
        for batch in loader:
            scores = model(batch)["log_scores"]  # [B, R, Hm, Wm]
            b, _, hm, _ = scores.shape
            gt = batch["gt_pose_in_crop"].float()
            i, j = crop_cell_index(gt[:, 0], gt[:, 1], hm, model.config.bev_resolution_m)
            best = scores[torch.arange(b), :, i.clamp(0, hm - 1), j.clamp(0, hm - 1)].argmax(-1)
            errors.append((model.yaws[best] - gt[:, 2]).double().numpy())
    yaws = model.yaws.double().numpy()
    return {"baseline_error": np.concatenate(errors), "rotation_step_rad": float(yaws[1] - yaws[0])}


def report(name: str, a: dict[str, Any]) -> str:
    """The table of one checkpoint."""
    if "baseline_error" in a:
        e = np.degrees(np.abs(a["baseline_error"]))
        step = math.degrees(a["rotation_step_rad"])
        near, within = 100 * np.mean(e <= step / 2 + 1e-9), 100 * np.mean(e <= step + 1e-9)
        return (
            f"## {name} (template-matching baseline, {len(e)} frames)\n\n"
            f"At the true position's cell, the argmax over its rotations ({step:.1f}° apart): "
            f"within ±{step / 2:.1f}° of the true yaw (the nearest rotation) in {near:.0f} % of frames, "
            f"within ±{step:.1f}° in {within:.0f} %, mean |error| {e.mean():.2f}°\n"
        )
    gt = a["gt"]
    poses, stats = readouts(
        a["candidates"], a["posterior"], a["pose_fine"], a["pose_coarse"], a["hist_yaw"], a["yaw_range_rad"]
    )
    lines = [
        f"## {name} ({len(gt)} frames)",
        "",
        "| read-out | lat MAE m | lon MAE m | ori MAE ° | ori R@1° % | yaw slope | yaw corr |",
        "|---|---|---|---|---|---|---|",
    ]
    prior = np.zeros_like(gt)
    for label, p in (("prior", prior), *poses.items()):
        e = p - gt
        dyaw = np.degrees(np.abs(np.arctan2(np.sin(e[:, 2]), np.cos(e[:, 2]))))
        s, c = correction_fit(p[:, 2], gt[:, 2]) if label != "prior" else (0.0, 0.0)
        lines.append(
            f"| {label} | {np.abs(e[:, 1]).mean():.3f} | {np.abs(e[:, 0]).mean():.3f} | {dyaw.mean():.3f} | "
            f"{100 * np.mean(dyaw < 1):.1f} | {s:.2f} | {c:.2f} |"
        )
    cost = a["cost"]
    hs, ws = cost.shape[2:]
    spread = np.ptp(cost[:, :, hs // 2, ws // 2], axis=-1)
    stats["D_fused spread over yaw at the centre (median)"] = float(np.median(spread))
    best = SWEEP_DEG[a["sweep"].argmin(-1)]
    rel = (a["sweep"] - a["sweep"][:, len(SWEEP_DEG) // 2 : len(SWEEP_DEG) // 2 + 1]).mean(0)
    dead = a.get("dead_rows", np.zeros(0, dtype=bool))
    if dead.size:
        stats["association rows with eq. 5's ReLU dead %"] = 100.0 * float(dead.mean())
    lines += [
        "",
        "; ".join(f"{k} {v:.3g}" for k, v in stats.items()),
        "",
        f"At the true position, D over the true yaw {SWEEP_DEG[0]:+.1f}…{SWEEP_DEG[-1]:+.1f}° "
        f"({SWEEP_DEG[1] - SWEEP_DEG[0]:.1f}° steps): argmin at the truth in {100 * np.mean(best == 0):.0f} % "
        f"of frames, within ±0.5° in {100 * np.mean(np.abs(best) <= 0.5 + 1e-9):.0f} % "
        f"(a featureless cost: {100 / len(SWEEP_DEG):.0f} % / {300 / len(SWEEP_DEG):.0f} %), "
        f"mean |argmin| {np.abs(best).mean():.2f}° (featureless {np.abs(SWEEP_DEG).mean():.2f}°); "
        "mean D − D(truth) per offset: " + " ".join(f"{v:+.4f}" for v in rel),
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoints", nargs="+", type=Path, help="U-ViLAR or template-matching checkpoints (.pt)")
    p.add_argument("--set", type=Path, required=True, help="a sample set with a test split")
    p.add_argument("--batch-size", type=int, default=4)
    args = p.parse_args()
    for ck in args.checkpoints:
        print(report(str(ck), run(ck, args.set, args.batch_size)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
