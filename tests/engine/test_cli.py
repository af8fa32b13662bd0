"""`uvilar train | infer | evaluate` end to end on a generated sample set (real store + set format)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from uvilar.cli.main import main

from uvilar.metrics import THRESHOLDS
from uvilar.sim.synthetic import SyntheticLocalizationDataset, export_sample_set


@pytest.fixture(scope="module")
def sample_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    ds = SyntheticLocalizationDataset(num_samples=6, image_hw=(32, 64), crop_size_m=32.0, seed=5)
    return export_sample_set(ds, tmp_path_factory.mktemp("synthetic"), {"train": range(4), "val": range(4, 6)})


def test_train_then_evaluate_a_sample_set(
    sample_set: Path, tiny_yaml: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--data",
                str(sample_set),
                "--config",
                str(tiny_yaml),
                "--out",
                str(run),
                "--max-steps",
                "3",
                "-q",
            ]
        )
        == 0
    )
    ckpt = run / "checkpoints" / "last.pt"
    assert ckpt.is_file()
    pred = tmp_path / "pred"
    assert (
        main(
            [
                "evaluate",
                "--checkpoint",
                str(ckpt),
                "--data",
                str(sample_set),
                "--split",
                "val",
                "--out",
                str(pred),
                "-q",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "lateral (m)" in out and "position (m)" in out and "2 frames" in out
    summary = json.loads((pred / "evaluation.json").read_text())["summary"]
    assert summary["num_frames"] == 2
    assert all(f"position_recall@{t:g}m" in summary for t in THRESHOLDS)
    assert (pred / "evaluation.md").read_text().startswith("**2 frames**")
    per_frame = (pred / "per_frame.csv").read_text().splitlines()
    assert len(per_frame) == 3 and per_frame[1].startswith("synthetic/00000")
    rows = [json.loads(x) for x in (pred / "predictions.jsonl").read_text().splitlines()]
    assert {"frame_id", "pose_world", "pose_in_crop", "sigma", "uncertainty", "time_ms", "gt_pose_world"} <= set(
        rows[0]
    )
    meta = json.loads((pred / "meta.json").read_text())
    assert meta["format"] == "uvilar-predictions/1" and meta["num_frames"] == 2

    # an existing PRED is never overwritten without --force
    assert main(["infer", "--checkpoint", str(ckpt), "--data", str(sample_set), "--out", str(pred), "-q"]) == 1
    assert "already exists" in capsys.readouterr().err
    assert (
        main(
            [
                "infer",
                "--checkpoint",
                str(ckpt),
                "--data",
                str(sample_set),
                "--out",
                str(pred),
                "--force",
                "--figures",
                "1",
                "-q",
            ]
        )
        == 0
    )
    assert len(list((pred / "figures").glob("*.png"))) == 1
    assert main(["evaluate", str(pred)]) == 0
    assert (pred / "drive.png").is_file()
    assert meta["data"] == str(sample_set.resolve())  # recorded absolute: PRED evaluates from anywhere

    # the set moved: PRED is scored against its ground truth where it is now (--data), and only there
    moved = tmp_path / "moved-set"
    shutil.copytree(sample_set, moved)
    meta["data"] = str(tmp_path / "gone")
    (pred / "meta.json").write_text(json.dumps(meta))
    assert main(["evaluate", str(pred)]) == 1
    capsys.readouterr()
    assert main(["evaluate", str(pred), "--data", str(moved)]) == 0
    assert json.loads((pred / "evaluation.json").read_text())["summary"]["num_frames"] == 2


def test_train_on_synthetic_data_spec(tiny_yaml: Path, tmp_path: Path) -> None:
    assert (
        main(
            [
                "train",
                "--data",
                "synthetic:2",
                "--config",
                str(tiny_yaml),
                "--out",
                str(tmp_path / "r"),
                "--max-steps",
                "1",
                "--no-val",
                "-q",
            ]
        )
        == 0
    )


def test_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate"]) == 2
    assert "give PRED" in capsys.readouterr().err
    assert (
        main(
            ["infer", "--checkpoint", str(tmp_path / "none.pt"), "--data", "synthetic:1", "--out", str(tmp_path / "p")]
        )
        == 1
    )
    assert "not found" in capsys.readouterr().err
    assert main(["train", "--data", "synthetic:x", "--out", str(tmp_path / "r")]) == 2


def test_a_misspelt_model_name_is_one_line_naming_the_installed_models(
    tiny_yaml: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import yaml

    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**yaml.safe_load(tiny_yaml.read_text()), "model": {"name": "uvilr"}}))
    for args in (["--config", str(bad)], ["--config", str(tiny_yaml), "--set", "model.name=uvilr"]):
        rc = main(["train", "--data", "synthetic:2", *args, "--out", str(tmp_path / "r"), "--max-steps", "1", "-q"])
        err = capsys.readouterr().err
        assert rc != 0 and "Traceback" not in err and err.count("\n") == 1, err
        assert err.startswith("uvilar: error: unknown model 'uvilr'; installed models: ") and "uvilar" in err
        assert "template-matching" in err and "`uvilar models list`" in err
        assert not (tmp_path / "r" / "checkpoints").exists()
