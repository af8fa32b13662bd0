"""Tracking benchmark (CPU): what the model's σ is worth in a filter, on drives of an unseen city.

    .venv/bin/python benchmarks/bench_tracking.py [--out out/bench_track] [--drives 6] [--frames 30]

Checkpoints: by default the ``fine`` U-ViLAR and baseline runs of ``benchmarks/bench_accuracy.py``
(``out/bench_v2/runs/{uvilar,baseline}-fine``: trained on Monaco, Berlin and Liechtenstein); the
test drives are simulated in Bayreuth (never seen in training) with odometry, once per prior-noise
model (``fine``: uniform ±2 m / ±2°; ``drift``: Gauss–Markov bias, white noise and multipath
jumps), same drives. For each model and noise model, the same drives are tracked as

* ``per-frame (open)`` — today's evaluation: the crop around the recorded GNSS prior, no filter;
* ``per-frame (closed)`` — no filter, the crop around the last estimate moved by odometry;
* ``EKF σ`` — closed loop, the measurement covariance from the model's σ;
* ``EKF σ calibrated`` — the same with σ scaled per DoF by RMS(error / σ) of the open-loop
  predictions on the validation drives (the scale fixed, the per-frame variation the model's);
* ``EKF fixed`` — closed loop, a fixed covariance: the per-DoF RMS error of the model's own
  open-loop predictions on separate validation drives (a tuned constant, the usual practice);
* ``odometry only`` — dead reckoning from the first GNSS prior (the camera unused).

Results go to OUT/results.json and OUT/results.md (and the tracking runs under OUT/runs/), written
as they come; a rerun reuses finished runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from uvilar.io import write_text_atomic

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT / "benchmarks"))

NOISES = ("fine", "drift")
VARIANTS = {  # name → (mode, loop)
    "per-frame (open)": ("none", "open"),
    "per-frame (closed)": ("none", "closed"),
    "EKF σ": ("sigma", "closed"),
    "EKF σ calibrated": ("sigma-cal", "closed"),
    "EKF fixed": ("fixed", "closed"),
    "odometry only": ("odometry", "closed"),
}


def uvilar(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "uvilar.cli.main", *args], check=True, cwd=ROOT)


def simulate(store: Path, out: Path, noise: str, drives: int, frames: int, fps: float, seed: int) -> Path:
    if not (out / "manifest.json").exists():
        uvilar(
            "datasets",
            "simulate",
            "--store",
            str(store),
            "--out",
            str(out),
            "--drives",
            str(drives),
            "--frames-per-drive",
            str(frames),
            "--fps",
            str(fps),
            "--noise",
            noise,
            "--crop-size-m",
            "80",
            "--split-fractions",
            "test=1",
            "--seed",
            str(seed),
            "--calib-root",
            str(DATA),
            "--workers",
            "2",
            "--quiet",
            "--overwrite",
        )
    return out


def calibration(ckpt: Path, val_set: Path, out: Path) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """From the model's open-loop predictions on validation drives (crop frame; x, y m, yaw rad):
    the per-DoF RMS error (the fixed covariance) and RMS(error / σ) (the σ calibration)."""
    import numpy as np

    from uvilar.engine.infer import read_predictions
    from uvilar.geometry import wrap_angle

    if not (out / "meta.json").exists():
        uvilar(
            "infer",
            "--checkpoint",
            str(ckpt),
            "--data",
            str(val_set),
            "--split",
            "test",
            "--out",
            str(out),
            "--force",
            "-q",
        )
    rows = read_predictions(out)[1]
    e = np.array([np.asarray(r["pose_in_crop"]) - np.asarray(r["gt_pose_in_crop"]) for r in rows])
    e[:, 2] = wrap_angle(e[:, 2])
    sig = np.maximum(np.array([r["sigma"] for r in rows]), 1e-6)
    rms = np.sqrt((e**2).mean(0))
    scale = np.sqrt(((e / sig) ** 2).mean(0))
    return (float(rms[0]), float(rms[1]), float(rms[2])), (float(scale[0]), float(scale[1]), float(scale[2]))


def track(
    ckpt: Path,
    data: Path,
    out: Path,
    mode: str,
    loop: str,
    fixed: tuple[float, float, float],
    scale: tuple[float, float, float],
) -> dict[str, Any]:
    if not (out / "evaluation.json").exists():
        extra = ["--sigma-scale", ",".join(f"{v:.4f}" for v in scale)] if mode == "sigma-cal" else []
        uvilar(
            "track",
            "--checkpoint",
            str(ckpt),
            "--data",
            str(data),
            "--split",
            "test",
            "--out",
            str(out),
            "--mode",
            "sigma" if mode == "sigma-cal" else mode,
            "--loop",
            loop,
            "--fixed-sigma",
            f"{fixed[0]:.4f},{fixed[1]:.4f},{math.degrees(fixed[2]):.4f}",
            *extra,
            "--figures",
            "2",
            "--force",
            "-q",
        )
        uvilar("evaluate", str(out))
    return dict(json.loads((out / "evaluation.json").read_text())["summary"])


def table(results: dict[str, Any]) -> str:
    lines = []
    for noise in NOISES:
        lines += [
            f"\n## prior noise `{noise}`\n",
            "| model | run | lat MAE | lon MAE | ori MAE | lat R@1m | lon R@1m | ori R@1° | pos R@1m | lost | "
            "losses (recovered) | NEES mean | gated |",
            "|---" * 13 + "|",
        ]
        for model, runs in results.get(noise, {}).items():
            for name, s in runs.items():
                t = s.get("tracking", {})
                nees_txt = f"{t['nees_mean']:.1f}" if "nees_mean" in t else "—"
                gated_txt = f"{100 * t['gated_fraction']:.0f} %" if "gated_fraction" in t else "—"
                lines.append(
                    f"| {model} | {name} | {s['lateral_m_mae']:.2f} | {s['longitudinal_m_mae']:.2f} | "
                    f"{s['orientation_deg_mae']:.2f} | {s['lateral_recall@1m']:.1f} | "
                    f"{s['longitudinal_recall@1m']:.1f} | "
                    f"{s['orientation_recall@1deg']:.1f} | {s['position_recall@1m']:.1f} | "
                    f"{100 * t.get('lost_fraction', float('nan')):.1f} % | {t.get('losses', '—')} "
                    f"({t.get('recovered', '—')}) | {nees_txt} | {gated_txt} |"
                )
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_track")
    ap.add_argument(
        "--runs",
        type=Path,
        default=ROOT / "out" / "bench_v2" / "runs",
        help="bench_accuracy's run folder (uvilar-fine, baseline-fine)",
    )
    ap.add_argument("--stores", type=Path, default=ROOT / "out" / "bench_v2" / "stores")
    ap.add_argument("--city", default="bayreuth")
    ap.add_argument("--models", default="uvilar,baseline")
    ap.add_argument("--drives", type=int, default=6)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--fps", type=float, default=2.0)
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    t0 = time.time()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    store = args.stores / f"{args.city}.zarr"
    if not (store / "zarr.json").is_file():
        raise SystemExit(f"no store {store}; run benchmarks/bench_accuracy.py first (it builds the city stores)")
    sets = {
        n: simulate(store, out / "sets" / f"{args.city}-{n}", n, args.drives, args.frames, args.fps, 900)
        for n in NOISES
    }
    val = simulate(store, out / "sets" / f"{args.city}-fine-val", "fine", args.drives, args.frames, args.fps, 901)
    res_path = out / "results.json"
    results: dict[str, Any] = json.loads(res_path.read_text()) if res_path.exists() else {}
    for model in args.models.split(","):
        ckpt = args.runs / f"{model}-fine" / "checkpoints" / "last.pt"
        if not ckpt.is_file():
            raise SystemExit(f"no checkpoint {ckpt}; run benchmarks/bench_accuracy.py first")
        fixed, scale = calibration(ckpt, val, out / "runs" / f"{model}-val-openloop")
        results.setdefault("fixed_sigma", {})[model] = [fixed[0], fixed[1], math.degrees(fixed[2])]
        results.setdefault("sigma_scale", {})[model] = list(scale)
        for noise in NOISES:
            for name, (mode, loop) in VARIANTS.items():
                owner = args.models.split(",")[0] if mode == "odometry" else model  # dead reckoning: model-free
                slug = f"{owner}-{noise}-{mode}-{loop}"
                print(f"[{time.time() - t0:6.0f} s] {slug}", flush=True)
                s = track(ckpt, sets[noise], out / "runs" / slug, mode, loop, fixed, scale)
                results.setdefault(noise, {}).setdefault(model, {})[name] = s
                write_text_atomic(res_path, json.dumps(results, indent=1))
                head = (
                    f"# Tracking benchmark (CPU): {args.city}, {args.drives} drives × {args.frames} frames at "
                    f"{args.fps:g} fps\n\nFixed covariance (RMS open-loop error on validation drives, "
                    "x m / y m / yaw °): "
                    + ", ".join(f"{m}: {v[0]:.2f} / {v[1]:.2f} / {v[2]:.2f}" for m, v in results["fixed_sigma"].items())
                    + "; σ calibration (RMS error/σ, x / y / yaw): "
                    + ", ".join(
                        f"{m}: {v[0]:.2f} / {v[1]:.2f} / {v[2]:.2f}" for m, v in results.get("sigma_scale", {}).items()
                    )
                    + "\n"
                )
                (out / "results.md").write_text(head + table(results))
    print((out / "results.md").read_text())
    print(f"total {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
