"""σ calibration: per-DoF scales (and an additive floor) of a model's σ, fitted on validation frames.

A model's σ (x, y, yaw in its crop frame) is often ranked well enough but scaled wrongly. A
calibration maps it to σ' = √((s·σ)² + f²) per DoF, with the scale s and the floor f (m, m, rad)
fitted so that 68.3 % of the validation errors lie within 1σ' and 95.4 % within 2σ' (a Gaussian's
coverage): for each candidate floor the scale that gives 68.3 % within 1σ' is found by bisection,
and the floor whose 2σ' coverage is nearest 95.4 % is kept — the floor 0 unless another is better
by more than two points (a floor helps a model whose σ collapses on confident frames).

Fitted alongside, for the tracking filter (:mod:`uvilar.tracking.run`), per DoF:

* ``autocorrelation`` — the lag-1 autocorrelation ρ of the normalized errors e/σ' between
  consecutive frames of one drive (the measurement-noise inflation (1 + ρ)/(1 − ρ));
* ``echo_gain`` c and ``echo_scale`` — the least-squares gain of the prediction on the true offset
  from the crop centre (prediction ≈ c · truth + ε, both in the crop frame: c = 1 finds the truth,
  c = 0 returns the crop centre whatever the truth) and RMS(ε / σ'), so that a filter can take the
  prediction as a measurement of the truth that is independent of where the crop was cut.

The calibration is a small JSON file (:data:`FORMAT`) beside the checkpoint
(``CKPT.calibration.json``, :func:`default_path`) — never inside it: checkpoints and their release
checksums stay as they are. It records the sha256 of the model file it was fitted for; applying it
to another model is refused (:func:`check_model`).
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uvilar.errors import UvilarError
from uvilar.geometry import wrap_angle
from uvilar.io import file_sha256, parse_json, read_input_text, short, write_text_atomic

FORMAT = "uvilar-calibration/1"
SUFFIX = ".calibration.json"
DOFS = ("x", "y", "yaw")
TARGET_1SIGMA, TARGET_2SIGMA = 0.6827, 0.9545
FLOOR_GAIN = 0.02  # a floor is kept only when it brings the 2σ coverage this much nearer its target


def _triple(value: Any, what: str, positive: bool | None) -> tuple[float, float, float]:
    """Three finite numbers (> 0 for ``positive``, ≥ 0 for False, any sign for None) or a UvilarError."""
    try:
        v = [float(x) for x in value]
    except (TypeError, ValueError):
        raise UvilarError(
            f"calibration {what} {short(value)} is not 3 numbers; fit it again with `uvilar calibrate`"
        ) from None
    ok = len(v) == 3 and all(math.isfinite(x) and (positive is None or (x > 0 if positive else x >= 0)) for x in v)
    if not ok:
        bound = "" if positive is None else "> 0" if positive else "≥ 0"
        raise UvilarError(f"calibration {what} {short(value)} must be 3 finite numbers {bound}; fit it again")
    return v[0], v[1], v[2]


@dataclass(frozen=True)
class Calibration:
    """A fitted σ calibration (module docstring); ``path``: the file it was read from, if any."""

    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    floor: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, m, rad
    autocorrelation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    echo_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    echo_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    model_sha256: str = ""
    model: str = ""
    data: str = ""
    split: str = ""
    num_frames: int = 0
    coverage_before: dict[str, float] = field(default_factory=dict)
    coverage_after: dict[str, float] = field(default_factory=dict)
    created: str = ""
    path: str | None = None

    def apply(self, sigma: ArrayLike) -> NDArray[np.float64]:
        """σ [..., 3] (x m, y m, yaw rad; crop frame) → the calibrated σ' = √((s·σ)² + f²)."""
        s = np.asarray(sigma, dtype=np.float64)
        out: NDArray[np.float64] = np.sqrt((s * np.asarray(self.scale)) ** 2 + np.asarray(self.floor) ** 2)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "model": self.model,
            "model_sha256": self.model_sha256,
            "data": self.data,
            "split": self.split,
            "num_frames": self.num_frames,
            "dofs": list(DOFS),
            "scale": list(self.scale),
            "floor": list(self.floor),
            "autocorrelation": list(self.autocorrelation),
            "echo_gain": list(self.echo_gain),
            "echo_scale": list(self.echo_scale),
            "coverage_before": self.coverage_before,
            "coverage_after": self.coverage_after,
            "created": self.created,
        }

    @classmethod
    def from_dict(cls, d: Any, path: str | None = None) -> Calibration:
        """A calibration from its JSON object; a UvilarError (one line) for anything else."""
        where = path or "the calibration"
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            got = d.get("format") if isinstance(d, dict) else type(d).__name__
            raise UvilarError(
                f"{where} is not a σ calibration ({FORMAT}, got {short(got)}); make one with `uvilar calibrate`"
            )
        sha = d.get("model_sha256")
        if not isinstance(sha, str) or len(sha) != 64:
            raise UvilarError(f"{where} does not record the sha256 of its model; fit it again with `uvilar calibrate`")
        rho = _triple(d.get("autocorrelation", (0, 0, 0)), "autocorrelation", positive=None)
        return cls(
            scale=_triple(d.get("scale"), "scale", positive=True),
            floor=_triple(d.get("floor"), "floor", positive=False),
            autocorrelation=(min(rho[0], 0.95), min(rho[1], 0.95), min(rho[2], 0.95)),
            echo_gain=_triple(d.get("echo_gain", (1, 1, 1)), "echo_gain", positive=False),
            echo_scale=_triple(d.get("echo_scale", (1, 1, 1)), "echo_scale", positive=True),
            model_sha256=sha,
            model=str(d.get("model", "")),
            data=str(d.get("data", "")),
            split=str(d.get("split", "")),
            num_frames=int(d.get("num_frames", 0)),
            coverage_before=dict(d.get("coverage_before") or {}),
            coverage_after=dict(d.get("coverage_after") or {}),
            created=str(d.get("created", "")),
            path=path,
        )

    def describe(self) -> dict[str, Any]:
        """What a prediction folder's meta records of the calibration applied."""
        return {
            "path": self.path,
            "model_sha256": self.model_sha256,
            "data": self.data,
            "split": self.split,
            "scale": list(self.scale),
            "floor": list(self.floor),
        }


def default_path(checkpoint: str | Path) -> Path:
    """Where a checkpoint's calibration lives: ``CKPT.calibration.json`` beside it."""
    p = Path(checkpoint)
    return p.with_name(p.name + SUFFIX)


def read_calibration(path: str | Path) -> Calibration:
    """Read a calibration file (a regular file of a bounded size, a JSON object of :data:`FORMAT`)."""
    text = read_input_text(path, "json", "calibration")
    return Calibration.from_dict(parse_json(text, str(path), "fit it again with `uvilar calibrate`"), str(path))


def model_sha256(source: str | Path) -> str:
    """The sha256 of a model file: a checkpoint (``release:NAME`` resolved and verified) or an export."""
    from uvilar.release import resolve_checkpoint

    return file_sha256(resolve_checkpoint(source))


def check_model(cal: Calibration, sha256: str, source: str, also: Sequence[str] = ()) -> None:
    """Refuse ``cal`` unless it was fitted for the model file whose sha256 is ``sha256`` (or one of
    ``also``: the checkpoint an export was made from)."""
    if cal.model_sha256 != sha256 and cal.model_sha256 not in also:
        raise UvilarError(
            f"calibration {cal.path or ''} was fitted for another model ({short(cal.model)}, sha256 "
            f"{cal.model_sha256[:12]}…), not {short(source)} (sha256 {sha256[:12]}…); fit one for it with "
            "`uvilar calibrate`"
        )


def _errors_and_sigma(rows: Sequence[Mapping[str, Any]]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(signed error [N, 3] prediction − truth, σ [N, 3]) in the crop frame of prediction rows."""
    pred = np.array([r["pose_in_crop"] for r in rows], dtype=np.float64).reshape(-1, 3)
    gt = np.array([r["gt_pose_in_crop"] for r in rows], dtype=np.float64).reshape(-1, 3)
    e = pred - gt
    e[:, 2] = wrap_angle(e[:, 2])
    return e, np.array([r["sigma"] for r in rows], dtype=np.float64).reshape(-1, 3)


def coverage(abs_error: ArrayLike, sigma: ArrayLike) -> dict[str, float]:
    """Per DoF the fraction of |error| strictly within 1σ and 2σ: keys ``x@1σ``, ``x@2σ``, …
    (a calibrated Gaussian σ: 0.683 and 0.954)."""
    e = np.abs(np.asarray(abs_error, dtype=np.float64)).reshape(-1, 3)
    s = np.asarray(sigma, dtype=np.float64).reshape(-1, 3)
    out: dict[str, float] = {}
    for j, name in enumerate(DOFS):
        for k in (1, 2):
            out[f"{name}@{k}σ"] = float(np.mean(e[:, j] < k * s[:, j])) if e.size else float("nan")
    return out


def _cover(e: NDArray[np.float64], s: NDArray[np.float64], scale: float, floor: float, k: float) -> float:
    return float(np.mean(e < k * np.sqrt((scale * s) ** 2 + floor**2)))


def fit_dof(abs_error: ArrayLike, sigma: ArrayLike) -> tuple[float, float]:
    """(scale, floor) of one DoF (module docstring) from |errors| [N] and σ [N] (> 0)."""
    e = np.abs(np.asarray(abs_error, dtype=np.float64)).ravel()
    s = np.maximum(np.asarray(sigma, dtype=np.float64).ravel(), 1e-9)
    if e.size < 4:
        raise UvilarError(f"a σ calibration needs at least 4 frames with ground truth, got {e.size}")
    candidates = [0.0, *np.quantile(e, np.linspace(0.05, 0.5, 10)).tolist()]
    best: tuple[float, float, float] | None = None  # (loss, scale, floor)
    for f in candidates:
        if _cover(e, s, 1e-6, f, 1.0) >= TARGET_1SIGMA:  # the floor alone covers too much
            continue
        lo, hi = 1e-6, 1e6
        for _ in range(100):  # coverage rises with the scale: bisection in log space
            mid = math.sqrt(lo * hi)
            if _cover(e, s, mid, f, 1.0) < TARGET_1SIGMA:
                lo = mid
            else:
                hi = mid
        loss = abs(_cover(e, s, hi, f, 2.0) - TARGET_2SIGMA)
        if f > 0 and best is not None and best[2] == 0.0 and loss > best[0] - FLOOR_GAIN:
            continue  # a floor must earn its place
        if best is None or loss < best[0] or (best[2] == 0.0 and f > 0):
            best = (loss, hi, f)
    assert best is not None
    return best[1], best[2]


def _lag1(values: NDArray[np.float64], groups: Sequence[Sequence[int]]) -> float:
    """Lag-1 autocorrelation of ``values`` [N] over consecutive members of each group (time order)."""
    a, b = [], []
    for g in groups:
        for i, j in itertools.pairwise(g):
            a.append(values[i])
            b.append(values[j])
    if len(a) < 3:
        return 0.0
    x, y = np.asarray(a), np.asarray(b)
    denom = math.sqrt(float(x @ x) * float(y @ y))  # normalized errors: mean 0 by construction
    return float(np.clip(x @ y / denom, -0.95, 0.95)) if denom > 0 else 0.0


def fit_calibration(
    rows: Sequence[Mapping[str, Any]], drives: Mapping[str, tuple[str, float]] | None = None
) -> dict[str, Any]:
    """The calibration fields of prediction rows with ground truth (``pose_in_crop``,
    ``gt_pose_in_crop``, ``sigma``): scale, floor, coverage before / after, autocorrelation (over
    consecutive frames of one drive: ``drives`` maps frame id → (drive, timestamp)), echo gain and
    scale; see the module docstring."""
    rows = [r for r in rows if r.get("gt_pose_in_crop") is not None]
    e, s = _errors_and_sigma(rows)
    if len(rows) < 4:
        raise UvilarError(f"a σ calibration needs at least 4 frames with ground truth, got {len(rows)}")
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(s))):
        raise UvilarError("some predictions have a non-finite pose or σ; a σ calibration needs finite ones")
    fitted = [fit_dof(np.abs(e[:, j]), s[:, j]) for j in range(3)]
    cal = Calibration(scale=tuple(f[0] for f in fitted), floor=tuple(f[1] for f in fitted))  # type: ignore[arg-type]
    s2 = cal.apply(s)
    groups_by: dict[str, list[tuple[float, int]]] = defaultdict(list)
    for i, r in enumerate(rows):
        drive, t = (drives or {}).get(r["frame_id"], (r["frame_id"], 0.0))
        groups_by[drive].append((t, i))
    groups = [[i for _, i in sorted(g)] for g in groups_by.values()]
    z = e / s2
    rho = [_lag1(z[:, j], groups) for j in range(3)]
    pred = np.array([r["pose_in_crop"] for r in rows], dtype=np.float64)
    gt = np.array([r["gt_pose_in_crop"] for r in rows], dtype=np.float64)
    gain, escale = [], []
    for j in range(3):
        g2 = float(gt[:, j] @ gt[:, j])
        c = float(pred[:, j] @ gt[:, j]) / g2 if g2 > 0 else 1.0
        c = float(np.clip(c, 0.0, 1.0))
        resid = pred[:, j] - c * gt[:, j]
        if j == 2:
            resid = wrap_angle(resid)
        gain.append(c)
        escale.append(max(float(np.sqrt(np.mean((resid / s2[:, j]) ** 2))), 1e-3))
    return {
        "scale": list(cal.scale),
        "floor": list(cal.floor),
        "autocorrelation": rho,
        "echo_gain": gain,
        "echo_scale": escale,
        "num_frames": len(rows),
        "coverage_before": coverage(e, s),
        "coverage_after": coverage(e, s2),
    }


def run_calibration(
    checkpoint: str | Path | None,
    data: str | Path,
    split: str,
    out: str | Path | None,
    *,
    device: str = "cpu",
    batch_size: int = 4,
    quiet: bool = False,
    stores: Mapping[str, str | Path] | None = None,
    data_root: str | Path | None = None,
    runtime: str = "torch",
    model_path: str | Path | None = None,
) -> tuple[Path, Calibration]:
    """``uvilar calibrate``: predict ``split`` of ``data`` with the model (as ``uvilar infer`` would,
    uncalibrated), fit a calibration and write it to ``out`` (default ``CKPT.calibration.json``; a
    released checkpoint, read-only package data, needs ``out``); returns (path, calibration)."""
    from uvilar.engine.data import open_dataset
    from uvilar.engine.infer import check_data, load_inference_model, predict_dataset, recorded_data

    source = str(checkpoint if runtime == "torch" else model_path)
    if out is None:
        if source.startswith("release:"):
            raise UvilarError(
                f"{source} is read-only package data: give --out FILE for its calibration, e.g. "
                f"--out {source.split(':', 1)[1]}{SUFFIX}"
            )
        out = default_path(source)
    out = Path(out)
    if out.exists() and not out.is_file():
        raise UvilarError(f"--out {out} is not a file; give the path of the calibration JSON to write")
    model, info = load_inference_model(checkpoint, model_path, runtime, device)
    sha = model_sha256(source)
    dataset, collate = open_dataset(str(data), split, info["data_config"], stores=stores, data_root=data_root)
    check_data(model, info, dataset, collate, f"--data {data}")
    rows = predict_dataset(model, dataset, collate, batch_size=batch_size, device=device, quiet=quiet)
    samples = getattr(dataset, "samples", None) or []
    drives = {s.frame.frame_id: (s.frame.sequence, float(s.frame.timestamp_s)) for s in samples}
    fields = fit_calibration(rows, drives)
    d = {
        "format": FORMAT,
        "model": source,
        "model_sha256": sha,
        "data": recorded_data(data),
        "split": split,
        "dofs": list(DOFS),
        **fields,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    write_text_atomic(out, json.dumps(d, indent=1) + "\n")
    return out, Calibration.from_dict(d, str(out))


def calibrate_predictions(
    pred_dir: str | Path, out: str | Path | None, data: str | None = None
) -> tuple[Path, Calibration]:
    """``uvilar calibrate --pred PRED``: fit a calibration from an uncalibrated prediction folder of a
    validation split (``uvilar infer`` without a calibration), scored against the set's ground truth
    (``data``: where the set is now, default the one PRED records), never the rows' own; the model is
    the one PRED records (its file must be here, for its sha256)."""
    from uvilar.datasets.samples import read_sample_set
    from uvilar.engine.evaluate import check_rows, set_of
    from uvilar.engine.infer import read_predictions
    from uvilar.geometry import relative

    pred = Path(pred_dir)
    meta, rows = read_predictions(pred)
    if meta.get("calibration"):
        raise UvilarError(
            f"{pred} was predicted with a σ calibration already; fit on predictions made without one "
            "(`uvilar infer --calibration none`)"
        )
    if "tracking" in meta:
        raise UvilarError(f"{pred} is a tracking run (filtered poses); fit on `uvilar infer` predictions instead")
    source = str(meta.get("model") if meta.get("runtime") == "onnxruntime" else meta.get("checkpoint") or "")
    if not source:
        raise UvilarError(f"{pred / 'meta.json'} does not name its model; calibrate with --checkpoint CKPT --data SET")
    sha = meta.get("model_sha256")
    sha = sha if isinstance(sha, str) and len(sha) == 64 else model_sha256(source)
    spec, split, where = set_of(meta, pred, data)
    sset = read_sample_set(spec)
    samples = {s.frame.frame_id: s for s in sset.samples if s.split == split}
    truth = {fid: (s.frame.pose if s.frame.has_gt else None) for fid, s in samples.items()}
    check_rows(rows, pred / "predictions.jsonl", truth, f"split {split!r} of {short(spec)} (from {where})")
    scored = []
    for r in rows:
        gt = truth[r["frame_id"]]
        if gt is not None:
            scored.append({**r, "gt_pose_in_crop": relative(r["prior_pose"], gt).tolist()})
    drives = {fid: (s.frame.sequence, float(s.frame.timestamp_s)) for fid, s in samples.items()}
    fields = fit_calibration(scored, drives)
    if out is None:
        if source.startswith("release:"):
            raise UvilarError(f"{source} is read-only package data: give --out FILE for its calibration")
        out = default_path(source)
    d = {
        "format": FORMAT,
        "model": source,
        "model_sha256": sha,
        "data": spec,
        "split": split,
        "dofs": list(DOFS),
        **fields,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    write_text_atomic(out, json.dumps(d, indent=1) + "\n")
    return Path(out), Calibration.from_dict(d, str(out))


def resolve_calibration(
    calibration: str | Path | None, source: str | None, sha256: str, also: Sequence[str] = ()
) -> Calibration | None:
    """The calibration to apply: ``calibration`` (a file; refused in one line if fitted for another
    model), ``None`` / ``"none"`` for none, or ``"auto"``: ``CKPT.calibration.json`` beside the model
    ``source`` when it exists and was fitted for it (one stale for another model is skipped with a
    warning)."""
    import logging

    if calibration is None or str(calibration) == "none":
        return None
    if str(calibration) == "auto":
        if not source or source.startswith("release:"):
            return None
        candidate = default_path(source)
        if not candidate.is_file():
            return None
        cal = read_calibration(candidate)
        if cal.model_sha256 != sha256 and cal.model_sha256 not in also:
            logging.getLogger(__name__).warning(
                "%s was fitted for another model (sha256 %s…); not applied: fit it again with `uvilar calibrate`",
                candidate,
                cal.model_sha256[:12],
            )
            return None
        return cal
    cal = read_calibration(calibration)
    check_model(cal, sha256, source or "the model", also)
    return cal


def format_calibration(cal: Calibration) -> str:
    """Markdown: coverage before and after, scale and floor per DoF."""
    lines = [
        "| DoF | scale | floor | within 1σ before | after | within 2σ before | after | lag-1 ρ | echo gain |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for j, name in enumerate(DOFS):
        unit = "°" if name == "yaw" else " m"
        floor = math.degrees(cal.floor[j]) if name == "yaw" else cal.floor[j]
        b, a = cal.coverage_before, cal.coverage_after
        lines.append(
            f"| {name} | {cal.scale[j]:.3f} | {floor:.3f}{unit} | {100 * b.get(f'{name}@1σ', math.nan):.1f} % | "
            f"{100 * a.get(f'{name}@1σ', math.nan):.1f} % | {100 * b.get(f'{name}@2σ', math.nan):.1f} % | "
            f"{100 * a.get(f'{name}@2σ', math.nan):.1f} % | {cal.autocorrelation[j]:.2f} | {cal.echo_gain[j]:.2f} |"
        )
    return "\n".join(lines) + "\n"
