"""σ calibration: the fit gives the coverage a Gaussian σ has, the file is bound to its model, and
infer / track apply it (the released demo weights on the release check subset)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from uvilar.calibration import (
    Calibration,
    calibrate_predictions,
    coverage,
    fit_calibration,
    fit_dof,
    read_calibration,
    resolve_calibration,
)
from uvilar.errors import UvilarError


def _rows(rng: np.random.Generator, n: int, true_over_reported: tuple[float, float, float]) -> list[dict]:
    """Prediction rows whose errors are Gaussian with σ_true = factor · σ_reported, σ varying per frame."""
    rows = []
    for i in range(n):
        sigma = rng.uniform(0.2, 1.0, 3) * np.array([1.0, 0.5, math.radians(1.0)])
        e = rng.normal(0.0, sigma * np.asarray(true_over_reported))
        gt = rng.uniform(-2, 2, 3) * np.array([1, 1, math.radians(1)])
        rows.append(
            {
                "frame_id": f"f{i:04d}",
                "pose_in_crop": (gt + e).tolist(),
                "gt_pose_in_crop": gt.tolist(),
                "sigma": sigma.tolist(),
            }
        )
    return rows


def test_a_fitted_scale_gives_a_gaussians_coverage_on_frames_it_has_not_seen() -> None:
    rng = np.random.default_rng(0)
    fields = fit_calibration(_rows(rng, 600, (2.0, 0.5, 1.0)))
    np.testing.assert_allclose(fields["scale"], [2.0, 0.5, 1.0], rtol=0.12)
    assert fields["floor"] == [0.0, 0.0, 0.0]  # a pure scale error needs no floor
    held_out = _rows(rng, 2000, (2.0, 0.5, 1.0))
    cal = Calibration(scale=tuple(fields["scale"]), floor=tuple(fields["floor"]), model_sha256="0" * 64)
    e = np.array([np.subtract(r["pose_in_crop"], r["gt_pose_in_crop"]) for r in held_out])
    before = coverage(e, np.array([r["sigma"] for r in held_out]))
    after = coverage(e, cal.apply([r["sigma"] for r in held_out]))
    assert before["x@1σ"] < 0.45 and before["y@1σ"] > 0.9  # over- and under-confident
    for dof in ("x", "y", "yaw"):
        assert after[f"{dof}@1σ"] == pytest.approx(0.683, abs=0.04)
        assert after[f"{dof}@2σ"] == pytest.approx(0.954, abs=0.03)


def test_a_floor_is_fitted_when_the_sigma_collapses_on_confident_frames() -> None:
    rng = np.random.default_rng(1)
    sigma = np.where(rng.uniform(size=3000) < 0.5, 0.01, 1.0)  # half the frames claim 1 cm
    err = rng.normal(0.0, np.sqrt(sigma**2 + 0.3**2))  # but every frame has 0.3 m on top
    scale, floor = fit_dof(np.abs(err), sigma)
    assert floor > 0.1
    s2 = np.sqrt((scale * sigma) ** 2 + floor**2)
    assert np.mean(np.abs(err) < s2) == pytest.approx(0.683, abs=0.02)
    assert np.mean(np.abs(err) < 2 * s2) == pytest.approx(0.954, abs=0.02)


def test_lag1_autocorrelation_is_measured_within_drives() -> None:
    rng = np.random.default_rng(2)
    rows, drives = [], {}
    for d in range(20):
        e = 0.0
        for k in range(30):
            e = 0.8 * e + rng.normal(0.0, 0.6)  # an AR(1) error with ρ = 0.8 along x
            fid = f"d{d}-{k}"
            rows.append({"frame_id": fid, "pose_in_crop": [e, 0.0, 0.0], "gt_pose_in_crop": [0.0, 0.0, 0.0]})
            rows[-1]["sigma"] = [1.0, 0.1, 0.01]
            rows[-1]["pose_in_crop"][1] = float(rng.normal(0.0, 0.1))
            rows[-1]["pose_in_crop"][2] = float(rng.normal(0.0, 0.01))
            drives[fid] = (f"d{d}", float(k))
    fields = fit_calibration(rows, drives)
    assert fields["autocorrelation"][0] == pytest.approx(0.8, abs=0.08)
    assert abs(fields["autocorrelation"][1]) < 0.15


def test_a_calibration_file_is_refused_for_another_model_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "m.calibration.json"
    cal = Calibration(scale=(1.5, 0.5, 1.0), model_sha256="a" * 64, model="release:uvilar-demo")
    path.write_text(json.dumps(cal.to_dict()))
    assert read_calibration(path).scale == (1.5, 0.5, 1.0)
    with pytest.raises(UvilarError, match="fitted for another model") as err:
        resolve_calibration(path, "other.pt", "b" * 64)
    assert "\n" not in str(err.value)
    assert resolve_calibration(path, "other.pt", "a" * 64) is not None
    assert resolve_calibration("none", "other.pt", "b" * 64) is None
    for bad in ({"format": "x"}, {**cal.to_dict(), "scale": [1, -1, 1]}, {**cal.to_dict(), "model_sha256": 3}):
        path.write_text(json.dumps(bad))
        with pytest.raises(UvilarError, match="calibrat"):
            read_calibration(path)
    path.write_text("{not json")
    with pytest.raises(UvilarError):
        read_calibration(path)


def test_calibrate_infer_and_track_with_the_released_model(release_check_set: Path, tmp_path: Path) -> None:
    """`uvilar calibrate` writes a calibration for release:baseline-demo (never beside the read-only
    release), `infer` and `track` apply it and say so, and one fitted for the other model is refused."""
    from uvilar.cli.main import main

    cal = tmp_path / "baseline.calibration.json"
    args = ["--data", str(release_check_set), "--split", "test"]
    assert main(["calibrate", "--checkpoint", "release:baseline-demo", *args, "-q"]) == 1  # needs --out
    assert main(["calibrate", "--checkpoint", "release:baseline-demo", *args, "--out", str(cal), "-q"]) == 0
    fitted = read_calibration(cal)
    assert fitted.num_frames == 16 and fitted.coverage_after["y@1σ"] == pytest.approx(0.683, abs=0.07)
    track = tmp_path / "track"
    argv = ["track", "--checkpoint", "release:baseline-demo", *args, "--out", str(track), "--figures", "0"]
    assert main([*argv, "--calibration", str(cal), "--start", "reloc", "--correlation", "echo", "-q"]) == 0
    meta = json.loads((track / "meta.json").read_text())
    assert meta["calibration"]["path"] == str(cal) and meta["tracking"]["correlation"] == "echo"
    rows = [json.loads(x) for x in (track / "predictions.jsonl").read_text().splitlines()]
    firsts = [r for r in rows if r["step"] == 0]
    assert len(firsts) == 2 and all(r["status"] == "relocalized" for r in firsts)  # a ±30 m start: relocalized
    summary = json.loads((track / "tracking.json").read_text())
    assert summary["overall"]["relocalizations"] >= 2 and summary["overall"]["drives_lost_for_good"] == 0
    assert all("recovery_s" in d and "lost_fraction" in d for d in summary["drives"].values())
    # the other model's calibration: refused in one line before any work, nothing written
    from uvilar.engine.infer import run_infer

    pred = tmp_path / "pred"
    with pytest.raises(UvilarError, match="fitted for another model") as err:
        run_infer("release:uvilar-demo", str(release_check_set), "test", pred, quiet=True, calibration=cal)
    assert "\n" not in str(err.value) and not pred.exists()
    # `uvilar infer --calibration` applies it and records it; a calibrated PRED is not fitted again
    assert (
        main(
            [
                "infer",
                "--checkpoint",
                "release:baseline-demo",
                *args,
                "--out",
                str(pred),
                "--calibration",
                str(cal),
                "-q",
            ]
        )
        == 0
    )
    meta = json.loads((pred / "meta.json").read_text())
    assert meta["calibration"]["scale"] == list(fitted.scale)
    row = json.loads((pred / "predictions.jsonl").read_text().splitlines()[0])
    np.testing.assert_allclose(row["sigma"], fitted.apply(row["sigma_uncalibrated"]))
    with pytest.raises(UvilarError, match="calibration already"):
        calibrate_predictions(pred, tmp_path / "again.json")

    # `uvilar evaluate PRED` reports the calibrated σ's coverage; `--calibration none` on a checkpoint: the raw σ
    assert main(["evaluate", str(pred), "-q"]) == 0
    raw = tmp_path / "raw"
    assert (
        main(
            [
                "evaluate",
                "--checkpoint",
                "release:baseline-demo",
                *args,
                "--out",
                str(raw),
                "--calibration",
                "none",
                "-q",
            ]
        )
        == 0
    )
    assert json.loads((pred / "evaluation.json").read_text())["summary"]["calibration"]["path"] == str(cal)
    assert json.loads((raw / "evaluation.json").read_text())["summary"]["calibration"] is None
