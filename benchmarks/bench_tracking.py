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
* ``σ cal + GNSS, independent`` / ``+ inflate`` / ``+ intersect`` / ``+ echo`` / ``+ echo-intersect`` /
  ``+ split-intersect`` — calibrated σ, GNSS every frame (``drift``: with a bias state), lost and found on,
  and each way of fusing correlated measurements (:mod:`uvilar.tracking.run`); ``… + odometry states``:
  with the odometry's scale error and gyro bias as filter states.

``merge OUT [--base FILE] [--base-label S] [--new-label S] [--publish]`` merges the per-model result
files of OUT (onto a published results.json with ``--base``; ``--new-label`` marks the new runs).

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
    # long drives (the simulator's first six routes of the same seed, 32 s each): five of the six turn
    "bayreuth-drift-long": ("drift", 6, 64, "test", 900),
}
SETTINGS = {
    "fine": "bayreuth-fine",
    "drift": "bayreuth-drift",
    "reloc": "bayreuth-fine",
    "drift-long": "bayreuth-drift-long",
}
NEW = {"calibrated": True, "gnss": "every-frame", "relocalize": True}
VARIANTS: dict[str, dict[str, Any]] = {
    "per-frame (open)": {"mode": "none", "loop": "open", "gnss": "first-frame", "calibrated": True},
    "before: σ, GNSS first frame": {"gnss": "first-frame", "relocalize": False, "calibrated": False},
    "σ cal + GNSS, independent": {**NEW, "correlation": "independent"},
    "σ cal + GNSS, inflate": {**NEW, "correlation": "inflate"},
    "σ cal + GNSS, intersect": {**NEW, "correlation": "intersect"},
    "σ cal + GNSS, echo": {**NEW, "correlation": "echo"},
    "σ cal + GNSS, echo-intersect": {**NEW, "correlation": "echo-intersect"},
    "σ cal + GNSS, intersect + odometry states": {**NEW, "correlation": "intersect", "odometry_errors": True},
    "σ cal + GNSS, split-intersect": {**NEW, "correlation": "split-intersect"},
    "σ cal + GNSS, split-intersect + odometry states": {
        **NEW,
        "correlation": "split-intersect",
        "odometry_errors": True,
    },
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
    ("drift", "σ cal + GNSS, echo-intersect"),
    ("drift-long", "before: σ, GNSS first frame"),
    ("drift-long", "σ cal + GNSS, intersect"),
    ("drift-long", "σ cal + GNSS, echo-intersect"),
    ("drift-long", "σ cal + GNSS, echo"),
    ("drift-long", "σ cal + GNSS, intersect + odometry states"),
    ("fine", "σ cal + GNSS, intersect + odometry states"),
    ("drift", "σ cal + GNSS, intersect + odometry states"),
    ("drift-long", "σ cal + GNSS, split-intersect"),
    ("drift-long", "σ cal + GNSS, split-intersect + odometry states"),
    ("fine", "σ cal + GNSS, split-intersect"),
    ("drift", "σ cal + GNSS, split-intersect"),
    ("fine", "σ cal + GNSS, split-intersect + odometry states"),
    ("drift", "σ cal + GNSS, split-intersect + odometry states"),
]


def uvilar(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "uvilar.cli.main", *args], check=True, cwd=ROOT)


def short(name: str) -> str:
    """A filter's short name (``--variants``): per-frame, before, or what follows "σ cal + GNSS, "."""
    return name.split(",")[-1].strip() if name.startswith("σ cal") else name.split(" ")[0].rstrip(":")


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
        max_drives=args.long_drives if setting == "drift-long" else args.drives,
        max_frames=args.long_frames if setting == "drift-long" else args.frames,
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


TURN_DEG = 45.0  # a drive has turned once its heading is this far from its first frame's
SETTLE_S = 5.0  # "after the turn": from this long after it


def longitudinal_over_time(run: Path) -> dict[str, Any]:
    """Per drive of a run: time, longitudinal / lateral error (m, in the true vehicle frame), the
    filter's longitudinal σ, the true heading change since the start (deg), when it first turned
    (|heading change| > TURN_DEG) and the longitudinal MAE over the drive and from SETTLE_S after that turn."""
    import numpy as np

    from uvilar.engine.infer import read_predictions
    from uvilar.geometry import wrap_angle

    rows = read_predictions(run)[1]
    out: dict[str, Any] = {}
    for drive in sorted({r["drive"] for r in rows}):
        rs = sorted((r for r in rows if r["drive"] == drive and r.get("gt_pose_world")), key=lambda r: r["step"])
        gt = np.array([r["gt_pose_world"] for r in rs])
        est = np.array([r["pose_world"] for r in rs])
        t = np.array([r["timestamp_s"] for r in rs]) - rs[0]["timestamp_s"]
        c, sn = np.cos(gt[:, 2]), np.sin(gt[:, 2])
        d = est[:, :2] - gt[:, :2]
        lon, lat = c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]
        sig = []
        for r, y in zip(rs, gt[:, 2], strict=True):
            p = np.array(r["filter_cov"])[:2, :2]
            u = np.array([math.cos(y), math.sin(y)])
            sig.append(math.sqrt(max(float(u @ p @ u), 0.0)))
        heading = np.degrees(np.unwrap(gt[:, 2]) - gt[0, 2])
        turned = np.flatnonzero(np.abs(heading) > TURN_DEG)
        turn_s = float(t[turned[0]]) if turned.size else None
        after = t >= (turn_s + SETTLE_S) if turn_s is not None else np.zeros(len(t), dtype=bool)
        out[drive] = {
            "t_s": np.round(t, 2).tolist(),
            "lon_m": np.round(lon, 3).tolist(),
            "lat_m": np.round(lat, 3).tolist(),
            "lon_sigma_m": np.round(sig, 3).tolist(),
            "heading_deg": np.round(heading, 1).tolist(),
            "turn_s": turn_s,
            "lon_mae": float(np.abs(lon).mean()),
            "lon_mae_after_turn": float(np.abs(lon[after]).mean()) if after.any() else None,
            "lon_mae_first_8s": float(np.abs(lon[t < 8.0]).mean()),
            "yaw_mae_deg": float(np.degrees(np.abs(wrap_angle(est[:, 2] - gt[:, 2]))).mean()),
        }
    return out


def over_time_table(results: dict[str, Any]) -> str:
    """Per drive of the long set: longitudinal MAE over the drive, over its first 8 s (what a 16-frame
    drive sees) and from SETTLE_S after its first turn, for each filter."""
    ot = results.get("over_time", {})
    if not ot:
        return ""
    lines = [
        "\n## `drift-long`: longitudinal error per drive (m)\n",
        "| model | filter | drive | first turn (s) | lon MAE | first 8 s | from 5 s after the turn |",
        "|---|---|---|---|---|---|---|",
    ]
    for model, runs in ot.items():
        for name, drives in runs.items():
            for drive, d in drives.items():
                turn = "—" if d["turn_s"] is None else f"{d['turn_s']:.1f}"
                after = "—" if d["lon_mae_after_turn"] is None else f"{d['lon_mae_after_turn']:.2f}"
                first8 = d["lon_mae_first_8s"]
                lines.append(f"| {model} | {name} | {drive} | {turn} | {d['lon_mae']:.2f} | {first8:.2f} | {after} |")
            turning = [d for d in drives.values() if d["lon_mae_after_turn"] is not None]
            if turning:
                n = len(turning)
                whole = sum(d["lon_mae"] for d in turning) / n
                first = sum(d["lon_mae_first_8s"] for d in turning) / n
                after_mean = sum(d["lon_mae_after_turn"] for d in turning) / n
                lines.append(
                    f"| {model} | {name} | **mean of the {n} drives that turn** | | {whole:.2f} | {first:.2f} | "
                    f"{after_mean:.2f} |"
                )
    return "\n".join(lines) + "\n"


def plot_over_time(results: dict[str, Any], path: Path) -> None:
    """|longitudinal error| against time per drive (rows: models; columns: drives), one line per filter,
    the filter's longitudinal σ dotted, the first turn marked."""
    from uvilar.figures import new_figure, save_figure

    ot = results.get("over_time", {})
    if not ot:
        return
    models = list(ot)
    drives = sorted({d for runs in ot.values() for v in runs.values() for d in v})
    fig = new_figure(figsize=(2.6 * len(drives), 2.4 * len(models) + 0.6))
    for i, model in enumerate(models):
        for j, drive in enumerate(drives):
            ax = fig.add_subplot(len(models), len(drives), i * len(drives) + j + 1)
            for k, (name, runs) in enumerate(ot[model].items()):
                d = runs.get(drive)
                if d is None:
                    continue
                label = name.replace("σ cal + GNSS, ", "").replace("before: σ, GNSS first frame", "before")
                ax.plot(d["t_s"], [abs(v) for v in d["lon_m"]], color=f"C{k}", lw=1.2, label=label)
                ax.plot(d["t_s"], d["lon_sigma_m"], color=f"C{k}", lw=0.7, ls=":")
                if k == 0:
                    ax2 = ax.twinx()
                    ax2.plot(d["t_s"], d["heading_deg"], color="0.6", lw=0.8)
                    ax2.tick_params(labelsize=6, colors="0.5")
                    if d["turn_s"] is not None:
                        ax.axvline(d["turn_s"], color="0.5", lw=0.8, ls="--")
            ax.set_ylim(0, 4)
            ax.tick_params(labelsize=6)
            ax.set_title(f"{model.split('-')[0]} {drive}", fontsize=7)
            if j == 0:
                ax.set_ylabel("|lon error| m (dotted: σ)", fontsize=7)
            if i == len(models) - 1:
                ax.set_xlabel("t (s); grey: heading change (deg)", fontsize=6)
            if i == 0 and j == 0:
                ax.legend(fontsize=5, loc="upper right")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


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
    ap.add_argument(
        "--variants",
        help="only these filters, by short name: per-frame, before, independent, inflate, intersect, "
        "echo, echo-intersect, split-intersect, intersect + odometry states, split-intersect + odometry "
        "states (default: all of the plan)",
    )
    ap.add_argument("--long-drives", type=int, default=6, help="first N drives of the long set (drift-long)")
    ap.add_argument("--long-frames", type=int, default=64, help="first N frames of each long drive")
    ap.add_argument("--publish", action="store_true", help="copy results.md/json and nees.png to " + str(RESULTS))
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    t0 = time.time()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if not (args.store / "zarr.json").is_file():
        raise SystemExit(f"no store {args.store}; build north Bayreuth with `uvilar maps build` first")
    wanted = {SETTINGS[x] for x in args.settings.split(",")}
    sets = {name: simulate(args.store, out / "sets", name) for name in SETS if name in wanted}
    val = out / "sets" / "bayreuth-fine-val"
    res_path = out / f"results-{'-'.join(args.models.split(','))}.json"
    results: dict[str, Any] = json.loads(res_path.read_text()) if res_path.exists() else {}
    results["command"] = " ".join(sys.argv[1:])
    results["size"] = {"drives": args.drives, "frames": args.frames}
    results["size_long"] = {"drives": args.long_drives, "frames": args.long_frames}
    timings = results.setdefault("seconds", {})
    for model in args.models.split(","):
        cal = calibrate(
            model,
            val
            if (out / "cal" / f"{model}.calibration.json").is_file()
            else simulate(args.store, out / "sets", "bayreuth-fine-val"),
            out,
        )
        results.setdefault("calibration", {})[model] = json.loads(cal.read_text())
        for setting, name in PLAN:
            if setting in args.settings.split(",") and (
                args.variants is None or short(name) in args.variants.split(",")
            ):
                slug = f"{model}-{setting}-" + "".join(c if c.isalnum() else "_" for c in name)
                print(f"[{time.time() - t0:6.0f} s] {slug}", flush=True)
                t1 = time.time()
                run = track(model, sets[SETTINGS[setting]], out / "runs" / slug, VARIANTS[name], setting, cal, args)
                timings.setdefault(slug, round(time.time() - t1, 1))
                results.setdefault("runs", {}).setdefault(setting, {}).setdefault(model, {})[name] = summary_of(run)
                if name == "per-frame (open)" and setting == "fine":
                    results["calibration"][model]["held_out"] = held_out_coverage(run, cal)
                if setting == "drift-long":
                    results.setdefault("over_time", {}).setdefault(model, {})[name] = longitudinal_over_time(run)
                write_text_atomic(res_path, json.dumps(results, indent=1))
    print(table(results) + over_time_table(results))
    print(f"total {time.time() - t0:.0f} s")
    return 0


def merge(
    paths: list[Path],
    out: Path,
    base: Path | None = None,
    base_label: str = " (previous run)",
    new_label: str = "",
) -> dict[str, Any]:
    """Merge per-model result files (runs in parallel processes) into OUT/results.json, .md and nees.png.
    ``base``: a merged results.json to start from (a published one); a run of it that a new file
    replaces stays, renamed with ``base_label``, so an earlier figure is not lost; ``new_label``: appended
    to the name of every run from the new files (to mark them in a table that keeps the base's)."""
    merged: dict[str, Any] = {"runs": {}, "calibration": {}, "seconds": {}, "commands": []}
    if base is not None:  # (a labelled new run never replaces one of the base)
        merged = json.loads(base.read_text())
        merged.setdefault("commands", [])
        new = [json.loads(p.read_text()) for p in paths]
        for setting, models in merged.get("runs", {}).items():
            for model, runs in models.items():
                for name in list(runs):
                    if not new_label and any(name in r.get("runs", {}).get(setting, {}).get(model, {}) for r in new):
                        runs[name + base_label] = runs.pop(name)
    for p in paths:
        r = json.loads(p.read_text())
        merged["commands"].append(r.get("command"))
        merged["size"] = merged.get("size") or r.get("size")
        for model, c in r.get("calibration", {}).items():  # a base's held-out coverage stays
            merged["calibration"][model] = {**merged["calibration"].get(model, {}), **c}
        merged["seconds"].update(r.get("seconds", {}))
        for model, runs in r.get("over_time", {}).items():
            merged.setdefault("over_time", {}).setdefault(model, {}).update(
                {name + new_label: v for name, v in runs.items()}
            )
        merged["size_long"] = r.get("size_long") or merged.get("size_long")
        for setting, models in r.get("runs", {}).items():
            for model, runs in models.items():
                merged["runs"].setdefault(setting, {}).setdefault(model, {}).update(
                    {name + new_label: v for name, v in runs.items()}
                )
    write_text_atomic(out / "results.json", json.dumps(merged, indent=1))
    frames = sorted({s["num_frames"] for m in merged["runs"].values() for runs in m.values() for s in runs.values()})
    head = (
        "# Tracking benchmark (CPU): a covariance you can trust\n\n"
        "Released models `release:uvilar-demo` and `release:baseline-demo` (trained on Monaco, Berlin, "
        "Liechtenstein), drives simulated in north Bayreuth (never seen in training), 2 fps, with odometry. "
        f"Frames per run: {', '.join(map(str, frames))} (`fine`, `drift`, `reloc`: the first 4 drives × 16 "
        "frames of each test set; `drift-long`: 6 drives × 64 frames, 32 s each, the simulator's first six "
        "routes of seed 900 — five of them turn). "
        "Commands: "
        + "; ".join(f"`.venv/bin/python benchmarks/bench_tracking.py {c}`" for c in merged["commands"] if c)
        + ", then `.venv/bin/python benchmarks/bench_tracking.py merge OUT --publish`. "
        f"Wall time of the runs: {sum(merged['seconds'].values()) / 60:.0f} min on the shared 2-core CPU "
        "(load average 6–15 from other work: per-run seconds in results.json). "
        "NEES: the filter's pose error against its covariance, 3 for a consistent filter; the interval is "
        "χ²(3N)/N's 95 % (frames of a drive are correlated, so it is a yardstick); *frames in per-frame "
        "interval*: the fraction with NEES in [0.216, 9.35] (95 % if consistent). lost = position error > 5 m. "
        "Figures: `nees.png`, `lon-over-time.png` (`drift-long`: |longitudinal error| per drive against time).\n"
    )
    write_text_atomic(out / "results.md", head + table(merged) + over_time_table(merged))
    plot(merged, out / "nees.png")
    plot_over_time(merged, out / "lon-over-time.png")
    return merged


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "merge":
        target = Path(sys.argv[2])
        base = Path(sys.argv[sys.argv.index("--base") + 1]) if "--base" in sys.argv else None
        label = sys.argv[sys.argv.index("--base-label") + 1] if "--base-label" in sys.argv else " (previous run)"
        new_label = sys.argv[sys.argv.index("--new-label") + 1] if "--new-label" in sys.argv else ""
        merge(sorted(target.glob("results-*.json")), target, base, label, new_label)
        if "--publish" in sys.argv:
            RESULTS.mkdir(parents=True, exist_ok=True)
            for name in ("results.json", "results.md", "nees.png", "lon-over-time.png"):
                shutil.copy2(target / name, RESULTS / name)
        sys.exit(0)
    sys.exit(main())
