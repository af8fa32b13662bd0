"""Accuracy benchmark on a CPU: train on simulated drives of some cities, test on a city never seen.

For each setting — ``fine`` (±2 m / ±2°, 80 m crops) and ``reloc`` (OSM, ±30 m / ±30°,
128 m crops) — it simulates drives through the training cities (one merged training set)
and through the held-out city, trains U-ViLAR, the template-matching baseline and the
ablations of Tables a1–a3 (``configs/ablations/``) with the same budget (the demo-sized
configs ``configs/demo/*.yaml`` and ``--steps`` steps each), evaluates all on the held-out
city and prints the paper's metrics plus the Spearman correlation of the predicted σ with
the error. Everything is cached under ``--out`` (stores, sets, runs), so a rerun with a
larger ``--steps`` continues the runs.

Image-blind controls: every trained model is also evaluated with ``--images zero`` (every camera
image the mean grey) and ``--images shuffle`` (each frame gets another test frame's images, a
seeded derangement); the *gain* of the real images is ``1 − MAE_real / MAE_blind`` for lateral
and orientation MAE, against the better (lower-MAE) of the two controls — the conservative one.
A model whose gain is ≈ 0 localizes from the map and the prior alone. The tables also give the
least-squares slope and Pearson correlation of the predicted correction (prediction − prior)
against the true one (truth − prior), for the yaw and for the lateral offset (on the true
heading's left axis): slope 1 / corr 1 = the full correction, slope 0 = the prior returned.

Learning curves: each model trains in chunks of ``--eval-every`` steps (``uvilar train
--stop-at-step``, which keeps the LR schedule of the full ``--steps`` run, so the final weights are
those of one uninterrupted run) and is evaluated on the held-out city after each chunk (real
images; zero images too for U-ViLAR and the baseline): ``OUT/curves-<setting>.png``.

    .venv/bin/python benchmarks/bench_accuracy.py                            # the measured budget (see README)
    .venv/bin/python benchmarks/bench_accuracy.py --settings fine --no-ablations --steps 10   # smoke
    .venv/bin/python benchmarks/bench_accuracy.py --models baseline --no-ablations            # one model

Results: ``OUT/results.md``, ``OUT/results.json`` and ``OUT/curves-<setting>.png``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import yaml

from uvilar.io import write_text_atomic

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
OSM = {"monaco": "monaco-2016.osm.pbf", "andorra": "andorra-2019.osm.pbf", "liechtenstein": "liechtenstein-2022.osm.pbf",
       "berlin": "berlin-siegessaeule.osm.gz", "bayreuth": "north-bayreuth.osm.gz"}
SETTINGS: dict[str, dict[str, Any]] = {
    # fine: 80 m crops — the visual BEV reaches 32 m ahead (36 m at its corners) plus the search radius
    "fine": {"noise": "fine", "crop_size_m": 80.0, "uvilar": {"pose_range_m": 4.0, "pose_range_deg": 4.0},
             "baseline": {"yaw_range_deg": 4.0, "num_rotations": 9}},
    # reloc: 2 m / 4° histogram bins (17 bins over ±32 m would be 4 m wide, coarser than the refinement window)
    "reloc": {"noise": "reloc", "crop_size_m": 128.0,
              "uvilar": {"pose_range_m": 32.0, "pose_range_deg": 32.0, "pose_bins_xy": 33, "pose_bins_yaw": 17},
              # the baseline on U-ViLAR's coarse reloc grid: 2 m cells (U-ViLAR associates and votes on 2 m
              # cells in reloc); at 1 m its training step took 12.4 s against U-ViLAR's 2.4 s, at 2 m 0.56× U-ViLAR's
              "baseline": {"yaw_range_deg": 32.0, "num_rotations": 33, "bev_resolution_m": 2.0}},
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
MAIN_MODELS = ("uvilar", "baseline")
BLIND = ("zero", "shuffle")  # the image-blind controls (`uvilar evaluate --images ...`)
GAINS = [("lat", "lateral_m_mae"), ("ori", "orientation_deg_mae")]
FIT_COLUMNS = [("lat slope", "lat_slope"), ("lat corr", "lat_corr"), ("yaw slope", "yaw_slope"), ("yaw corr", "yaw_corr")]
CURVE_METRICS = [("lat MAE (m)", "lateral_m_mae"), ("lon MAE (m)", "longitudinal_m_mae"), ("ori MAE (°)", "orientation_deg_mae"),
                 ("lat R@1m (%)", "lateral_recall@1m"), ("lon R@1m (%)", "longitudinal_recall@1m"),
                 ("ori R@1° (%)", "orientation_recall@1deg"), ("pos R@1m (%)", "position_recall@1m")]
NAN = float("nan")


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
            samples.append(Sample(frame, s.prior_pose, s.split, key, s.odometry))
    assert first is not None
    return write_sample_set(out, samples, stores=stores, noise=first.noise, crop_size_m=first.crop_size_m,
                            search_radius_m=first.search_radius_m, search_yaw_deg=first.search_yaw_deg,
                            source={"kind": "sim-merged", "sets": [str(p) for p in sets]}, overwrite=True,
                            odometry=first.manifest.get("odometry"))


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


def correction_fit(rows: list[dict[str, Any]]) -> dict[str, float]:
    """How much of the prior's error a model corrects: least-squares slope and Pearson correlation of
    the predicted correction against the true one, for the yaw (pred − prior vs gt − prior, wrapped)
    and for the lateral offset (both projected on the left axis of the true heading). NaN where the
    true or the predicted corrections do not vary (the prior itself: slope 0, corr NaN)."""
    import numpy as np

    from uvilar.geometry import wrap_angle

    pred = np.array([r["pose_world"] for r in rows], np.float64).reshape(-1, 3)
    prior = np.array([r["prior_pose"] for r in rows], np.float64).reshape(-1, 3)
    gt = np.array([r["gt_pose_world"] for r in rows], np.float64).reshape(-1, 3)
    left = np.stack([-np.sin(gt[:, 2]), np.cos(gt[:, 2])], axis=1)
    out: dict[str, float] = {}
    for name, true, est in (
            ("yaw", wrap_angle(gt[:, 2] - prior[:, 2]), wrap_angle(pred[:, 2] - prior[:, 2])),
            ("lat", np.sum((gt[:, :2] - prior[:, :2]) * left, axis=1), np.sum((pred[:, :2] - prior[:, :2]) * left, axis=1))):
        t, e = true - true.mean(), est - est.mean()
        var_t, var_e = float(t @ t), float(e @ e)
        out[f"{name}_slope"] = float(t @ e) / var_t if var_t > 0 else NAN
        out[f"{name}_corr"] = float(t @ e) / math.sqrt(var_t * var_e) if var_t > 0 and var_e > 0 else NAN
    return out


def stage_slopes_hook(model: str, rows: list[dict[str, Any]]) -> dict[str, float] | None:
    """HOOK — the yaw diagnostic: ``uvilar.model.diagnostics.stage_slopes(rows)`` (prediction rows of
    ``read_predictions(pred_dir)[1]``) → {stage: slope}, for uvilar-family models, when that module
    exists and has it; None otherwise (and, with a warning, when it fails: a run is never lost to it)."""
    if model == "baseline":
        return None
    try:
        diagnostics = importlib.import_module("uvilar.model.diagnostics")
    except ModuleNotFoundError:
        return None
    except Exception as e:  # the module is there but does not import (mid-edit)
        print(f"   stage_slopes: uvilar.model.diagnostics does not import ({type(e).__name__}: {e}); skipped", flush=True)
        return None
    fn = getattr(diagnostics, "stage_slopes", None)
    if not callable(fn):
        return None
    try:
        slopes = {str(k): float(v) for k, v in fn(rows).items()}
    except Exception as e:
        print(f"   stage_slopes({model}) failed ({type(e).__name__}: {e}); skipped", flush=True)
        return None
    print(f"   stage_slopes {model}: {json.dumps({k: round(v, 4) for k, v in slopes.items()})}", flush=True)
    return slopes


def diagnose(model: str, pred: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """Add to an evaluation summary what is computed from its prediction rows (σ–error correlation,
    correction slopes, the stage-slope hook)."""
    from uvilar.engine.infer import read_predictions
    from uvilar.metrics import uncertainty_calibration, uncertainty_correlation

    rows = read_predictions(pred)[1]
    summary["uncertainty_correlation"] = uncertainty_correlation(rows)
    summary["calibration"] = uncertainty_calibration(rows)
    summary["correction_fit"] = correction_fit(rows)
    slopes = stage_slopes_hook(model, rows)
    if slopes is not None:
        summary["stage_slopes"] = slopes
    else:
        summary.pop("stage_slopes", None)
    return summary


def evaluate(model: str, ckpt: Path, test_set: Path, pred: Path, images: str = "real") -> dict[str, Any]:
    """`uvilar evaluate` of a checkpoint on the held-out split with the ``--images`` mode → summary."""
    uvilar("evaluate", "--checkpoint", str(ckpt), "--data", str(test_set), "--split", "test", "--out", str(pred),
           "--images", images, "--images-seed", "0", "--force", "-q")
    ev = json.loads((pred / "evaluation.json").read_text())
    if ev.get("images", "real") != images:
        raise RuntimeError(f"{pred} was evaluated with images={ev.get('images')!r}, not {images!r}")
    summary = ev["summary"]
    summary["step"] = ev["meta"].get("step")
    return diagnose(model, pred, summary)


def _write_json(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=1))


def _point(step: int, summary: dict[str, Any]) -> dict[str, Any]:
    """One learning-curve point: the step, the scalar metrics and the correction fit."""
    return {"step": step, **{k: v for k, v in summary.items() if isinstance(v, float)}, **summary.get("correction_fit", {})}


def train_and_evaluate(model: str, setting: str, train_set: Path, test_set: Path, steps: int, eval_every: int,
                       out: Path, previous: dict[str, Any] | None = None, stop_at: int | None = None,
                       blind: tuple[str, ...] = BLIND) -> dict[str, Any]:
    """Train in chunks of ``eval_every`` steps up to ``steps`` (evaluating after each chunk: the learning
    curve), then evaluate with real images and the two blind controls. The curve and the cumulative
    training time live in RUN/curve.json with the run, so a rerun with a larger ``steps`` extends both.
    ``stop_at``: train only that far, on the LR schedule of a ``steps`` run (the ablations at
    ``--ablation-steps``, compared with the full model's curve point at the same step)."""
    from uvilar.engine.checkpoint import load_checkpoint

    run_dir, pred = out / "runs" / f"{model}-{setting}", out / "eval" / f"{model}-{setting}"
    last = run_dir / "checkpoints" / "last.pt"
    config = config_for(model, setting, out)
    curve_path = run_dir / "curve.json"
    state: dict[str, Any] = (json.loads(curve_path.read_text()) if curve_path.exists() else
                             {"real": [], "zero": [], "train_s": (previous or {}).get("train_s", 0.0) if last.exists() else 0.0})
    step = int(load_checkpoint(last)["step"]) if last.exists() else 0
    end = steps if stop_at is None else min(stop_at, steps)
    stops = [k for k in range(eval_every, end, eval_every)] if eval_every > 0 else []
    stops = [k for k in (*stops, end) if k > step] or [end]
    with_zero = model in MAIN_MODELS  # the dashed zero-image curves (cheap) of the main models
    t_train = t_curve = 0.0

    def add(kind: str, at: int, summary: dict[str, Any]) -> None:
        state[kind] = sorted([p for p in state[kind] if p["step"] != at] + [_point(at, summary)], key=lambda p: p["step"])

    for stop in stops:
        t0 = time.time()
        uvilar("train", "--data", str(train_set), "--config", str(config), "--out", str(run_dir),
               "--max-steps", str(steps), "--stop-at-step", str(stop), "--no-val", "-q")
        t_train += time.time() - t0
        state["train_s"] += time.time() - t0
        if stop < end:  # an intermediate point; the last one is the final evaluation below
            t0 = time.time()
            at = out / "eval" / "curve" / f"{model}-{setting}" / f"step{stop:06d}"
            add("real", stop, evaluate(model, last, test_set, at))
            if with_zero:
                add("zero", stop, evaluate(model, last, test_set, at.with_name(at.name + "-zero"), "zero"))
            t_curve += time.time() - t0
        _write_json(curve_path, state)
    t1 = time.time()
    summary = evaluate(model, last, test_set, pred)
    t2 = time.time()
    summary["blind"] = {mode: evaluate(model, last, test_set, pred.with_name(f"{pred.name}-{mode}"), mode)
                        for mode in blind}
    final = int(summary["step"] or end)
    add("real", final, summary)
    if "zero" in summary["blind"]:
        add("zero", final, summary["blind"]["zero"])
    _write_json(curve_path, state)
    summary["curve"] = state["real"]
    summary["curve_zero"] = state["zero"] if with_zero else []
    summary["steps"] = final
    summary["train_s"], summary["train_s_this_run"] = state["train_s"], t_train
    summary["eval_s"], summary["blind_eval_s"], summary["curve_eval_s"] = t2 - t1, time.time() - t2, t_curve
    return summary


def prior_summary(pred: Path) -> dict[str, Any]:
    """The metrics of the input prior itself: what a model that learnt nothing would score."""
    from uvilar.engine.infer import read_predictions
    from uvilar.metrics import pose_errors, summarize

    rows = read_predictions(pred)[1]
    summary = summarize(pose_errors([r["prior_pose"] for r in rows], [r["gt_pose_world"] for r in rows]))
    summary["uncertainty_correlation"] = {a: NAN for a in CORR_AXES}
    summary["correction_fit"] = correction_fit([{**r, "pose_world": r["prior_pose"]} for r in rows])
    return summary


def gain(s: dict[str, Any], key: str, mode: str | None = None) -> float:
    """1 − MAE_real / MAE_blind for a metric; ``mode`` None = against the lower-MAE blind control."""
    blind = s.get("blind") or {}
    modes = [mode] if mode is not None else list(BLIND)
    values = [blind[m][key] for m in modes if m in blind and math.isfinite(blind[m].get(key, NAN))]
    ref = min(values) if values else NAN
    return 1.0 - s[key] / ref if math.isfinite(ref) and ref > 0 else NAN


def _pct(v: float) -> str:
    return f"{100 * v:+.1f} %" if math.isfinite(v) else "—"


def _num(v: float, digits: int = 2) -> str:
    return f"{v:.{digits}f}" if isinstance(v, (int, float)) and math.isfinite(v) else "—"


def table(rows: dict[str, dict[str, Any]]) -> str:
    head = ["model", *(c for c, _ in COLUMNS), *(f"ρ(σ,err) {a[:3]}" for a in CORR_AXES), *(c for c, _ in FIT_COLUMNS),
            *(f"{g} gain" for g, _ in GAINS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in rows.items():
        corr, fit = s["uncertainty_correlation"], s.get("correction_fit", {})
        vals = [f"{s[k]:.1f}" if "recall" in k else f"{s[k]:.2f}" for _, k in COLUMNS]
        lines.append("| " + " | ".join([name, *vals, *(_num(corr.get(a, NAN)) for a in CORR_AXES),
                                        *(_num(fit.get(k, NAN)) for _, k in FIT_COLUMNS),
                                        *(_pct(gain(s, k)) if "blind" in s else "—" for _, k in GAINS)]) + " |")
    return "\n".join(lines)


def camera_table(rows: dict[str, dict[str, Any]]) -> str:
    """What the camera adds: real vs blind MAE, the gain against each control and the conservative one."""
    head = ["model", "lat MAE real / zero / shuffle (m)", "ori MAE real / zero / shuffle (°)",
            "lat gain vs zero / shuffle", "ori gain vs zero / shuffle", "lat gain", "ori gain"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in rows.items():
        blind = s.get("blind") or {}
        mae = [" / ".join([_num(s[k]), *(_num(blind[m][k]) if m in blind else "—" for m in BLIND)]) for _, k in GAINS]
        vs = [" / ".join(_pct(gain(s, k, m)) for m in BLIND) if blind else "—" for _, k in GAINS]
        lines.append("| " + " | ".join([name, *mae, *vs, *(_pct(gain(s, k)) if blind else "—" for _, k in GAINS)]) + " |")
    return "\n".join(lines)


def plot_curves(rows: dict[str, dict[str, Any]], setting: str, path: Path) -> bool:
    """Learning curves of one setting → PNG: a subplot per metric, a line per model, dashed the
    zero-image control (U-ViLAR, baseline), dotted grey the prior. False when no model has a curve."""
    from matplotlib import colormaps
    from matplotlib.ticker import MaxNLocator

    from uvilar.figures import new_figure, save_figure

    models = [m for m, r in rows.items() if m != "prior" and r.get("curve")]
    if not models:
        return False
    fig = new_figure(figsize=(17, 7.5))
    axes = fig.subplots(2, 4)
    colours = colormaps["tab10"]
    for ax, (label, key) in zip(axes.flat, CURVE_METRICS, strict=False):
        for k, m in enumerate(models):
            c = colours(k % 10)
            for kind, style, suffix in (("curve", "o-", ""), ("curve_zero", "s--", " (zero images)")):
                pts = [p for p in rows[m].get(kind) or [] if key in p]
                if pts:
                    ax.plot([p["step"] for p in pts], [p[key] for p in pts], style, color=c, ms=3,
                            lw=1.5 if kind == "curve" else 1.0, label=m + suffix)
        if "prior" in rows and key in rows["prior"]:
            ax.axhline(rows["prior"][key], color="grey", ls=":", lw=1.5, label="prior")
        ax.set(title=label, xlabel="training step")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    axes.flat[-1].axis("off")
    axes.flat[-1].legend(handles, labels, loc="center", fontsize=9)
    fig.suptitle(f"Learning curves on the held-out city ({setting})")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    return True


def full_at_step(out: Path, setting: str, step: int) -> dict[str, Any] | None:
    """The full U-ViLAR at an intermediate step of its run: its learning-curve evaluation (real and
    zero images) — the row the ablations trained to ``--ablation-steps`` on the same schedule compare with."""
    at = out / "eval" / "curve" / f"uvilar-{setting}" / f"step{step:06d}"
    if not (at / "evaluation.json").exists():
        return None
    summary = diagnose("uvilar", at, json.loads((at / "evaluation.json").read_text())["summary"])
    zero = at.with_name(at.name + "-zero")
    if (zero / "evaluation.json").exists():
        summary["blind"] = {"zero": diagnose("uvilar", zero, json.loads((zero / "evaluation.json").read_text())["summary"])}
    summary["steps"] = step
    return summary


def report(results: dict[str, dict[str, Any]], args: argparse.Namespace, cities: list[str], elapsed_s: float) -> str:
    """Write OUT/results.md and OUT/results.json (atomically) and return the Markdown."""
    lines = [f"# Accuracy benchmark (CPU): train {', '.join(cities)} → test {args.test_city}", "",
             f"Data: {args.drives} drives × {args.frames} frames ({args.fps:g} fps) per training city, "
             f"{args.test_drives} × {args.frames} held-out frames; models at the configs/demo/*.yaml sizes, batch 4; "
             f"the last invocation took {elapsed_s:.0f} s on this machine (training times per model below).", ""]
    lines += ["Columns: the paper's recalls (%) and MAE (m, °); ρ(σ,err) = Spearman correlation of each σ with its "
              "|error|; lat / yaw slope and corr = least-squares slope and Pearson correlation of the predicted "
              "correction (prediction − prior) against the true one (truth − prior; lateral on the true heading's "
              "left axis): 1 = the whole correction, 0 = the prior returned; lat / ori gain = 1 − MAE_real / "
              "MAE_blind, against the better (lower-MAE) of the two image-blind controls (`--images zero`: every "
              "image the mean grey; `--images shuffle`: each frame another test frame's images): ≈ 0 = the model "
              "localizes from the map and the prior alone.", ""]
    for setting, rows in results.items():
        budget = {m: f"{r['steps']} steps, {r['train_s']:.0f} s" for m, r in rows.items() if "steps" in r}
        main_rows = {k: rows[k] for k in (*MAIN_MODELS, "prior") if k in rows}
        lines += [f"## {setting}", "", "Training: " + "; ".join(f"{m} {b}" for m, b in budget.items()), "",
                  table(main_rows), ""]
        for tab, names in ABLATIONS.items():
            if all(n in rows for n in names) and "uvilar" in rows:
                at = {int(rows[n]["steps"]) for n in names}
                full = (rows["uvilar"] if at == {int(rows["uvilar"]["steps"])} else
                        full_at_step(args.out, setting, at.pop()) if len(at) == 1 else None)
                if full is None:
                    continue
                lines += [f"### Table {tab} ({setting}, {full['steps']} steps each)", "",
                          table({**{n: rows[n] for n in names}, "uvilar (full)": full}), ""]
        trained = {m: r for m, r in rows.items() if m != "prior"}
        lines += [f"### What the camera adds ({setting})", "",
                  camera_table({**{m: trained[m] for m in MAIN_MODELS if m in trained},
                                **{m: r for m, r in trained.items() if m not in MAIN_MODELS},
                                **({"prior": rows["prior"]} if "prior" in rows else {})}), ""]
        cal = {m: r["calibration"] for m, r in trained.items() if r.get("calibration")}
        if cal:
            dofs = ("lateral", "longitudinal", "orientation")
            lines += [f"### σ calibration ({setting})", "",
                      "Fraction of held-out frames whose |error| is within 1σ / 2σ of the predicted σ "
                      "(a calibrated Gaussian: 68 % / 95 %).", "",
                      "| model | " + " | ".join(f"{d[:3]} 1σ / 2σ" for d in dofs) + " |", "|---|---|---|---|",
                      *(f"| {m} | " + " | ".join(f"{100 * c[f'{d}@1σ']:.0f} / {100 * c[f'{d}@2σ']:.0f} %" for d in dofs)
                        + " |" for m, c in cal.items()), ""]
        slopes = {m: r["stage_slopes"] for m, r in trained.items() if r.get("stage_slopes")}
        if slopes:
            from uvilar.model.diagnostics import format_stage_slopes

            lines += [f"### Stage slopes ({setting}; `uvilar.model.diagnostics.stage_slopes`)", "",
                      "Correction slope (Pearson correlation) of the pose after each stage against the truth, in the "
                      "prior's crop frame: 1 = the stage follows the truth, 0 = it returns the prior.", ""]
            for m, sl in slopes.items():
                lines += [f"**{m}**", "", format_stage_slopes(sl), ""]
        if plot_curves(rows, setting, args.out / f"curves-{setting}.png"):
            lines += [f"### Learning curves ({setting})", "",
                      "Held-out metrics after every chunk of training (dashed: zero images; dotted: the prior).", "",
                      f"![learning curves, {setting}](curves-{setting}.png)", ""]
    text = "\n".join(lines)
    files = [("results.md", text), ("results.json", json.dumps(results, indent=1))]
    if not args.report_only:
        files.append(("timing.json", json.dumps({"total_s": elapsed_s})))
    for name, body in files:
        write_text_atomic(args.out / name, body)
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
    p.add_argument("--eval-every", type=int, default=100,
                   help="learning curves: evaluate on the held-out city every N training steps (0: only at the end)")
    p.add_argument("--models", default=",".join(MAIN_MODELS),
                   help="main models to train and evaluate (comma-separated: uvilar, baseline); "
                        "the ablations follow --no-ablations")
    p.add_argument("--no-ablations", action="store_true")
    p.add_argument("--ablation-settings", default="fine", help="settings in which the ablations run")
    p.add_argument("--ablation-steps", type=int, default=None,
                   help="train the ablations only this far, on the LR schedule of a --steps run, and compare them "
                        "with the full model's learning-curve point at that step (a multiple of --eval-every)")
    p.add_argument("--ablation-eval-every", type=int, default=0, help="learning-curve chunk of the ablations (0: none)")
    p.add_argument("--ablation-blind", default="zero,shuffle",
                   help="image-blind controls evaluated for the ablations (comma list of zero, shuffle; '' for none)")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench_accuracy")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite the tables and curves from OUT/results.json, recomputing the σ–error correlations, "
                        "correction slopes and stage slopes from the stored predictions (no training)")
    args = p.parse_args()
    cities = args.train_cities.split(",")
    if args.test_city in cities:
        p.error(f"the test city {args.test_city} must not be a training city")
    models = [m for m in args.models.split(",") if m]
    if not set(models) <= set(MAIN_MODELS):
        p.error(f"--models {args.models}: choose from {', '.join(MAIN_MODELS)}")
    if args.eval_every < 0:
        p.error("--eval-every must be ≥ 0")
    args.out.mkdir(parents=True, exist_ok=True)
    # results accumulate across invocations: a rerun replaces the (setting, model) rows it runs
    results: dict[str, dict[str, Any]] = (json.loads((args.out / "results.json").read_text())
                                          if (args.out / "results.json").exists() else {})
    t_start = time.time()
    if args.report_only:
        results = json.loads((args.out / "results.json").read_text())
        for setting, rows in results.items():
            for m, r in rows.items():
                pred = args.out / "eval" / f"{m}-{setting}"
                if m == "prior":
                    r.update(prior_summary(next(args.out / "eval" / f"{x}-{setting}" for x in rows if x != "prior")))
                    continue
                diagnose(m, pred, r)
                for mode, b in (r.get("blind") or {}).items():
                    diagnose(m, pred.with_name(f"{pred.name}-{mode}"), b)
        elapsed = json.loads((args.out / "timing.json").read_text())["total_s"] if (args.out / "timing.json").exists() \
            else float("nan")
        print(report(results, args, cities, elapsed))
        return 0
    # the main comparison in every setting first, then the ablations (an interrupted run keeps the former)
    jobs: list[tuple[str, str]] = [(s, m) for s in args.settings.split(",") for m in models]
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
        ablation = m not in MAIN_MODELS
        rows[m] = train_and_evaluate(m, setting, *data[setting], steps,
                                     args.ablation_eval_every if ablation else args.eval_every, args.out, rows.get(m),
                                     args.ablation_steps if ablation else None,
                                     tuple(b for b in args.ablation_blind.split(",") if b) if ablation else BLIND)
        if "prior" not in rows:
            rows["prior"] = prior_summary(args.out / "eval" / f"{m}-{setting}")
        report(results, args, cities, time.time() - t_start)  # partial tables survive an interruption
        print(f"   {m}: {json.dumps({k: round(v, 3) for k, v in rows[m].items() if isinstance(v, float)})}", flush=True)
        print(f"   {m} correction fit: {json.dumps({k: round(v, 3) for k, v in rows[m]['correction_fit'].items()})}; "
              + ", ".join(f"{g} gain {_pct(gain(rows[m], k))}" for g, k in GAINS), flush=True)
    print(report(results, args, cities, time.time() - t_start))
    return 0


if __name__ == "__main__":
    sys.exit(main())
