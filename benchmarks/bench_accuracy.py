"""Accuracy benchmark on a CPU: train on simulated drives of some cities, test on a city never seen.

For each setting — ``fine`` (±2 m / ±2°, 64 m crops) and ``reloc`` (OSM, ±30 m / ±30°,
128 m crops) — it simulates drives through the training cities (one merged training set)
and through the held-out city, trains U-ViLAR, the template-matching baseline and the
ablations of Tables a1–a3 (``configs/ablations/``) with the same budget (the demo-sized
configs ``configs/demo/*.yaml`` and ``--steps`` steps each), evaluates all on the held-out
city and prints the paper's metrics plus the Spearman correlation of the predicted σ with
the error. Everything is cached under ``--out`` (stores, sets, runs), so a rerun with a
larger ``--steps`` continues the runs.

    .venv/bin/python benchmarks/bench_accuracy.py                            # the measured budget (see README)
    .venv/bin/python benchmarks/bench_accuracy.py --settings fine --no-ablations --steps 10   # smoke

Results: ``OUT/results.md`` and ``OUT/results.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
OSM = {"monaco": "monaco-2016.osm.pbf", "andorra": "andorra-2019.osm.pbf", "liechtenstein": "liechtenstein-2022.osm.pbf",
       "berlin": "berlin-siegessaeule.osm.gz", "bayreuth": "north-bayreuth.osm.gz"}
SETTINGS: dict[str, dict[str, Any]] = {
    "fine": {"noise": "fine", "crop_size_m": 64.0, "uvilar": {"pose_range_m": 4.0, "pose_range_deg": 4.0},
             "baseline": {"yaw_range_deg": 4.0, "num_rotations": 9}},
    # reloc: 2 m / 4° histogram bins (17 bins over ±32 m would be 4 m wide, coarser than the refinement window)
    "reloc": {"noise": "reloc", "crop_size_m": 128.0,
              "uvilar": {"pose_range_m": 32.0, "pose_range_deg": 32.0, "pose_bins_xy": 33, "pose_bins_yaw": 17},
              "baseline": {"yaw_range_deg": 32.0, "num_rotations": 33}},
}
ABLATIONS = {  # table → config files (the full model is the last row of each table)
    "a1": ["a1_s2_no_association", "a1_s3_no_registration", "a1_s4_neither"],
    "a2": ["a2_s2_no_perceptual_uncertainty", "a2_s3_no_local_association"],
    "a3": ["a3_no_pose_prior"],
}
COLUMNS = [("lat R@1m", "lateral_recall@1m"), ("lon R@1m", "longitudinal_recall@1m"), ("ori R@1°", "orientation_recall@1deg"),
           ("pos R@1m", "position_recall@1m"), ("pos R@3m", "position_recall@3m"), ("pos R@5m", "position_recall@5m"),
           ("lat MAE", "lateral_m_mae"), ("lon MAE", "longitudinal_m_mae"), ("ori MAE", "orientation_deg_mae")]

CORR_AXES = ("position", "lateral", "longitudinal", "orientation")  # Spearman ρ(σ, |error|) per axis


def run(cmd: list[str]) -> None:
    print("  $", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


def uvilar(*args: str) -> None:
    run([str(ROOT / ".venv" / "bin" / "uvilar"), *args])


_BUILT: set[Path] = set()


def store_for(city: str, out: Path) -> Path:
    path = out / "stores" / f"{city}.zarr"
    if path not in _BUILT:  # a finished store is reused by the builder itself
        _BUILT.add(path)
        uvilar("maps", "build", str(DATA / "osm" / OSM[city]), "--out", str(path), "--workers", "2", "--quiet")
    return path


def simulate(city: str, setting: str, split: str, drives: int, frames: int, fps: float, seed: int, out: Path) -> Path:
    s = SETTINGS[setting]
    path = out / "sets" / f"{city}-{setting}-{split}"
    if not (path / "manifest.json").exists():
        uvilar("datasets", "simulate", "--store", str(store_for(city, out)), "--out", str(path), "--drives", str(drives),
               "--frames-per-drive", str(frames), "--fps", str(fps), "--noise", s["noise"], "--crop-size-m", str(s["crop_size_m"]),
               "--split-fractions", f"{split}=1", "--seed", str(seed), "--calib-root", str(DATA), "--workers", "2",
               "--quiet", "--overwrite")
    return path


def merge_sets(sets: list[Path], out: Path) -> Path:
    """One training set over several cities: each city keeps its own store key; image paths absolute."""
    from uvilar.datasets.frames import Camera, Frame
    from uvilar.datasets.samples import Sample, read_sample_set, write_sample_set

    if (out / "manifest.json").exists():
        return out
    samples, stores = [], {}
    first = None
    for path in sets:
        ss = read_sample_set(path)
        first = first or ss
        key = path.name
        stores[key] = ss.stores["default"]
        for s in ss.samples:
            f = s.frame
            cams = tuple(Camera(c.name, str(ss.image_path(c).resolve()), c.intrinsics, c.cam_to_vehicle, c.width_px,
                                c.height_px, c.timestamp_s) for c in f.cameras)
            frame = Frame(f"{key}/{f.frame_id}", f.source, cams, f.vehicle_to_world, f.timestamp_s,
                          f"{key}/{f.sequence}", key, f.meta)
            samples.append(Sample(frame, s.prior_pose, s.split, key))
    assert first is not None
    return write_sample_set(out, samples, stores=stores, noise=first.noise, crop_size_m=first.crop_size_m,
                            search_radius_m=first.search_radius_m, search_yaw_deg=first.search_yaw_deg,
                            source={"kind": "sim-merged", "sets": [str(p) for p in sets]}, overwrite=True)


def config_for(model: str, setting: str, out: Path) -> Path:
    """A run config at the benchmark's size: the demo config plus the setting's pose range (and an ablation's switches)."""
    base = "baseline" if model == "baseline" else "uvilar"
    model_cfg = dict(SETTINGS[setting][base])
    if model not in ("uvilar", "baseline"):
        ablation = yaml.safe_load((ROOT / "configs" / "ablations" / f"{model}.yaml").read_text())
        model_cfg.update(ablation["model"]["config"])
    name = "template-matching" if base == "baseline" else "uvilar"
    cfg = {"base": str(ROOT / "configs" / "demo" / f"{base}.yaml"), "model": {"name": name, "config": model_cfg}}
    path = out / "configs" / f"{model}-{setting}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(cfg))
    return path


def train_and_evaluate(model: str, setting: str, train_set: Path, test_set: Path, steps: int, out: Path) -> dict[str, Any]:
    from uvilar.demo import uncertainty_correlation
    from uvilar.engine.infer import read_predictions

    run_dir, pred = out / "runs" / f"{model}-{setting}", out / "eval" / f"{model}-{setting}"
    t0 = time.time()
    uvilar("train", "--data", str(train_set), "--config", str(config_for(model, setting, out)), "--out", str(run_dir),
           "--max-steps", str(steps), "--no-val", "-q")
    t1 = time.time()
    uvilar("evaluate", "--checkpoint", str(run_dir / "checkpoints" / "last.pt"), "--data", str(test_set), "--split",
           "test", "--out", str(pred), "--force", "-q")
    summary = json.loads((pred / "evaluation.json").read_text())["summary"]
    summary["uncertainty_correlation"] = uncertainty_correlation(read_predictions(pred)[1])
    summary["train_s"], summary["eval_s"] = t1 - t0, time.time() - t1
    return summary


def prior_summary(pred: Path) -> dict[str, Any]:
    """The metrics of the input prior itself: what a model that learnt nothing would score."""
    from uvilar.engine.infer import read_predictions
    from uvilar.metrics import pose_errors, summarize

    rows = read_predictions(pred)[1]
    summary = summarize(pose_errors([r["prior_pose"] for r in rows], [r["gt_pose_world"] for r in rows]))
    summary["uncertainty_correlation"] = {a: float("nan") for a in CORR_AXES}
    return summary


def table(rows: dict[str, dict[str, Any]]) -> str:
    head = ["model", *(c for c, _ in COLUMNS), *(f"ρ(σ,err) {a[:3]}" for a in CORR_AXES)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in rows.items():
        corr = s["uncertainty_correlation"]
        vals = [f"{s[k]:.1f}" if "recall" in k else f"{s[k]:.2f}" for _, k in COLUMNS]
        lines.append("| " + " | ".join([name, *vals, *(f"{corr.get(a, float('nan')):.2f}" for a in CORR_AXES)]) + " |")
    return "\n".join(lines)


def report(results: dict[str, dict[str, Any]], args: argparse.Namespace, cities: list[str], elapsed_s: float) -> str:
    """Write OUT/results.md and OUT/results.json (atomically) and return the Markdown."""
    lines = [f"# Accuracy benchmark (CPU): train {', '.join(cities)} → test {args.test_city}", "",
             f"Data: {args.drives} drives × {args.frames} frames ({args.fps:g} fps) per training city, "
             f"{args.test_drives} × {args.frames} held-out frames; models at the configs/demo/*.yaml sizes, batch 4; "
             f"the last invocation took {elapsed_s:.0f} s on this machine (training times per model below).", ""]
    for setting, rows in results.items():
        budget = {m: f"{r['steps']} steps, {r['train_s']:.0f} s" for m, r in rows.items() if "steps" in r}
        lines += [f"## {setting}", "", "Training: " + "; ".join(f"{m} {b}" for m, b in budget.items()), "",
                  table({k: v for k, v in rows.items() if k in ("uvilar", "baseline", "prior")}), ""]
        for tab, names in ABLATIONS.items():
            if all(n in rows for n in names):
                lines += [f"### Table {tab} ({setting})", "",
                          table({**{n: rows[n] for n in names}, "uvilar (full)": rows["uvilar"]}), ""]
    text = "\n".join(lines)
    files = [("results.md", text), ("results.json", json.dumps(results, indent=1))]
    if not args.report_only:
        files.append(("timing.json", json.dumps({"total_s": elapsed_s})))
    for name, body in files:
        tmp = args.out / f".{name}.tmp"
        tmp.write_text(body)
        tmp.replace(args.out / name)
    return text


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--train-cities", default="monaco,berlin,liechtenstein")
    p.add_argument("--test-city", default="bayreuth")
    p.add_argument("--settings", default="fine,reloc")
    p.add_argument("--drives", type=int, default=48, help="training drives per city")
    p.add_argument("--test-drives", type=int, default=12)
    p.add_argument("--frames", type=int, default=8, help="frames per drive")
    p.add_argument("--fps", type=float, default=1.0, help="frames per second along a drive")
    p.add_argument("--steps", type=int, default=400, help="training steps per model (batch 4), fine setting")
    p.add_argument("--reloc-steps", type=int, default=None, help="training steps in the reloc setting (default --steps)")
    p.add_argument("--no-ablations", action="store_true")
    p.add_argument("--ablation-settings", default="fine", help="settings in which the ablations run")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench_accuracy")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite the tables from OUT/results.json, recomputing the σ–error correlations "
                        "from the stored predictions (no training)")
    args = p.parse_args()
    cities = args.train_cities.split(",")
    if args.test_city in cities:
        p.error(f"the test city {args.test_city} must not be a training city")
    args.out.mkdir(parents=True, exist_ok=True)
    # results accumulate across invocations: a rerun replaces the (setting, model) rows it runs
    results: dict[str, dict[str, Any]] = (json.loads((args.out / "results.json").read_text())
                                          if (args.out / "results.json").exists() else {})
    t_start = time.time()
    if args.report_only:
        from uvilar.demo import uncertainty_correlation
        from uvilar.engine.infer import read_predictions

        results = json.loads((args.out / "results.json").read_text())
        for setting, rows in results.items():
            for m, r in rows.items():
                if m != "prior":
                    pred_rows = read_predictions(args.out / "eval" / f"{m}-{setting}")[1]
                    r["uncertainty_correlation"] = uncertainty_correlation(pred_rows)
                else:
                    r["uncertainty_correlation"] = {a: float("nan") for a in CORR_AXES}
        elapsed = json.loads((args.out / "timing.json").read_text())["total_s"] if (args.out / "timing.json").exists() \
            else float("nan")
        print(report(results, args, cities, elapsed))
        return 0
    # the main comparison in every setting first, then the ablations (an interrupted run keeps the former)
    jobs: list[tuple[str, str]] = [(s, m) for s in args.settings.split(",") for m in ("uvilar", "baseline")]
    if not args.no_ablations:
        jobs += [(s, a) for s in args.ablation_settings.split(",") if s in args.settings.split(",")
                 for group in ABLATIONS.values() for a in group]
    data: dict[str, tuple[Path, Path]] = {}
    for setting, m in jobs:
        if setting not in data:
            print(f"== setting {setting}", flush=True)
            train_sets = [simulate(c, setting, "train", args.drives, args.frames, args.fps, 100 + k, args.out)
                          for k, c in enumerate(cities)]
            data[setting] = (merge_sets(train_sets, args.out / "sets" / f"train-{setting}"),
                             simulate(args.test_city, setting, "test", args.test_drives, args.frames, args.fps, 999,
                                      args.out))
        steps = args.steps if setting == "fine" or args.reloc_steps is None else args.reloc_steps
        rows = results.setdefault(setting, {})
        rows[m] = train_and_evaluate(m, setting, *data[setting], steps, args.out)
        rows[m]["steps"] = steps
        if "prior" not in rows:
            rows["prior"] = prior_summary(args.out / "eval" / f"{m}-{setting}")
        report(results, args, cities, time.time() - t_start)  # partial tables survive an interruption
        print(f"   {m}: {json.dumps({k: round(v, 3) for k, v in rows[m].items() if isinstance(v, float)})}", flush=True)
    print(report(results, args, cities, time.time() - t_start))
    return 0


if __name__ == "__main__":
    sys.exit(main())
