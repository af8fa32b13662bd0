"""Tracking benchmark (CPU, inference only): is the filter's covariance believable, on drives of an unseen city?

    .venv/bin/python benchmarks/bench_tracking.py [--out out/bench_track29] [--models uvilar,baseline]
        [--drives 4] [--frames 16] [--settings fine,drift,reloc]

Models: the released ``release:uvilar-demo`` and ``release:baseline-demo`` (trained on Monaco, Berlin and
Liechtenstein; no training here). Drives: simulated in north Bayreuth (never seen in training) with
odometry — a ``fine`` set (uniform ±2 m / ±2° GNSS, independent per frame), a ``drift`` set (Gauss–Markov
bias σ 2 m, τ 60 s, white 0.3 m, multipath jumps) and, for the σ calibration, a ``fine`` validation set
of other drives (seed 901). Settings: ``fine``, ``drift``, and ``reloc`` (the fine drives started at a
seeded ±30 m / ±30° offset from the truth with that region's covariance).

Each model is calibrated on the validation drives (``uvilar infer`` then ``uvilar calibrate --pred``);
the same first drives and frames of each test set are then tracked (closed loop) as

* ``per-frame (open)`` — the model alone, crops around the recorded GNSS prior (the held-out frames
  of the calibration table);
* ``before: σ, GNSS first frame`` — the filter as it was: raw σ, GNSS only at the first frame, no
  relocalization;
* ``σ cal + GNSS, independent`` / ``+ inflate`` / ``+ intersect`` / ``+ echo`` — calibrated σ, GNSS
  every frame (``drift``: with a bias state), lost and found on, and each way of fusing correlated
  measurements (:mod:`uvilar.tracking.run`).

Results: OUT/results.json and OUT/results.md, written as they come (a rerun reuses finished runs),
and the figure OUT/nees.png; ``--publish`` copies them to benchmarks/results/tracking/.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from uvilar.io import write_text_atomic

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "benchmarks" / "results" / "tracking"

SETS = {  # name → (noise, drives, frames per drive, split, seed)
    "bayreuth-fine-val": ("fine", 8, 16, "val", 901),
    "bayreuth-fine": ("fine", 12, 24, "test", 900),
    "bayreuth-drift": ("drift", 12, 24, "test", 900),
}
SETTINGS = {"fine": "bayreuth-fine", "drift": "bayreuth-drift", "reloc": "bayreuth-fine"}
NEW = {"calibrated": True, "gnss": "every-frame", "relocalize": True}
VARIANTS: dict[str, dict[str, Any]] = {
    "per-frame (open)": {"mode": "none", "loop": "open", "gnss": "first-frame", "calibrated": True},
    "before: σ, GNSS first frame": {"gnss": "first-frame", "relocalize": False, "calibrated": False},
    "σ cal + GNSS, independent": {**NEW, "correlation": "independent"},
    "σ cal + GNSS, inflate": {**NEW, "correlation": "inflate"},
    "σ cal + GNSS, intersect": {**NEW, "correlation": "intersect"},
    "σ cal + GNSS, echo": {**NEW, "correlation": "echo"},
}
PLAN = [  # (setting, variant) in the order they run: what a contended 2-core CPU allows first comes first
    ("fine", "per-frame (open)"),
    ("fine", "before: σ, GNSS first frame"),
    ("fine", "σ cal + GNSS, echo"),
    ("drift", "σ cal + GNSS, echo"),
    ("drift", "before: σ, GNSS first frame"),
    ("reloc", "σ cal + GNSS, echo"),
    ("fine", "σ cal + GNSS, intersect"),
    ("drift", "σ cal + GNSS, intersect"),
    ("reloc", "before: σ, GNSS first frame"),
    ("fine", "σ cal + GNSS, independent"),
    ("drift", "σ cal + GNSS, independent"),
    ("fine", "σ cal + GNSS, inflate"),
    ("drift", "σ cal + GNSS, inflate"),
]


def uvilar(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "uvilar.cli.main", *args], check=True, cwd=ROOT)


def simulate(store: Path, out: Path, name: str) -> Path:
    noise, drives, frames, split, seed = SETS[name]
    path = out / name
    if not (path / "manifest.json").exists():
        uvilar(
            "datasets", "simulate", "--store", str(store), "--out", str(path), "--drives", str(drives),
            "--frames-per-drive", str(frames), "--fps", "2", "--noise", noise, "--crop-size-m", "80",
            "--split-fractions", f"{split}=1", "--seed", str(seed), "--calib-root", str(DATA), "--workers", "2",
            "--quiet", "--overwrite",
        )  # fmt: skip
    return path


def calibrate(model: str, val: Path, out: Path) -> Path:
    """The model's σ calibration on the validation drives (open-loop predictions, then a fit)."""
    from uvilar.calibration import calibrate_predictions
    from uvilar.engine.infer import run_infer

    cal = out / "cal" / f"{model}.calibration.json"
    if not cal.is_file():
        pred = out / "runs" / f"{model}-val-openloop"
        if not (pred / "meta.json").is_file():
            run_infer(f"release:{model}", str(val), "val", pred, force=True, quiet=True, calibration="none")
        calibrate_predictions(pred, cal)
    return cal


def track(model: str, data: Path, out: Path, variant: dict[str, Any], setting: str, cal: Path, args: Any) -> Path:
    from uvilar.tracking.run import TrackConfig, run_tracking

    if (out / "tracking.json").is_file():
        return out
    v = dict(variant)
    calibrated = v.pop("calibrated")
    cfg = TrackConfig(**v, start="reloc" if setting == "reloc" else "gnss")
    run_tracking(
        f"release:{model}",
        data,
        "test",
        out,
        cfg,
        force=True,
        quiet=True,
        figures=2,
        calibration=str(cal) if calibrated else "none",
        max_drives=args.drives,
        max_frames=args.frames,
    )
    return out


def held_out_coverage(run: Path, cal_path: Path) -> dict[str, dict[str, float]]:
    """Coverage of the model's raw and calibrated σ on the open-loop test frames of ``run``."""
    import numpy as np

    from uvilar.calibration import coverage, read_calibration
    from uvilar.engine.infer import read_predictions
    from uvilar.geometry import relative, wrap_angle

    cal = read_calibration(cal_path)
    rows = read_predictions(run)[1]
    centre = [r["prior_pose"] for r in rows]
    z = np.array([relative(c, r["measurement_world"]) for c, r in zip(centre, rows, strict=True)])
    gt = np.array([relative(c, r["gt_pose_world"]) for c, r in zip(centre, rows, strict=True)])
    e = z - gt
    e[:, 2] = wrap_angle(e[:, 2])
    raw = np.array([r["measurement_sigma"] for r in rows])
    return {"before": coverage(e, raw), "after": coverage(e, cal.apply(raw)), "frames": {"n": float(len(rows))}}


def summary_of(run: Path) -> dict[str, Any]:
    t = json.loads((run / "tracking.json").read_text())
    o = t["overall"]
    keep = (
        "num_frames", "lateral_m_mae", "longitudinal_m_mae", "orientation_deg_mae", "lateral_recall@1m",
        "longitudinal_recall@1m", "orientation_recall@1deg", "position_recall@1m", "lost_fraction", "losses",
        "recovered", "drives_lost_for_good", "recovery_s_mean", "recovery_s_max", "nees_mean", "nees_in_95",
        "nees_bounds_95", "gated_fraction", "gnss_gated_fraction", "relocalizations",
    )  # fmt: skip
    out = {k: o[k] for k in keep if k in o}
    out["drives"] = {
        d: {"lost_fraction": s["lost_fraction"], "recovery_s": s["recovery_s"]} for d, s in t["drives"].items()
    }
    return out


def table(results: dict[str, Any]) -> str:
    lines = []
    for setting in SETTINGS:
        lines += [
            f"\n## `{setting}`\n",
            "| model | filter | lat MAE | lon MAE | ori MAE | lat R@1m | lon R@1m | ori R@1° | pos R@1m | NEES mean "
            "[95 % interval] | frames in per-frame interval | lost | lost for good | relocalized |",
            "|---" * 14 + "|",
        ]
        for model, runs in results.get("runs", {}).get(setting, {}).items():
            for name, s in runs.items():
                if "nees_mean" in s and name != "per-frame (open)":
                    lo, hi = s["nees_bounds_95"]
                    inside = "**in**" if lo <= s["nees_mean"] <= hi else "out"
                    nees_txt = f"{s['nees_mean']:.2f} [{lo:.2f}, {hi:.2f}] {inside}"
                    frac = f"{100 * s['nees_in_95']:.0f} %"
                else:
                    nees_txt, frac = "—", "—"
                lines.append(
                    f"| {model} | {name} | {s['lateral_m_mae']:.2f} | {s['longitudinal_m_mae']:.2f} | "
                    f"{s['orientation_deg_mae']:.2f} | {s['lateral_recall@1m']:.1f} | "
                    f"{s['longitudinal_recall@1m']:.1f} | "
                    f"{s['orientation_recall@1deg']:.1f} | {s['position_recall@1m']:.1f} | {nees_txt} | {frac} | "
                    f"{100 * s['lost_fraction']:.1f} % | {s.get('drives_lost_for_good', '—')} | "
                    f"{s.get('relocalizations', '—')} |"
                )
    cov = results.get("calibration", {})
    if cov:
        lines += [
            "\n## σ calibration (fitted on the validation drives; coverage on the held-out open-loop test frames)\n",
            "| model | DoF | scale | floor | ρ lag-1 | echo gain | within 1σ before → after | "
            "within 2σ before → after |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for model, c in cov.items():
            for j, dof in enumerate(("x", "y", "yaw")):
                h = c.get("held_out")
                if not h:
                    continue
                b, a = h["before"], h["after"]
                floor = math.degrees(c["floor"][j]) if dof == "yaw" else c["floor"][j]
                lines.append(
                    f"| {model} | {dof} | {c['scale'][j]:.2f} | {floor:.3f} | {c['autocorrelation'][j]:.2f} | "
                    f"{c['echo_gain'][j]:.2f} | {100 * b[f'{dof}@1σ']:.0f} % → {100 * a[f'{dof}@1σ']:.0f} % | "
                    f"{100 * b[f'{dof}@2σ']:.0f} % → {100 * a[f'{dof}@2σ']:.0f} % |"
                )
    return "\n".join(lines) + "\n"


def plot(results: dict[str, Any], path: Path) -> None:
    """NEES mean with its 95 % interval per setting, model and filter (log scale)."""
    from uvilar.figures import new_figure, save_figure

    settings = [s for s in SETTINGS if s in results.get("runs", {})]
    from matplotlib.ticker import FixedLocator, NullLocator

    fig = new_figure(figsize=(5.2 * max(1, len(settings)), 4.0))
    for k, setting in enumerate(settings):
        ax = fig.add_subplot(1, len(settings), k + 1)
        labels, y = [], 0
        for model, runs in results["runs"][setting].items():
            for name, s in runs.items():
                if "nees_mean" not in s or name == "per-frame (open)":
                    continue
                lo, hi = s["nees_bounds_95"]
                ax.plot([lo, hi], [y, y], color="0.7", lw=6, solid_capstyle="butt")
                ax.plot(s["nees_mean"], y, "o", color="C0" if model.startswith("uvilar") else "C1")
                labels.append(f"{model.split('-')[0]}: {name.replace('σ cal + GNSS, ', '')}")
                y += 1
        ax.axvline(3.0, color="k", lw=0.8, ls="--")
        ax.set_xscale("log")
        ticks = [0.3, 1, 3, 10, 30, 100]
        ax.xaxis.set_major_locator(FixedLocator(ticks))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.set_xlim(0.2, 150)
        ax.set_yticks(range(len(labels)), labels, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel("NEES mean (grey: 95 % interval; 3 = consistent)", fontsize=8)
        ax.set_title(f"`{setting}`", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_track29")
    ap.add_argument("--store", type=Path, default=ROOT / "out" / "bench_accuracy" / "stores" / "bayreuth.zarr")
    ap.add_argument("--models", default="uvilar-demo,baseline-demo", help="released model names")
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--drives", type=int, default=4, help="first N drives of each test set")
    ap.add_argument("--frames", type=int, default=16, help="first N frames of each drive")
    ap.add_argument("--publish", action="store_true", help="copy results.md/json and nees.png to " + str(RESULTS))
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    t0 = time.time()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if not (args.store / "zarr.json").is_file():
        raise SystemExit(f"no store {args.store}; build north Bayreuth with `uvilar maps build` first")
    sets = {name: simulate(args.store, out / "sets", name) for name in SETS}
    res_path = out / f"results-{'-'.join(args.models.split(','))}.json"
    results: dict[str, Any] = json.loads(res_path.read_text()) if res_path.exists() else {}
    results["command"] = " ".join(sys.argv[1:])
    results["size"] = {"drives": args.drives, "frames": args.frames}
    timings = results.setdefault("seconds", {})
    for model in args.models.split(","):
        cal = calibrate(model, sets["bayreuth-fine-val"], out)
        results.setdefault("calibration", {})[model] = json.loads(cal.read_text())
        for setting, name in PLAN:
            if setting in args.settings.split(","):
                slug = f"{model}-{setting}-" + "".join(c if c.isalnum() else "_" for c in name)
                print(f"[{time.time() - t0:6.0f} s] {slug}", flush=True)
                t1 = time.time()
                run = track(model, sets[SETTINGS[setting]], out / "runs" / slug, VARIANTS[name], setting, cal, args)
                timings.setdefault(slug, round(time.time() - t1, 1))
                results.setdefault("runs", {}).setdefault(setting, {}).setdefault(model, {})[name] = summary_of(run)
                if name == "per-frame (open)" and setting == "fine":
                    results["calibration"][model]["held_out"] = held_out_coverage(run, cal)
                write_text_atomic(res_path, json.dumps(results, indent=1))
    print(table(results))
    print(f"total {time.time() - t0:.0f} s")
    return 0


def merge(paths: list[Path], out: Path) -> dict[str, Any]:
    """Merge per-model result files (runs in parallel processes) into OUT/results.json, .md and nees.png."""
    merged: dict[str, Any] = {"runs": {}, "calibration": {}, "seconds": {}, "commands": []}
    for p in paths:
        r = json.loads(p.read_text())
        merged["commands"].append(r.get("command"))
        merged["size"] = r.get("size")
        merged["calibration"].update(r.get("calibration", {}))
        merged["seconds"].update(r.get("seconds", {}))
        for setting, models in r.get("runs", {}).items():
            merged["runs"].setdefault(setting, {}).update(models)
    write_text_atomic(out / "results.json", json.dumps(merged, indent=1))
    frames = sorted({s["num_frames"] for m in merged["runs"].values() for runs in m.values() for s in runs.values()})
    head = (
        "# Tracking benchmark (CPU): a covariance you can trust\n\n"
        "Released models `release:uvilar-demo` and `release:baseline-demo` (trained on Monaco, Berlin, "
        "Liechtenstein), drives simulated in north Bayreuth (never seen in training), 2 fps, with odometry. "
        f"Frames per run: {', '.join(map(str, frames))} (the first drives × 16 frames of each test set). "
        "Commands: "
        + "; ".join(f"`.venv/bin/python benchmarks/bench_tracking.py {c}`" for c in merged["commands"] if c)
        + ", then `.venv/bin/python benchmarks/bench_tracking.py merge OUT --publish`. "
        f"Wall time of the runs: {sum(merged['seconds'].values()) / 60:.0f} min on the shared 2-core CPU "
        "(load average 6–15 from other work: per-run seconds in results.json). "
        "NEES: the filter's pose error against its covariance, 3 for a consistent filter; the interval is "
        "χ²(3N)/N's 95 % (frames of a drive are correlated, so it is a yardstick); *frames in per-frame "
        "interval*: the fraction with NEES in [0.216, 9.35] (95 % if consistent). lost = position error > 5 m. "
        "Figure: `nees.png`.\n"
    )
    write_text_atomic(out / "results.md", head + table(merged))
    plot(merged, out / "nees.png")
    return merged


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "merge":
        target = Path(sys.argv[2])
        merge(sorted(target.glob("results-*.json")), target)
        if "--publish" in sys.argv:
            RESULTS.mkdir(parents=True, exist_ok=True)
            for name in ("results.json", "results.md", "nees.png"):
                shutil.copy2(target / name, RESULTS / name)
        sys.exit(0)
    sys.exit(main())
