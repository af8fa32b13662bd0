"""`uvilar datasets simulate` over a real OSM store: format, determinism, loader, CLI, end to end."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from uvilar.cli.main import main

from uvilar.datasets.loader import LocalizationDataset
from uvilar.datasets.samples import read_sample_set
from uvilar.errors import UvilarError
from uvilar.maps.store import open_store
from uvilar.report import write_report
from uvilar.sim.simulate import SimulateConfig, parse_split_fractions, simulate, split_of_drives
from uvilar.sim.world import WorldConfig

SMALL = SimulateConfig(
    drives=3,
    frames_per_drive=3,
    image_scale=0.12,
    crop_size_m=40.0,
    split_fractions={"train": 1, "val": 1, "test": 1},
    world=WorldConfig(margin_m=40.0),
)


def _digest(set_dir: Path) -> tuple[str, list[str]]:
    lines = (set_dir / "samples.jsonl").read_text()
    images = sorted((set_dir / "images").rglob("*.jpg"))
    return lines, [hashlib.sha256(p.read_bytes()).hexdigest() for p in images]


@pytest.fixture(scope="module")
def sim_set(berlin_store: Path, data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate(berlin_store, tmp_path_factory.mktemp("sim") / "set", SMALL, calib_root=data_dir, quiet=True)


def test_the_set_has_the_sample_set_format_and_round_trips_through_the_loader(sim_set: Path) -> None:
    ss = read_sample_set(sim_set)
    assert ss.manifest["source"]["kind"] == "sim" and ss.splits == {"test": 3, "train": 3, "val": 3}
    assert ss.manifest["noise"]["name"] == "fine" and ss.search_radius_m == 2.0
    assert not any(sim_set.parent.glob(".set*")), "no staging folders are left behind"
    for s in ss.samples:
        offset = s.prior_pose - s.frame.pose
        assert np.abs(offset[:2]).max() <= 2.0 * np.sqrt(2) and abs(offset[2]) <= np.deg2rad(2.0) + 1e-9
        assert ss.image_path(s.frame.cameras[0]).is_file()
    ds = LocalizationDataset(sim_set, split="train", image_size=(32, 64), map_resolution_m=0.5)
    item = ds[0]
    assert item["images"].shape == (1, 3, 32, 64)
    assert float(item["images"].std()) > 0.1  # a real picture, not a blank
    # every ground-truth pose is on the map's road (the car keeps its lane)
    store = open_store(ss.stores["default"])
    road = store.class_index("road")
    for s in ss.samples:
        x, y, yaw = s.frame.pose
        assert store.crop(x, y, yaw, 1.0)[road].max() > 0


def test_the_same_seed_gives_the_same_set_and_another_seed_another(
    sim_set: Path, berlin_store: Path, data_dir: Path, tmp_path: Path
) -> None:
    again = simulate(berlin_store, tmp_path / "again", SMALL, calib_root=data_dir, quiet=True, workers=2)
    assert _digest(again) == _digest(sim_set)  # bit-identical, with or without worker processes
    other = simulate(berlin_store, tmp_path / "other", replace(SMALL, seed=1), calib_root=data_dir, quiet=True)
    assert _digest(other)[1] != _digest(sim_set)[1]


def test_drives_are_split_by_fraction_and_every_split_gets_one() -> None:
    assert split_of_drives(10, {"train": 0.8, "val": 0.1, "test": 0.1}) == ["train"] * 8 + ["val", "test"]
    assert split_of_drives(3, {"train": 0.9, "test": 0.1}) == ["train", "train", "test"]
    assert parse_split_fractions("train=0.7,test=0.3") == {"train": 0.7, "test": 0.3}
    with pytest.raises(UvilarError, match="split-fractions"):
        parse_split_fractions("train:0.7")


def test_cli_writes_a_six_camera_set_and_reports_bad_input(
    berlin_store: Path, data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ns"
    args = [
        "datasets",
        "simulate",
        "--store",
        str(berlin_store),
        "--out",
        str(out),
        "--drives",
        "1",
        "--frames-per-drive",
        "2",
        "--rig",
        "nuscenes",
        "--image-scale",
        "0.05",
        "--noise",
        "reloc",
        "--split-fractions",
        "test=1",
        "--calib-root",
        str(data_dir),
        "--quiet",
    ]
    assert main(args) == 0
    assert "2 samples in 1 drives" in capsys.readouterr().out
    ss = read_sample_set(out)
    cams = ss.samples[0].frame.cameras
    assert len(cams) == 6 and cams[0].name == "CAM_FRONT"
    assert ss.search_radius_m == 30.0
    assert main(args) == 1 and "already exists" in capsys.readouterr().err
    assert main([*args[:-1], "--rig", "fisheye", "--overwrite"]) == 1
    assert "unknown rig 'fisheye'" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--calib-root", str(tmp_path)]) == 1
    assert "calibration" in capsys.readouterr().err


def test_simulate_train_evaluate_end_to_end(
    sim_set: Path, tmp_path: Path, tiny_run_config: Callable[..., dict[str, Any]]
) -> None:
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(tiny_run_config()))
    run, pred = tmp_path / "run", tmp_path / "pred"
    assert (
        main(
            [
                "train",
                "--data",
                str(sim_set),
                "--config",
                str(cfg),
                "--out",
                str(run),
                "--max-steps",
                "2",
                "--no-val",
                "-q",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "evaluate",
                "--checkpoint",
                str(run / "checkpoints" / "last.pt"),
                "--data",
                str(sim_set),
                "--split",
                "test",
                "--out",
                str(pred),
                "-q",
            ]
        )
        == 0
    )
    summary = json.loads((pred / "evaluation.json").read_text())["summary"]
    assert summary["num_frames"] == 3 and np.isfinite(summary["lateral_m_mae"])
    assert len((pred / "per_frame.csv").read_text().splitlines()) == 4
    # the demo's report over the same predictions: side-by-side tables and the three figures
    report = write_report(tmp_path / "report", sim_set, {"U-ViLAR": pred, "again": pred})
    text = report.read_text()
    assert "| metric | U-ViLAR | again |" in text and "| lateral R@1 m (%) |" in text
    assert "Spearman" in text and all(
        (report.parent / f).stat().st_size > 1000 for f in ("map.png", "frames.png", "drive.png")
    )


def test_simulated_sets_carry_odometry_close_to_the_true_motion(sim_set: Path) -> None:
    from uvilar.geometry import relative

    ss = read_sample_set(sim_set)
    assert ss.has_odometry and ss.manifest["odometry"]["sources"]["poses"] == 3
    for s in ss.samples:
        k = int(s.frame.frame_id.rsplit("/", 1)[1])
        if k == 0:
            assert s.odometry is None
            continue
        prev = next(p for p in ss.samples if p.frame.frame_id == s.frame.frame_id[:-5] + f"{k - 1:05d}")
        true = relative(prev.frame.pose, s.frame.pose)
        assert np.abs(s.odometry[:2] - true[:2]).max() < 0.5 and abs(s.odometry[2] - true[2]) < 0.02
        assert s.odometry[3] == pytest.approx(s.frame.timestamp_s - prev.frame.timestamp_s)


def test_track_runs_a_drive_in_closed_loop_and_evaluate_scores_it(
    sim_set: Path, tmp_path: Path, tiny_run_config: Callable[..., dict[str, Any]]
) -> None:
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(tiny_run_config()))
    run, track = tmp_path / "run", tmp_path / "track"
    assert (
        main(
            [
                "train",
                "--data",
                str(sim_set),
                "--config",
                str(cfg),
                "--out",
                str(run),
                "--max-steps",
                "1",
                "--no-val",
                "-q",
            ]
        )
        == 0
    )
    ckpt = str(run / "checkpoints" / "last.pt")
    assert (
        main(
            [
                "track",
                "--checkpoint",
                ckpt,
                "--data",
                str(sim_set),
                "--split",
                "test",
                "--out",
                str(track),
                "--figures",
                "1",
                "-q",
            ]
        )
        == 0
    )
    rows = [json.loads(x) for x in (track / "predictions.jsonl").read_text().splitlines()]
    ss = read_sample_set(sim_set)
    test = sorted((s for s in ss.samples if s.split == "test"), key=lambda s: s.frame.timestamp_s)
    assert [r["frame_id"] for r in rows] == [s.frame.frame_id for s in test]
    # closed loop: the first crop is centred on the recorded GNSS prior, the next ones on the filter's
    # prediction (the previous estimate moved by the odometry), not on the recorded priors
    assert rows[0]["prior_pose"] == test[0].prior_pose.tolist()
    from uvilar.geometry import compose

    for k in (1, 2):
        assert np.allclose(rows[k]["prior_pose"], compose(rows[k - 1]["pose_world"], test[k].odometry[:3]))
        assert not np.allclose(rows[k]["prior_pose"], test[k].prior_pose)
    assert (track / "tracking.md").is_file() and any((track / "figures").glob("drive_*.png"))
    assert main(["evaluate", str(track)]) == 0
    summary = json.loads((track / "evaluation.json").read_text())["summary"]
    assert summary["num_frames"] == 3 and 0 <= summary["tracking"]["lost_fraction"] <= 1
    assert summary["tracking"]["nees_mean"] > 0
    # the demo report's tracking section: a row per run and the first drive's figure beside the report
    from uvilar.report import tracking_section

    report_dir = tmp_path / "report"
    report_dir.mkdir()
    lines = tracking_section({"U-ViLAR + EKF": track}, report_dir)
    assert any(line.startswith("| U-ViLAR + EKF | sigma, closed loop |") for line in lines)
    assert (report_dir / "track-U_ViLAR___EKF.png").stat().st_size > 1000
    # open loop keeps the recorded priors; --force is needed to replace a run
    assert (
        main(
            [
                "track",
                "--checkpoint",
                ckpt,
                "--data",
                str(sim_set),
                "--split",
                "test",
                "--out",
                str(track),
                "--loop",
                "open",
                "--mode",
                "fixed",
                "-q",
            ]
        )
        == 1
    )
    assert (
        main(
            [
                "track",
                "--checkpoint",
                ckpt,
                "--data",
                str(sim_set),
                "--split",
                "test",
                "--out",
                str(track),
                "--loop",
                "open",
                "--mode",
                "fixed",
                "--force",
                "-q",
            ]
        )
        == 0
    )
    rows = [json.loads(x) for x in (track / "predictions.jsonl").read_text().splitlines()]
    assert [r["prior_pose"] for r in rows] == [s.prior_pose.tolist() for s in test]
    # drives stepped together in one batch track exactly as one at a time
    from uvilar.datasets.loader import collate
    from uvilar.engine.checkpoint import model_from_checkpoint
    from uvilar.engine.config import DataConfig
    from uvilar.tracking.run import TrackConfig, track_dataset

    model, ck = model_from_checkpoint(ckpt, "cpu")
    dc = DataConfig.from_dict(ck["data_config"])
    ds = LocalizationDataset(
        sim_set, image_size=dc.image_size, map_resolution_m=dc.map_resolution_m, max_cameras=dc.max_cameras
    )
    one = track_dataset(model, ds, collate, TrackConfig(), quiet=True, batch_drives=1)
    together = track_dataset(model, ds, collate, TrackConfig(), quiet=True, batch_drives=3)
    assert len({r["drive"] for r in one}) == 3 and [r["frame_id"] for r in one] == [r["frame_id"] for r in together]
    assert np.allclose([r["pose_world"] for r in one], [r["pose_world"] for r in together], atol=1e-4)


def test_track_refuses_a_set_without_odometry(
    sim_set: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], tiny_run_config: Callable[..., dict[str, Any]]
) -> None:
    import shutil

    old = tmp_path / "v1"
    shutil.copytree(sim_set, old)
    lines = [json.loads(x) for x in (old / "samples.jsonl").read_text().splitlines()]
    (old / "samples.jsonl").write_text("".join(json.dumps({**d, "odometry": None}) + "\n" for d in lines))
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(tiny_run_config()))
    assert (
        main(
            [
                "train",
                "--data",
                str(old),
                "--config",
                str(cfg),
                "--out",
                str(tmp_path / "run"),
                "--max-steps",
                "1",
                "--no-val",
                "-q",
            ]
        )
        == 0
    )
    capsys.readouterr()
    assert (
        main(
            [
                "track",
                "--checkpoint",
                str(tmp_path / "run" / "checkpoints" / "last.pt"),
                "--data",
                str(old),
                "--split",
                "test",
                "--out",
                str(tmp_path / "t"),
                "-q",
            ]
        )
        == 1
    )
    assert "have no odometry" in capsys.readouterr().err and not (tmp_path / "t").exists()
