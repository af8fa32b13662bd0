"""Accuracy benchmark on a CPU: train on simulated drives of some cities, test on a city never seen.

For each setting — ``fine`` (±2 m / ±2°, 80 m crops) and ``reloc`` (OSM, ±30 m / ±30°,
128 m crops) — it simulates drives through the training cities (one merged training set)
and through the held-out city, trains the model variants of ``--models`` (``VARIANTS``: U-ViLAR,
its paper-faithful variants, the template-matching baseline) and the ablations of Tables a1–a3
(``configs/ablations/``) with the same budget (the demo-sized configs ``configs/demo/*.yaml`` and
``--steps`` steps each), evaluates all on the held-out city and prints the paper's metrics plus
the Spearman correlation of the predicted σ with the error. Everything is cached under ``--out``
(stores, sets, runs, evaluations), so a rerun with a larger ``--steps`` continues the runs and a
rerun of an interrupted invocation redoes nothing already done.

Model variants (``VARIANTS``, one line each: name → base demo config + model-config overlay):
``uvilar`` = ``configs/demo/uvilar.yaml`` (today's tuned model); ``uvilar-paper`` = the same sizes
with ``PAPER_SWITCHES`` (the paper-faithful registration cost, γ, similarity, τ, losses, coarse
regressor, vote sampling, fusion and loss weights); ``uvilar-percell`` = the tuned model with the
faithful registration only; ``baseline`` = ``configs/demo/baseline.yaml``. Every uvilar-family
variant is treated like the main models (zero-image curves, blind controls, gains, bootstrap).

Seeds: ``--seeds 0,1,2`` trains every model once per seed (the run config's ``train.seed``: initial
weights, sample order, augmentation). The data sets are simulated once with fixed seeds, so every
model and seed is scored on the same held-out frames: a paired comparison. Seed 0 keeps the
single-run paths (``runs/uvilar-fine``, ``eval/uvilar-fine``, row ``uvilar``); seed k > 0 adds
``-s<k>`` (``runs/uvilar-fine-s1``, ``eval/uvilar-fine-s1``, row ``uvilar-s1`` of results.json).

Scheduling: round-robin by chunk — for each chunk of ``--eval-every`` steps, for each seed, for
each model: train to the chunk's end (``uvilar train --stop-at-step``, which keeps the LR schedule
of the full ``--steps`` run, so the final weights are those of one uninterrupted run) and evaluate
on the held-out city (the learning-curve point), then rewrite the results. An interrupted
invocation so leaves all (model, seed) runs within one chunk of each other, with results written;
a rerun continues from the checkpoints and reuses every evaluation whose step matches.

Image-blind controls: every trained model is also evaluated with ``--images zero`` (every camera
image the mean grey) and ``--images shuffle`` (each frame gets another test frame's images, a
seeded derangement); the *gain* of the real images is ``1 − MAE_real / MAE_blind`` for lateral
and orientation MAE, against the better (lower-MAE) of the two controls — the conservative one.
A model whose gain is ≈ 0 localizes from the map and the prior alone. The tables also give the
least-squares slope and Pearson correlation of the predicted correction (prediction − prior)
against the true one (truth − prior), for the yaw and for the lateral offset (on the true
heading's left axis): slope 1 / corr 1 = the full correction, slope 0 = the prior returned.
Learning-curve points are evaluated with real and zero images (``OUT/curves-<setting>.png``: the
seed mean per model, a min–max band over seeds, dashed the zero-image control).

Statistics over seeds (``OUT/statistics.json`` and results.md), at the last step that every
selected (model, seed) has reached: per model the mean, std and min–max over seeds of each
recall and MAE and of the camera gains; and per uvilar-family variant a paired bootstrap 95 %
interval (``--bootstrap-resamples`` resamples of the held-out frames, seeded) of the per-frame
|error| difference variant − baseline (lateral, longitudinal, orientation), each model's |error|
first averaged over its seeds frame by frame.

    .venv/bin/python benchmarks/bench_accuracy.py                            # the measured budget (see README)
    .venv/bin/python benchmarks/bench_accuracy.py --settings fine --no-ablations --steps 10   # smoke
    .venv/bin/python benchmarks/bench_accuracy.py --models baseline --no-ablations            # one model
    .venv/bin/python benchmarks/bench_accuracy.py --settings fine --no-ablations --seeds 0,1,2 \\
        --models uvilar,uvilar-paper,baseline --steps 400 --test-drives 24    # three seeds: means, spreads, bootstrap
    .venv/bin/python benchmarks/bench_accuracy.py --settings fine --models uvilar,baseline --seeds 0,1 \\
        --no-ablations --steps 4 --eval-every 2 --drives 1 --test-drives 1 --frames 2 --out /tmp/ba_smoke  # seed smoke
    .venv/bin/python benchmarks/bench_accuracy.py --report-only    # tables and statistics again (no training)

Results: ``OUT/results.md``, ``OUT/results.json`` (per setting one row per (model, seed) and the
prior), ``OUT/statistics.json`` and ``OUT/curves-<setting>.png``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from uvilar.io import write_text_atomic

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
OSM = {
    "monaco": "monaco-2016.osm.pbf",
    "andorra": "andorra-2019.osm.pbf",
    "liechtenstein": "liechtenstein-2022.osm.pbf",
    "berlin": "berlin-siegessaeule.osm.gz",
    "bayreuth": "north-bayreuth.osm.gz",
}
SETTINGS: dict[str, dict[str, Any]] = {
    # fine: 80 m crops — the visual BEV reaches 32 m ahead (36 m at its corners) plus the search radius
    "fine": {
        "noise": "fine",
        "crop_size_m": 80.0,
        "uvilar": {"pose_range_m": 4.0, "pose_range_deg": 4.0},
        "baseline": {"yaw_range_deg": 4.0, "num_rotations": 9},
    },
    # reloc: 2 m / 4° histogram bins (17 bins over ±32 m would be 4 m wide, coarser than the refinement window)
    "reloc": {
        "noise": "reloc",
        "crop_size_m": 128.0,
        "uvilar": {"pose_range_m": 32.0, "pose_range_deg": 32.0, "pose_bins_xy": 33, "pose_bins_yaw": 17},
        # the baseline on U-ViLAR's coarse reloc grid: 2 m cells (U-ViLAR associates and votes on 2 m
        # cells in reloc); at 1 m its training step took 12.4 s against U-ViLAR's 2.4 s, at 2 m 0.56× U-ViLAR's
        "baseline": {"yaw_range_deg": 32.0, "num_rotations": 33, "bev_resolution_m": 2.0},
    },
}
# the paper-faithful switches of UViLARConfig (uvilar/model/uvilar_config.py), overlaid on the demo sizes:
# per-cell registration cost with a scene-predicted γ (eqs. 12–14), S = ⟨fv, fm⟩ (eq. 4), τ = 1 (eq. 8), no
# joint-volume / posterior losses, no search prior, equal pose votes, the MLP coarse regressor, plain bilinear
# vote sampling, mixed refinement centres in training, the fusion on, and the paper's association loss weights
PAPER_SWITCHES: dict[str, Any] = {
    "registration_cost": "per_cell",
    "registration_gamma": "scene",
    "ga_scaled_dot": False,
    "la_temperature": 1.0,
    "w_joint": 0.0,
    "w_posterior": 0.0,
    "search_prior": False,
    "pu_vote_weights": False,
    "coarse_regressor": "mlp",
    "vote_sampling": "bilinear",
    "refine_train_centre": "mixed",
    "fusion": True,
    "w_ga": 1.0,
    "w_la": 0.5,
    "w_pu": 0.5,
}
# the model variants: name → (base: configs/demo/<base>.yaml, overlay on its model config); add one in one line
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "uvilar": ("uvilar", {}),  # today's tuned model
    "uvilar-paper": ("uvilar", PAPER_SWITCHES),
    "uvilar-percell": ("uvilar", {"registration_cost": "per_cell", "registration_gamma": "scene"}),
    "baseline": ("baseline", {}),
}
REFERENCE = "baseline"  # what the uvilar-family variants are compared with (the paired bootstrap)
ABLATIONS = {  # table → config files (the full model is the last row of each table)
    "a1": ["a1_s2_no_association", "a1_s3_no_registration", "a1_s4_neither"],
    "a2": ["a2_s2_no_perceptual_uncertainty", "a2_s3_no_local_association"],
    "a3": ["a3_no_pose_prior"],
}
COLUMNS = [
    ("lat R@1m", "lateral_recall@1m"),
    ("lon R@1m", "longitudinal_recall@1m"),
    ("ori R@1°", "orientation_recall@1deg"),
    ("pos R@1m", "position_recall@1m"),
    ("pos R@3m", "position_recall@3m"),
    ("pos R@5m", "position_recall@5m"),
    ("lat MAE", "lateral_m_mae"),
    ("lon MAE", "longitudinal_m_mae"),
    ("ori MAE", "orientation_deg_mae"),
]

CORR_AXES = ("position", "lateral", "longitudinal", "orientation")  # Spearman ρ(σ, |error|) per axis
MAIN_MODELS = ("uvilar", "baseline")  # the default --models
BLIND = ("zero", "shuffle")  # the image-blind controls (`uvilar evaluate --images ...`)
GAINS = [("lat", "lateral_m_mae"), ("ori", "orientation_deg_mae")]
FIT_COLUMNS = [
    ("lat slope", "lat_slope"),
    ("lat corr", "lat_corr"),
    ("yaw slope", "yaw_slope"),
    ("yaw corr", "yaw_corr"),
]
CURVE_METRICS = [
    ("lat MAE (m)", "lateral_m_mae"),
    ("lon MAE (m)", "longitudinal_m_mae"),
    ("ori MAE (°)", "orientation_deg_mae"),
    ("lat R@1m (%)", "lateral_recall@1m"),
    ("lon R@1m (%)", "longitudinal_recall@1m"),
    ("ori R@1° (%)", "orientation_recall@1deg"),
    ("pos R@1m (%)", "position_recall@1m"),
]
# the per-frame |error| of the paired bootstrap: (label, pose_errors key, unit)
DOFS = [("lat", "lateral_m", "m"), ("lon", "longitudinal_m", "m"), ("ori", "orientation_deg", "°")]
NAN = float("nan")
FAILURES: dict[str, str] = {}  # "<model>-<setting>" → why its training or evaluation failed (this invocation)


# --- statistics over seeds (pure: numbers in, numbers out; tests/benchmarks/test_bench_accuracy_stats.py)


def spread(values: Sequence[float]) -> dict[str, float]:
    """Mean, sample std (ddof 1; 0 for one value), min and max of the finite ``values``, and their count n
    (NaN statistics for none)."""
    v = np.asarray([x for x in values if isinstance(x, (int, float)) and math.isfinite(x)], np.float64)
    if v.size == 0:
        return {"n": 0, "mean": NAN, "std": NAN, "min": NAN, "max": NAN}
    return {
        "n": int(v.size),
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
        "min": float(v.min()),
        "max": float(v.max()),
    }


def align_frames(runs: Sequence[Mapping[str, float]]) -> tuple[list[str], np.ndarray]:
    """Per-frame values of several runs ({frame_id: value}) on the frames they all have → (frame ids,
    sorted; a [runs, frames] array): the pairing of a paired comparison."""
    if not runs:
        return [], np.zeros((0, 0))
    ids = sorted(set.intersection(*(set(r) for r in runs)))
    return ids, np.array([[r[i] for i in ids] for r in runs], np.float64).reshape(len(runs), len(ids))


def paired_bootstrap(a: Any, b: Any, resamples: int = 10_000, seed: int = 0, level: float = 0.95) -> dict[str, Any]:
    """Paired bootstrap of the mean per-frame difference of ``a`` and ``b``: [seeds, frames] arrays (or
    [frames]) of per-frame values on the same frames, each first averaged over its seeds frame by frame,
    d_f = mean_s a[s, f] − mean_s b[s, f]. The frames are resampled with replacement ``resamples`` times
    (``numpy.random.default_rng(seed)``); the interval is the percentile interval of the resampled mean
    of d at ``level``. Returns diff (the mean of d), lo, hi, excludes_zero, n_frames, resamples, level."""
    a2, b2 = np.atleast_2d(np.asarray(a, np.float64)), np.atleast_2d(np.asarray(b, np.float64))
    if a2.shape[1] != b2.shape[1]:
        raise ValueError(f"paired_bootstrap: {a2.shape[1]} frames against {b2.shape[1]}; align them first")
    d = a2.mean(axis=0) - b2.mean(axis=0)
    n = int(d.size)
    out: dict[str, Any] = {
        "diff": NAN,
        "lo": NAN,
        "hi": NAN,
        "excludes_zero": False,
        "n_frames": n,
        "resamples": int(resamples),
        "level": float(level),
    }
    if n == 0 or resamples < 1:
        return out
    rng = np.random.default_rng(seed)
    means = np.empty(resamples, np.float64)
    chunk = max(1, 2_000_000 // n)  # resampled indices in blocks of ≈ 2 M
    for start in range(0, resamples, chunk):
        k = min(chunk, resamples - start)
        means[start : start + k] = d[rng.integers(0, n, size=(k, n))].mean(axis=1)
    tail = (1.0 - level) / 2.0
    lo, hi = (float(x) for x in np.quantile(means, [tail, 1.0 - tail]))
    out.update(diff=float(d.mean()), lo=lo, hi=hi, excludes_zero=bool(lo > 0.0 or hi < 0.0))
    return out


def frame_abs_errors(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """{pose_errors key: {frame_id: |error|}} of the prediction rows with ground truth (DOFS' keys)."""
    from uvilar.metrics import pose_errors

    rows = [r for r in rows if r.get("has_gt", True) and r.get("gt_pose_world") is not None]
    if not rows:
        return {key: {} for _, key, _ in DOFS}
    errs = pose_errors([r["pose_world"] for r in rows], [r["gt_pose_world"] for r in rows])
    ids = [str(r["frame_id"]) for r in rows]
    return {key: dict(zip(ids, np.abs(errs[key]).tolist(), strict=True)) for _, key, _ in DOFS}


# --- runs, paths, configs


def run(cmd: list[str]) -> None:
    print("  $", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


def uvilar(*args: str) -> None:
    run([str(ROOT / ".venv" / "bin" / "uvilar"), *args])


def base_of(model: str) -> str:
    """The demo config a model starts from: its variant's base; an ablation's is U-ViLAR."""
    return VARIANTS[model][0] if model in VARIANTS else "uvilar"


def seed_suffix(seed: int) -> str:
    return f"-s{seed}" if seed else ""


def tag(model: str, setting: str, seed: int = 0) -> str:
    """The run / evaluation folder name: ``uvilar-fine`` (seed 0, today's paths), ``uvilar-fine-s1``."""
    return f"{model}-{setting}{seed_suffix(seed)}"


def row_key(model: str, seed: int = 0) -> str:
    """A (model, seed)'s row in results.json's setting: ``uvilar`` (seed 0), ``uvilar-s1``."""
    return f"{model}{seed_suffix(seed)}"


def model_of(key: str, row: Mapping[str, Any]) -> str:
    return str(row.get("model", key))


def seed_of(row: Mapping[str, Any]) -> int:
    return int(row.get("seed", 0))


def chunk_stops(end: int, every: int) -> list[int]:
    """The learning-curve stops of a run to ``end``: every ``every`` steps, then ``end`` (0: only ``end``)."""
    return [*(range(every, end, every) if every > 0 else ()), end]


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
        uvilar(
            "datasets",
            "simulate",
            "--store",
            str(store_for(city, out)),
            "--out",
            str(path),
            "--drives",
            str(drives),
            "--frames-per-drive",
            str(frames),
            "--fps",
            str(fps),
            "--noise",
            s["noise"],
            "--crop-size-m",
            str(s["crop_size_m"]),
            "--split-fractions",
            f"{split}=1",
            "--seed",
            str(seed),
            "--calib-root",
            str(DATA),
            "--workers",
            "2",
            "--quiet",
            "--overwrite",
        )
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
            cams = tuple(
                Camera(
                    c.name,
                    str(ss.image_path(c).resolve()),
                    c.intrinsics,
                    c.cam_to_vehicle,
                    c.width_px,
                    c.height_px,
                    c.timestamp_s,
                )
                for c in f.cameras
            )
            frame = Frame(
                f"{key}/{f.frame_id}",
                f.source,
                cams,
                f.vehicle_to_world,
                f.timestamp_s,
                f"{key}/{f.sequence}",
                key,
                f.meta,
            )
            samples.append(Sample(frame, s.prior_pose, s.split, key, s.odometry))
    assert first is not None
    # the folder that holds every city's set is the merged set's data root: its images lie inside it
    root = Path(os.path.commonpath([str(p.resolve()) for p in sets]))
    return write_sample_set(
        out,
        samples,
        stores=stores,
        noise=first.noise,
        crop_size_m=first.crop_size_m,
        search_radius_m=first.search_radius_m,
        search_yaw_deg=first.search_yaw_deg,
        source={"kind": "sim-merged", "sets": [str(p) for p in sets]},
        overwrite=True,
        odometry=first.manifest.get("odometry"),
        data_root=root,
    )


def config_for(model: str, setting: str, out: Path, seed: int = 0) -> Path:
    """A run config at the benchmark's size: the demo config plus the setting's pose range, the variant's
    overlay (or an ablation's switches) and, for seed k > 0, ``train.seed: k`` (seed 0: today's file)."""
    base = base_of(model)
    model_cfg = dict(SETTINGS[setting][base])
    if model in VARIANTS:
        model_cfg.update(VARIANTS[model][1])
    else:
        ablation = yaml.safe_load((ROOT / "configs" / "ablations" / f"{model}.yaml").read_text())
        model_cfg.update(ablation["model"]["config"])
    name = "template-matching" if base == "baseline" else "uvilar"
    cfg: dict[str, Any] = {
        "base": str(ROOT / "configs" / "demo" / f"{base}.yaml"),
        "model": {"name": name, "config": model_cfg},
    }
    if seed:
        cfg["train"] = {"seed": int(seed)}
    path = out / "configs" / f"{tag(model, setting, seed)}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(cfg))
    return path


def check_variants(models: Sequence[str]) -> list[str]:
    """Why a uvilar-family variant's overlay cannot configure today's UViLARConfig (a switch not in it yet,
    or a value it refuses) — one line per variant; [] when all fit."""
    from dataclasses import fields

    from uvilar.model.uvilar_config import UViLARConfig

    known = {f.name for f in fields(UViLARConfig)}
    problems = []
    for m in models:
        base, overlay = VARIANTS[m]
        if base != "uvilar" or not overlay:
            continue
        missing = sorted(set(overlay) - known)
        if missing:
            problems.append(
                f"{m}: {', '.join(missing)} not (yet) a field of UViLARConfig (uvilar/model/uvilar_config.py); "
                f"that switch is not implemented in this checkout — leave {m} out of --models until it is"
            )
            continue
        try:
            UViLARConfig(**overlay)
        except Exception as e:  # the config's own check (UvilarError), a wrong type
            problems.append(f"{m}: UViLARConfig refuses its overlay {json.dumps(overlay)}: {e}")
    return problems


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
        ("lat", np.sum((gt[:, :2] - prior[:, :2]) * left, axis=1), np.sum((pred[:, :2] - prior[:, :2]) * left, axis=1)),
    ):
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
        print(
            f"   stage_slopes: uvilar.model.diagnostics does not import ({type(e).__name__}: {e}); skipped", flush=True
        )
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
    uvilar(
        "evaluate",
        "--checkpoint",
        str(ckpt),
        "--data",
        str(test_set),
        "--split",
        "test",
        "--out",
        str(pred),
        "--images",
        images,
        "--images-seed",
        "0",
        "--force",
        "-q",
    )
    ev = json.loads((pred / "evaluation.json").read_text())
    if ev.get("images", "real") != images:
        raise RuntimeError(f"{pred} was evaluated with images={ev.get('images')!r}, not {images!r}")
    summary = ev["summary"]
    summary["step"] = ev["meta"].get("step")
    return diagnose(model, pred, summary)


def read_evaluation(pred: Path, images: str = "real", step: int | None = None) -> dict[str, Any] | None:
    """PRED/evaluation.json when it holds predictions of that ``--images`` mode (and checkpoint ``step``), else None."""
    path = pred / "evaluation.json"
    if not path.is_file() or not (pred / "predictions.jsonl").is_file():
        return None
    try:
        ev = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if ev.get("images", "real") != images or (step is not None and (ev.get("meta") or {}).get("step") != step):
        return None
    return ev


def evaluate_once(
    model: str, ckpt: Path, step: int, test_set: Path, pred: Path, images: str = "real", force: bool = False
) -> dict[str, Any]:
    """:func:`evaluate`, unless PRED already holds this mode's evaluation of this checkpoint (same step,
    written after it): then that one, diagnosed again (an interrupted invocation's work is kept)."""
    ev = None if force else read_evaluation(pred, images, step)
    if ev is None or (pred / "evaluation.json").stat().st_mtime < ckpt.stat().st_mtime:
        return evaluate(model, ckpt, test_set, pred, images)
    summary = ev["summary"]
    summary["step"] = ev["meta"].get("step")
    return diagnose(model, pred, summary)


def _write_json(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=1))


def _point(step: int, summary: dict[str, Any]) -> dict[str, Any]:
    """One learning-curve point: the step, the scalar metrics and the correction fit."""
    return {
        "step": step,
        **{k: v for k, v in summary.items() if isinstance(v, float)},
        **summary.get("correction_fit", {}),
    }


def eval_dir(out: Path, model: str, setting: str, seed: int, step: int, final: bool) -> Path:
    """Where a run's evaluation at ``step`` goes: EVAL/<tag> (final), EVAL/curve/<tag>/stepNNNNNN (a curve point);
    the blind controls beside it with ``-zero`` / ``-shuffle``."""
    t = tag(model, setting, seed)
    return out / "eval" / t if final else out / "eval" / "curve" / t / f"step{step:06d}"


def advance(
    model: str,
    setting: str,
    train_set: Path,
    test_set: Path,
    steps: int,
    stop: int,
    end: int,
    out: Path,
    seed: int = 0,
    blind: tuple[str, ...] = BLIND,
    previous: dict[str, Any] | None = None,
    force_eval: bool = False,
) -> dict[str, Any] | None:
    """One chunk of one (model, seed) run: train to ``stop`` (``--stop-at-step``, on the LR schedule of a
    ``steps`` run) and evaluate there — real images, plus zero images for the variants (the dashed curves)
    at a curve point; real and every ``blind`` control at ``end`` (the final evaluation). The curve and the
    cumulative training time live in RUN/curve.json. Returns the run's row for results.json, or None when
    the run is already past ``stop`` (an earlier invocation trained further; its point is in curve.json)."""
    from uvilar.engine.checkpoint import load_checkpoint

    run_dir = out / "runs" / tag(model, setting, seed)
    last = run_dir / "checkpoints" / "last.pt"
    config = config_for(model, setting, out, seed)
    curve_path = run_dir / "curve.json"
    state: dict[str, Any] = (
        json.loads(curve_path.read_text())
        if curve_path.exists()
        else {"real": [], "zero": [], "train_s": (previous or {}).get("train_s", 0.0) if last.exists() else 0.0}
    )
    step = int(load_checkpoint(last)["step"]) if last.exists() else 0
    final = stop >= end
    if step > stop and not final:
        return None
    t_train = 0.0
    if step < stop:
        t0 = time.time()
        uvilar(
            "train",
            "--data",
            str(train_set),
            "--config",
            str(config),
            "--out",
            str(run_dir),
            "--max-steps",
            str(steps),
            "--stop-at-step",
            str(stop),
            "--no-val",
            "-q",
        )
        t_train = time.time() - t0
        state["train_s"] += t_train
        _write_json(curve_path, state)
        step = int(load_checkpoint(last)["step"])
    with_zero = model in VARIANTS  # the dashed zero-image curves (cheap) of every variant
    pred = eval_dir(out, model, setting, seed, step, final)
    t0 = time.time()
    summary = evaluate_once(model, last, step, test_set, pred, "real", force_eval)
    modes = blind if final else (("zero",) if with_zero else ())
    summary["blind"] = {
        mode: evaluate_once(model, last, step, test_set, pred.with_name(f"{pred.name}-{mode}"), mode, force_eval)
        for mode in modes
    }

    def add(kind: str, summary: dict[str, Any]) -> None:
        state[kind] = sorted(
            [p for p in state[kind] if p["step"] != step] + [_point(step, summary)], key=lambda p: p["step"]
        )

    add("real", summary)
    if "zero" in summary["blind"]:
        add("zero", summary["blind"]["zero"])
    _write_json(curve_path, state)
    summary.update(
        model=model,
        seed=seed,
        steps=step,
        final=final,
        pred=str(pred.relative_to(out)),
        curve=state["real"],
        curve_zero=state["zero"] if with_zero else [],
        train_s=state["train_s"],
        train_s_this_run=t_train,
        eval_s=time.time() - t0,
    )
    return summary


def train_and_evaluate(
    model: str,
    setting: str,
    train_set: Path,
    test_set: Path,
    steps: int,
    eval_every: int,
    out: Path,
    previous: dict[str, Any] | None = None,
    stop_at: int | None = None,
    blind: tuple[str, ...] = BLIND,
    seed: int = 0,
    force_eval: bool = False,
) -> dict[str, Any]:
    """One run on its own, all its chunks (:func:`advance`) of ``eval_every`` steps up to ``steps``, then the
    final evaluation with real images and the ``blind`` controls. ``stop_at``: train only that far, on the LR
    schedule of a ``steps`` run (the ablations at ``--ablation-steps``, compared with the full model's curve
    point at the same step)."""
    end = steps if stop_at is None else min(stop_at, steps)
    row = None
    for stop in chunk_stops(end, eval_every):
        row = (
            advance(model, setting, train_set, test_set, steps, stop, end, out, seed, blind, previous, force_eval)
            or row
        )
    assert row is not None  # the final chunk always gives one
    return row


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
    head = [
        "model",
        *(c for c, _ in COLUMNS),
        *(f"ρ(σ,err) {a[:3]}" for a in CORR_AXES),
        *(c for c, _ in FIT_COLUMNS),
        *(f"{g} gain" for g, _ in GAINS),
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in rows.items():
        corr, fit = s["uncertainty_correlation"], s.get("correction_fit", {})
        vals = [f"{s[k]:.1f}" if "recall" in k else f"{s[k]:.2f}" for _, k in COLUMNS]
        lines.append(
            "| "
            + " | ".join(
                [
                    name,
                    *vals,
                    *(_num(corr.get(a, NAN)) for a in CORR_AXES),
                    *(_num(fit.get(k, NAN)) for _, k in FIT_COLUMNS),
                    *(_pct(gain(s, k)) if "blind" in s else "—" for _, k in GAINS),
                ]
            )
            + " |"
        )
    return "\n".join(lines)


def camera_table(rows: dict[str, dict[str, Any]]) -> str:
    """What the camera adds: real vs blind MAE, the gain against each control and the conservative one."""
    head = [
        "model",
        "lat MAE real / zero / shuffle (m)",
        "ori MAE real / zero / shuffle (°)",
        "lat gain vs zero / shuffle",
        "ori gain vs zero / shuffle",
        "lat gain",
        "ori gain",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in rows.items():
        blind = s.get("blind") or {}
        mae = [" / ".join([_num(s[k]), *(_num(blind[m][k]) if m in blind else "—" for m in BLIND)]) for _, k in GAINS]
        vs = [" / ".join(_pct(gain(s, k, m)) for m in BLIND) if blind else "—" for _, k in GAINS]
        lines.append(
            "| " + " | ".join([name, *mae, *vs, *(_pct(gain(s, k)) if blind else "—" for _, k in GAINS)]) + " |"
        )
    return "\n".join(lines)


def plot_curves(rows: dict[str, dict[str, Any]], setting: str, path: Path) -> bool:
    """Learning curves of one setting → PNG: a subplot per metric, per model the mean over its seeds with
    a min–max band (several seeds), dashed the zero-image control, dotted grey the prior. False when no
    model has a curve."""
    from matplotlib import colormaps
    from matplotlib.ticker import MaxNLocator

    from uvilar.figures import new_figure, save_figure

    groups: dict[str, list[dict[str, Any]]] = {}
    for key, r in ordered(rows).items():
        if key != "prior" and r.get("curve"):
            groups.setdefault(model_of(key, r), []).append(r)
    if not groups:
        return False
    fig = new_figure(figsize=(17, 7.5))
    axes = fig.subplots(2, 4)
    colours = colormaps["tab10"]
    for ax, (label, key) in zip(axes.flat, CURVE_METRICS, strict=False):
        for k, (m, runs) in enumerate(groups.items()):
            c = colours(k % 10)
            for kind, style, suffix, alpha in (("curve", "o-", "", 0.2), ("curve_zero", "s--", ", zero images", 0.08)):
                series = [
                    {p["step"]: p[key] for p in r.get(kind) or [] if math.isfinite(p.get(key, NAN))} for r in runs
                ]
                series = [s for s in series if s]
                if not series:
                    continue
                at = sorted(set().union(*series))
                vals = [[s[x] for s in series if x in s] for x in at]
                n = len(series)
                ax.plot(
                    at,
                    [float(np.mean(v)) for v in vals],
                    style,
                    color=c,
                    ms=3,
                    lw=1.5 if kind == "curve" else 1.0,
                    label=m + suffix + (f" (mean of {n} seeds)" if n > 1 else ""),
                )
                if n > 1:
                    ax.fill_between(at, [min(v) for v in vals], [max(v) for v in vals], color=c, alpha=alpha, lw=0)
        if "prior" in rows and key in rows["prior"]:
            ax.axhline(rows["prior"][key], color="grey", ls=":", lw=1.5, label="prior")
        ax.set(title=label, xlabel="training step")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    axes.flat[-1].axis("off")
    axes.flat[-1].legend(handles, labels, loc="center", fontsize=9)
    fig.suptitle(f"Learning curves on the held-out city ({setting}; bands: min–max over seeds)")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    return True


def full_at_step(out: Path, setting: str, step: int, seed: int = 0) -> dict[str, Any] | None:
    """The full U-ViLAR at an intermediate step of its run: its learning-curve evaluation (real and
    zero images) — the row the ablations trained to ``--ablation-steps`` on the same schedule compare with."""
    at = eval_dir(out, "uvilar", setting, seed, step, final=False)
    if not (at / "evaluation.json").exists():
        return None
    summary = diagnose("uvilar", at, json.loads((at / "evaluation.json").read_text())["summary"])
    zero = at.with_name(at.name + "-zero")
    if (zero / "evaluation.json").exists():
        summary["blind"] = {
            "zero": diagnose("uvilar", zero, json.loads((zero / "evaluation.json").read_text())["summary"])
        }
    summary["steps"] = step
    return summary


def ordered(rows: Mapping[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """A setting's rows in table order: the variants (VARIANTS' order, then seed), the ablations, the prior."""
    names, keys = list(VARIANTS), list(rows)

    def rank(item: tuple[str, dict[str, Any]]) -> tuple[int, int, int, int]:
        key, r = item
        if key == "prior":
            return (2, 0, 0, 0)
        m = model_of(key, r)
        return (0, names.index(m), seed_of(r), 0) if m in VARIANTS else (1, 0, seed_of(r), keys.index(key))

    return dict(sorted(rows.items(), key=rank))


def pred_at(out: Path, model: str, setting: str, seed: int, step: int) -> Path | None:
    """The real-image evaluation of a run at ``step`` (its curve point, or its final evaluation), if any."""
    for final in (False, True):
        pred = eval_dir(out, model, setting, seed, step, final)
        if read_evaluation(pred, "real", step) is not None:
            return pred
    return None


def seed_statistics(
    rows: Mapping[str, dict[str, Any]],
    out: Path,
    setting: str,
    selection: set[tuple[str, int]] | None = None,
    resamples: int = 10_000,
    bootstrap_seed: int = 0,
) -> dict[str, Any] | None:
    """The statistics over seeds of a setting's variant rows (``selection``: only those (model, seed); None:
    all), at the last step all of them have reached, from their evaluations on disk: per model the spread
    of each COLUMN and of the camera gains over seeds, and per uvilar-family variant the paired bootstrap
    of the per-frame |error| against REFERENCE (:func:`paired_bootstrap`). None without variant rows."""
    from uvilar.engine.infer import read_predictions

    pairs = [
        (model_of(k, r), seed_of(r), int(r["steps"]))
        for k, r in ordered(rows).items()
        if k != "prior" and model_of(k, r) in VARIANTS and "steps" in r
    ]
    pairs = [p for p in pairs if selection is None or p[:2] in selection]
    if not pairs:
        return None
    step = min(p[2] for p in pairs)
    loaded: dict[str, dict[int, dict[str, Any]]] = {}
    missing = []
    for m, s, _ in pairs:
        pred = pred_at(out, m, setting, s, step)
        if pred is None:  # no evaluation at that step (another --eval-every before): left out, and said so
            missing.append(row_key(m, s))
            continue
        summary = dict(read_evaluation(pred, "real", step)["summary"])  # type: ignore[index]
        summary["blind"] = {
            mode: ev["summary"]
            for mode in BLIND
            if (ev := read_evaluation(pred.with_name(f"{pred.name}-{mode}"), mode, step)) is not None
        }
        loaded.setdefault(m, {})[s] = {"summary": summary, "errors": frame_abs_errors(read_predictions(pred)[1])}
    models: dict[str, Any] = {}
    for m, per in loaded.items():
        seeds = sorted(per)
        models[m] = {
            "seeds": seeds,
            "metrics": {k: spread([per[s]["summary"].get(k, NAN) for s in seeds]) for _, k in COLUMNS},
            "gains": {g: spread([gain(per[s]["summary"], k) for s in seeds]) for g, k in GAINS},
            "blind_controls": sorted(set.intersection(*(set(per[s]["summary"]["blind"]) for s in seeds))),
        }
    boot: dict[str, Any] = {}
    ref = loaded.get(REFERENCE)
    for m, per in loaded.items() if ref else ():
        if base_of(m) != "uvilar":
            continue
        assert ref is not None
        seeds, ref_seeds = sorted(per), sorted(ref)
        common = sorted(set(seeds) & set(ref_seeds))
        entry: dict[str, Any] = {"reference": REFERENCE, "seeds": seeds, "reference_seeds": ref_seeds}
        for label, key, _ in DOFS:
            _, x = align_frames([per[s]["errors"][key] for s in seeds] + [ref[s]["errors"][key] for s in ref_seeds])
            entry[label] = paired_bootstrap(x[: len(seeds)], x[len(seeds) :], resamples, bootstrap_seed)
            mae = f"{key}_mae"
            entry[label]["seeds_better"] = sum(per[s]["summary"][mae] < ref[s]["summary"][mae] for s in common)
            entry[label]["seeds_paired"] = len(common)
        boot[m] = entry
    return {
        "step": step,
        "runs": [row_key(m, s) for m, s, _ in pairs],
        "missing": missing,
        "models": models,
        "bootstrap": boot,
        "resamples": resamples,
        "bootstrap_seed": bootstrap_seed,
    }


def _spread_cell(sp: Mapping[str, float], digits: int, scale: float = 1.0, sign: str = "") -> str:
    if not sp.get("n"):
        return "—"
    m, sd, lo, hi = (scale * sp[k] for k in ("mean", "std", "min", "max"))
    if sp["n"] == 1:
        return f"{m:{sign}.{digits}f}"
    return f"{m:{sign}.{digits}f} ± {sd:.{digits}f} ({lo:{sign}.{digits}f} – {hi:{sign}.{digits}f})"


def statistics_md(stats: Mapping[str, Any], setting: str) -> list[str]:
    """results.md's sections of :func:`seed_statistics`: the spread over seeds, the paired bootstrap."""
    lines = []
    seeds = sorted({s for m in stats["models"].values() for s in m["seeds"]})
    head = ["model", "seeds", *(c for c, _ in COLUMNS), *(f"{g} gain (%)" for g, _ in GAINS)]
    lines += [
        f"### Over seeds ({setting}: seeds {', '.join(map(str, seeds))}, step {stats['step']})",
        "",
        "Mean ± sample std (min – max) over the seeds of each model, at the last step every run has reached; "
        "gains (%) are per seed, then averaged, against the better of the blind controls evaluated at that "
        "step (a learning-curve point has the zero-image one only; the final step both)."
        + (
            f" Left out (no evaluation at step {stats['step']}): {', '.join(stats['missing'])}."
            if stats["missing"]
            else ""
        ),
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for m, st in stats["models"].items():
        cells = [_spread_cell(st["metrics"][k], 1 if "recall" in k else 3) for _, k in COLUMNS]
        cells += [_spread_cell(st["gains"][g], 1, 100.0, "+") for g, _ in GAINS]
        lines.append("| " + " | ".join([m, str(len(st["seeds"])), *cells]) + " |")
    lines.append("")
    if stats["bootstrap"]:
        lines += [
            f"### Paired bootstrap against the {REFERENCE} ({setting}, step {stats['step']})",
            "",
            f"Δ = mean over the held-out frames of the variant's per-frame |error| (averaged over its seeds) "
            f"minus the {REFERENCE}'s (the same), negative = the variant is better; [95 % interval] of "
            f"{stats['resamples']} bootstrap resamples of the frames (seed {stats['bootstrap_seed']}); "
            f"**bold**: the interval excludes 0. The interval covers the sampling of test frames; the "
            f"training-seed spread is in the table above, and *seeds better* counts the seeds whose MAE is "
            f"below the {REFERENCE}'s at the same seed.",
            "",
            "| variant | frames | seeds | "
            + " | ".join(f"Δ {lab} ({u})" for lab, _, u in DOFS)
            + " | seeds better "
            + " / ".join(lab for lab, _, _ in DOFS)
            + " |",
            "|" + "---|" * (4 + len(DOFS)),
        ]
        for m, b in stats["bootstrap"].items():
            cells = []
            for lab, _, _ in DOFS:
                d = b[lab]
                cell = f"{d['diff']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]" if math.isfinite(d["diff"]) else "—"
                cells.append(f"**{cell}**" if d["excludes_zero"] else cell)
            better = " / ".join(f"{b[lab]['seeds_better']}/{b[lab]['seeds_paired']}" for lab, _, _ in DOFS)
            frames = b[DOFS[0][0]]["n_frames"]
            lines.append(
                f"| {m} | {frames} | {len(b['seeds'])} / {len(b['reference_seeds'])} | "
                + " | ".join(cells)
                + f" | {better} |"
            )
        lines.append("")
    return lines


def report(results: dict[str, dict[str, Any]], args: argparse.Namespace, cities: list[str], elapsed_s: float) -> str:
    """Write OUT/results.md, OUT/results.json and OUT/statistics.json (atomically) and return the Markdown."""
    selection = getattr(args, "selection", None)
    seeds_run = sorted({seed_of(r) for rows in results.values() for k, r in rows.items() if k != "prior"})
    lines = [
        f"# Accuracy benchmark (CPU): train {', '.join(cities)} → test {args.test_city}",
        "",
        f"Data: {args.drives} drives × {args.frames} frames ({args.fps:g} fps) per training city, "
        f"{args.test_drives} × {args.frames} held-out frames; models at the configs/demo/*.yaml sizes, batch 4; "
        f"training seeds {', '.join(map(str, seeds_run)) or '—'} (the data the same for every seed); "
        f"the last invocation took {elapsed_s:.0f} s on this machine (training times per run below).",
        "",
    ]
    lines += [
        "Columns: the paper's recalls (%) and MAE (m, °); ρ(σ,err) = Spearman correlation of each σ with its "
        "|error|; lat / yaw slope and corr = least-squares slope and Pearson correlation of the predicted "
        "correction (prediction − prior) against the true one (truth − prior; lateral on the true heading's "
        "left axis): 1 = the whole correction, 0 = the prior returned; lat / ori gain = 1 − MAE_real / "
        "MAE_blind, against the better (lower-MAE) of the two image-blind controls (`--images zero`: every "
        "image the mean grey; `--images shuffle`: each frame another test frame's images): ≈ 0 = the model "
        "localizes from the map and the prior alone. Rows `<model>-s<k>` are training seed k (no suffix: "
        "seed 0); a row not yet at its final step has the zero-image control only.",
        "",
    ]
    if FAILURES:
        lines += ["**Failed in the last invocation:**", "", *(f"- {k}: {v}" for k, v in FAILURES.items()), ""]
    statistics: dict[str, Any] = {}
    for setting, rows in results.items():
        rows = ordered(rows)
        budget = {k: f"{r['steps']} steps, {r['train_s']:.0f} s" for k, r in rows.items() if "steps" in r}
        main_rows = {k: r for k, r in rows.items() if k == "prior" or model_of(k, r) in VARIANTS}
        lines += [
            f"## {setting}",
            "",
            "Training: " + "; ".join(f"{m} {b}" for m, b in budget.items()),
            "",
            table(main_rows),
            "",
        ]
        stats = seed_statistics(rows, args.out, setting, selection, args.bootstrap_resamples, args.bootstrap_seed)
        if stats is not None:
            statistics[setting] = stats
            lines += statistics_md(stats, setting)
        for tab, names in ABLATIONS.items():
            abl: dict[str, dict[str, Any]] = {}
            for k, r in rows.items():
                m = model_of(k, r)
                if m in names and (m not in abl or seed_of(r) < seed_of(abl[m])):
                    abl[m] = r
            if len(abl) < len(names):
                continue
            at, seeds = {int(r["steps"]) for r in abl.values()}, {seed_of(r) for r in abl.values()}
            if len(at) != 1 or len(seeds) != 1:
                continue
            step, seed = at.pop(), seeds.pop()
            full_row = rows.get(row_key("uvilar", seed))
            full = (
                full_row if full_row and int(full_row["steps"]) == step else full_at_step(args.out, setting, step, seed)
            )
            if full is None:
                continue
            lines += [
                f"### Table {tab} ({setting}, {step} steps each, seed {seed})",
                "",
                table({**{n: abl[n] for n in names}, "uvilar (full)": full}),
                "",
            ]
        trained = {k: r for k, r in rows.items() if k != "prior"}
        lines += [
            f"### What the camera adds ({setting})",
            "",
            camera_table({**trained, **({"prior": rows["prior"]} if "prior" in rows else {})}),
            "",
        ]
        cal = {m: r["calibration"] for m, r in trained.items() if r.get("calibration")}
        if cal:
            dofs = ("lateral", "longitudinal", "orientation")
            lines += [
                f"### σ calibration ({setting})",
                "",
                "Fraction of held-out frames whose |error| is within 1σ / 2σ of the predicted σ "
                "(a calibrated Gaussian: 68 % / 95 %).",
                "",
                "| model | " + " | ".join(f"{d[:3]} 1σ / 2σ" for d in dofs) + " |",
                "|---|---|---|---|",
                *(
                    f"| {m} | "
                    + " | ".join(f"{100 * c[f'{d}@1σ']:.0f} / {100 * c[f'{d}@2σ']:.0f} %" for d in dofs)
                    + " |"
                    for m, c in cal.items()
                ),
                "",
            ]
        slopes = {m: r["stage_slopes"] for m, r in trained.items() if r.get("stage_slopes")}
        if slopes:
            from uvilar.model.diagnostics import format_stage_slopes

            lines += [
                f"### Stage slopes ({setting}; `uvilar.model.diagnostics.stage_slopes`)",
                "",
                "Correction slope (Pearson correlation) of the pose after each stage against the truth, in the "
                "prior's crop frame: 1 = the stage follows the truth, 0 = it returns the prior.",
                "",
            ]
            for m, sl in slopes.items():
                lines += [f"**{m}**", "", format_stage_slopes(sl), ""]
        if plot_curves(rows, setting, args.out / f"curves-{setting}.png"):
            lines += [
                f"### Learning curves ({setting})",
                "",
                "Held-out metrics after every chunk of training: per model the mean over its seeds, the band "
                "their min – max (dashed: zero images; dotted: the prior).",
                "",
                f"![learning curves, {setting}](curves-{setting}.png)",
                "",
            ]
    text = "\n".join(lines)
    files = [
        ("results.md", text),
        ("results.json", json.dumps(results, indent=1)),
        ("statistics.json", json.dumps(statistics, indent=1)),
    ]
    if not args.report_only:
        files.append(("timing.json", json.dumps({"total_s": elapsed_s})))
    for name, body in files:
        write_text_atomic(args.out / name, body)
    return text


def _failed(model: str, setting: str, seed: int, stop: int, e: subprocess.CalledProcessError) -> None:
    """Record and print a run that failed; the other models go on (round-robin), the exit status is 1."""
    what = e.cmd[1] if isinstance(e.cmd, list) and len(e.cmd) > 1 else "a command"
    msg = (
        f"`uvilar {what}` exited with status {e.returncode} on the way to step {stop} (seed {seed}); "
        "see its output above"
    )
    overlay = VARIANTS.get(model, ("", {}))[1]
    if overlay:
        msg += (
            f". {model} = configs/demo/{base_of(model)}.yaml + {json.dumps(overlay)}: a switch the model does not "
            f"implement (yet) fails here; the other models go on without it (leave {model} out of --models)"
        )
    FAILURES[f"{model}-{setting}"] = msg
    print(f"!! {tag(model, setting, seed)} failed: {msg}", flush=True)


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
    p.add_argument(
        "--reloc-steps", type=int, default=None, help="training steps in the reloc setting (default --steps)"
    )
    p.add_argument(
        "--eval-every",
        type=int,
        default=100,
        help="learning curves and the round-robin chunk: evaluate on the held-out city every N training "
        "steps (0: only at the end)",
    )
    p.add_argument(
        "--models",
        default=",".join(MAIN_MODELS),
        help=f"model variants to train and evaluate (comma-separated, of {', '.join(VARIANTS)}); "
        "the ablations follow --no-ablations",
    )
    p.add_argument(
        "--seeds",
        default="0",
        help="training seeds (comma-separated; the run config's train.seed): every model is trained once "
        "per seed on the same data; seed 0 at the single-run paths, seed k at <model>-<setting>-s<k>",
    )
    p.add_argument(
        "--bootstrap-resamples",
        type=int,
        default=10_000,
        help="resamples of the held-out frames for the paired bootstrap intervals",
    )
    p.add_argument("--bootstrap-seed", type=int, default=0, help="seed of the bootstrap's resampling")
    p.add_argument(
        "--force-eval",
        action="store_true",
        help="evaluate again where an evaluation of the same checkpoint step is already on disk",
    )
    p.add_argument(
        "--blind",
        default=",".join(BLIND),
        help="image-blind controls of the main models' final evaluation (each one more evaluation)",
    )
    p.add_argument("--no-ablations", action="store_true")
    p.add_argument(
        "--data-only",
        action="store_true",
        help="simulate (or reuse) the settings' training and test sets, then stop (scripts/train_release.sh)",
    )
    p.add_argument("--ablation-settings", default="fine", help="settings in which the ablations run")
    p.add_argument(
        "--ablation-steps",
        type=int,
        default=None,
        help="train the ablations only this far, on the LR schedule of a --steps run, and compare them "
        "with the full model's learning-curve point at that step (a multiple of --eval-every)",
    )
    p.add_argument("--ablation-eval-every", type=int, default=0, help="learning-curve chunk of the ablations (0: none)")
    p.add_argument(
        "--ablation-blind",
        default="zero,shuffle",
        help="image-blind controls evaluated for the ablations (comma list of zero, shuffle; '' for none)",
    )
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench_accuracy")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="rewrite the tables, statistics and curves from OUT/results.json and the evaluations on disk, "
        "recomputing the σ–error correlations, correction slopes and stage slopes (no training)",
    )
    args = p.parse_args()
    cities = args.train_cities.split(",")
    if args.test_city in cities:
        p.error(f"the test city {args.test_city} must not be a training city")
    models = [m for m in args.models.split(",") if m]
    if not set(models) <= set(VARIANTS):
        p.error(f"--models {args.models}: choose from {', '.join(VARIANTS)}")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        p.error(f"--seeds {args.seeds}: give whole numbers ≥ 0, comma-separated")
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        p.error(f"--seeds {args.seeds}: give distinct whole numbers ≥ 0, comma-separated")
    if args.eval_every < 0:
        p.error("--eval-every must be ≥ 0")
    if args.bootstrap_resamples < 1:
        p.error("--bootstrap-resamples must be ≥ 1")
    # the statistics compare this invocation's (model, seed) runs (older rows stay in the tables)
    args.selection = {(m, s) for m in models for s in seeds} if models and not args.report_only else None
    args.out.mkdir(parents=True, exist_ok=True)
    # results accumulate across invocations: a rerun replaces the (setting, model, seed) rows it runs
    results: dict[str, dict[str, Any]] = (
        json.loads((args.out / "results.json").read_text()) if (args.out / "results.json").exists() else {}
    )
    t_start = time.time()
    if args.report_only:
        for setting, rows in results.items():
            for k, r in rows.items():
                if k == "prior":
                    continue
                pred = args.out / (r.get("pred") or f"eval/{k}-{setting}")
                diagnose(model_of(k, r), pred, r)
                for mode, b in (r.get("blind") or {}).items():
                    diagnose(model_of(k, r), pred.with_name(f"{pred.name}-{mode}"), b)
            first = next(((k, r) for k, r in rows.items() if k != "prior"), None)
            if "prior" in rows and first is not None:
                rows["prior"].update(prior_summary(args.out / (first[1].get("pred") or f"eval/{first[0]}-{setting}")))
        elapsed = (
            json.loads((args.out / "timing.json").read_text())["total_s"]
            if (args.out / "timing.json").exists()
            else float("nan")
        )
        print(report(results, args, cities, elapsed))
        return 0
    problems = check_variants(models)
    if problems:
        p.error("model variants this checkout cannot build:\n  " + "\n  ".join(problems))
    settings = [s for s in args.settings.split(",") if s]
    data: dict[str, tuple[Path, Path]] = {}

    def prepare(setting: str) -> tuple[Path, Path]:
        if setting not in data:
            print(f"== setting {setting}", flush=True)
            train_sets = [
                simulate(c, setting, "train", args.drives, args.frames, args.fps, 100 + k, args.out)
                for k, c in enumerate(cities)
            ]
            data[setting] = (
                merge_sets(train_sets, args.out / "sets" / f"train-{setting}"),
                simulate(args.test_city, setting, "test", args.test_drives, args.frames, args.fps, 999, args.out),
            )
        return data[setting]

    def done(setting: str, key: str) -> None:
        rows = results[setting]
        if "prior" not in rows:
            rows["prior"] = prior_summary(args.out / rows[key]["pred"])
        report(results, args, cities, time.time() - t_start)  # partial tables survive an interruption
        r = rows[key]
        print(
            f"   {key} ({setting}, step {r['steps']}): "
            f"{json.dumps({k: round(v, 3) for k, v in r.items() if isinstance(v, float)})}",
            flush=True,
        )
        print(
            f"   {key} correction fit: {json.dumps({k: round(v, 3) for k, v in r['correction_fit'].items()})}; "
            + ", ".join(f"{g} gain {_pct(gain(r, k))}" for g, k in GAINS),
            flush=True,
        )

    if args.data_only:
        for setting in settings:
            train_set, test_set = prepare(setting)
            print(f"{setting}: training set {train_set}, test set {test_set}", flush=True)
        return 0
    # the main comparison in every setting first, round-robin by chunk so that every (model, seed) has the
    # same progress; then the ablations (an interrupted invocation keeps the former)
    main_blind = tuple(b for b in args.blind.split(",") if b)
    for setting in settings:
        train_set, test_set = prepare(setting)
        steps = args.steps if setting == "fine" or args.reloc_steps is None else args.reloc_steps
        rows = results.setdefault(setting, {})
        for stop in chunk_stops(steps, args.eval_every):
            for seed in seeds:
                for m in models:
                    if f"{m}-{setting}" in FAILURES:
                        continue
                    key = row_key(m, seed)
                    try:
                        row = advance(
                            m,
                            setting,
                            train_set,
                            test_set,
                            steps,
                            stop,
                            steps,
                            args.out,
                            seed,
                            main_blind,
                            rows.get(key),
                            args.force_eval,
                        )
                    except subprocess.CalledProcessError as e:
                        _failed(m, setting, seed, stop, e)
                        continue
                    if row is not None:
                        rows[key] = row
                        done(setting, key)
    if not args.no_ablations:
        blind = tuple(b for b in args.ablation_blind.split(",") if b)
        for setting in (s for s in args.ablation_settings.split(",") if s in settings):
            train_set, test_set = prepare(setting)
            steps = args.steps if setting == "fine" or args.reloc_steps is None else args.reloc_steps
            rows = results.setdefault(setting, {})
            for a in (a for group in ABLATIONS.values() for a in group):
                key = row_key(a, seeds[0])
                try:
                    rows[key] = train_and_evaluate(
                        a,
                        setting,
                        train_set,
                        test_set,
                        steps,
                        args.ablation_eval_every,
                        args.out,
                        rows.get(key),
                        args.ablation_steps,
                        blind,
                        seeds[0],
                        args.force_eval,
                    )
                except subprocess.CalledProcessError as e:
                    _failed(a, setting, seeds[0], args.ablation_steps or steps, e)
                    continue
                done(setting, key)
    print(report(results, args, cities, time.time() - t_start))
    return 1 if FAILURES else 0


if __name__ == "__main__":
    sys.exit(main())
