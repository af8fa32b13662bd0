"""The README's walkthroughs, command by command, through the real CLI on generated real-format data.

1. nuScenes + HD map → `fine`: a generated nuScenes dataroot (the real scene-0061 keyframe, real
   calibration) with a generated map expansion, read by the real devkit → HD-map tile store →
   sample set → train → evaluate.
2. KITTI + OSM → `reloc` with the published split: a generated KITTI raw drive (real calibration and
   first OXTS packet) and a generated OpenStreetMap XML extract of the streets around it → OSM tile
   store → a training set and the split-file test set → train → evaluate.
3. Your own drive with a GNSS log → GT-free inference: `tests/datasets/test_gt_free.py`.

The README runs them with `configs/uvilar.yaml` / `configs/uvilar_reloc.yaml`; here the same commands
run with a tiny model (`--config` of the tests) so that each walkthrough takes seconds.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
import yaml
from pyproj import Transformer
from uvilar.cli.main import main

from uvilar.datasets.samples import read_sample_set
from uvilar.engine.config import load_run_config

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO / ".." / "shared" / "data"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny_config(tiny_run_config: Callable[..., dict[str, Any]]) -> Callable[..., Path]:
    """``tiny_config(path, pose_range_m, pose_range_deg, **model)``: the tests' tiny U-ViLAR on 1 m/px
    crops with that pose range, as YAML at ``path``."""

    def write(path: Path, pose_range_m: float, pose_range_deg: float, **model: object) -> Path:
        run = tiny_run_config(
            data={"map_resolution_m": 1.0}, pose_range_m=pose_range_m, pose_range_deg=pose_range_deg, **model
        )
        path.write_text(yaml.safe_dump(run))
        return path

    return write


def evaluation(pred: Path) -> dict:
    return json.loads((pred / "evaluation.json").read_text())


@pytest.mark.slow
def test_walkthrough_nuscenes_hd_map_to_fine(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    load_generator: Callable[[str], ModuleType],
    tiny_config: Callable[..., Path],
) -> None:
    root = load_generator("nuscenes").generate(tmp_path / "nuscenes", SHARED)
    # the map expansion v1.3 of singapore-onenorth: a 300 m street grid around the drive (ego ≈ 411, 1181)
    load_generator("nuscenes_map").generate(
        root, "singapore-onenorth", size_m=300.0, origin_m=(280.0, 1040.0), rotation_deg=17.0
    )
    store = tmp_path / "stores" / "onenorth.zarr"
    assert main(["maps", "build", "--nuscenes", str(root), "--map", "singapore-onenorth", "--out", str(store)]) == 0
    sset = tmp_path / "sets" / "nus_fine"
    assert (
        main(
            [
                "datasets",
                "prepare",
                "nuscenes",
                "--dataroot",
                str(root),
                "--version",
                "v1.0-mini",
                "--cameras",
                "CAM_FRONT",
                "--store",
                f"singapore-onenorth={store}",
                "--noise",
                "fine",
                "--seed",
                "0",
                "--crop-size-m",
                "64",
                "--out",
                str(sset),
                "--quiet",
            ]
        )
        == 0
    )
    ss = read_sample_set(sset)
    assert ss.splits.get("mini_train", 0) >= 2 and ss.splits.get("mini_val", 0) >= 1, ss.splits
    assert main(["datasets", "info", str(sset)]) == 0

    config = tiny_config(tmp_path / "tiny.yaml", 4.0, 4.0)
    run = tmp_path / "runs" / "nus_fine"
    assert (
        main(
            [
                "train",
                "--data",
                str(sset),
                "--config",
                str(config),
                "--train-split",
                "mini_train",
                "--val-split",
                "mini_val",
                "--out",
                str(run),
                "--max-steps",
                "2",
                "-q",
            ]
        )
        == 0
    )
    assert (run / "checkpoints" / "best.pt").is_file() and (run / "log.jsonl").is_file()
    pred = tmp_path / "preds" / "nus_fine"
    assert (
        main(
            [
                "evaluate",
                "--checkpoint",
                str(run / "checkpoints" / "best.pt"),
                "--data",
                str(sset),
                "--split",
                "mini_val",
                "--out",
                str(pred),
                "-q",
            ]
        )
        == 0
    )
    summary = evaluation(pred)["summary"]
    assert summary["num_frames"] == ss.splits["mini_val"]
    assert np.isfinite(summary["lateral_m_mae"]) and np.isfinite(summary["orientation_deg_mae"])
    assert "lateral (m)" in capsys.readouterr().out


@pytest.fixture(scope="module")
def kitti_walkthrough(
    tmp_path_factory: pytest.TempPathFactory,
    load_generator: Callable[[str], ModuleType],
    tiny_config: Callable[..., Path],
) -> dict[str, Path]:
    """Walkthrough 2, run once: the paths it writes."""
    tmp_path = tmp_path_factory.mktemp("kitti_walkthrough")
    root = load_generator("kitti").generate(tmp_path / "kitti", SHARED, num_frames=12)
    # an OSM extract of the streets around the drive: the drive's own road plus a street grid
    drive = root / "2011_09_26" / "2011_09_26_drive_0001_sync" / "oxts" / "data"
    fixes = [tuple(float(v) for v in p.read_text().split()[:2]) for p in sorted(drive.glob("*.txt"))]
    route = [(lon, lat) for lat, lon in fixes]
    extract = load_generator("osm_city").generate(
        tmp_path / "osm" / "karlsruhe.osm", route[0], half_size_m=300.0, route_lonlat=route
    )
    store = tmp_path / "stores" / "karlsruhe.zarr"
    assert main(["maps", "build", str(extract), "--crs", "EPSG:32632", "--resolution", "0.5", "--out", str(store)]) == 0
    assert main(["maps", "info", str(store)]) == 0

    train_set, test_set = tmp_path / "sets" / "kitti_train", tmp_path / "sets" / "kitti_test"
    assert (
        main(
            [
                "datasets",
                "prepare",
                "kitti",
                "--root",
                str(root),
                "--drive",
                "2011_09_26_drive_0001_sync",
                "--store",
                str(store),
                "--noise",
                "reloc",
                "--seed",
                "0",
                "--out",
                str(train_set),
                "--quiet",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "datasets",
                "prepare",
                "kitti",
                "--root",
                str(root),
                "--store",
                str(store),
                "--split-file",
                str(root / "split.txt"),
                "--crop-size-m",
                "128",
                "--out",
                str(test_set),
                "--quiet",
            ]
        )
        == 0
    )
    # the shipped reloc config covers the reloc preset's ±30 m / ±30° and the split's ±20 m / ±10°
    reloc = load_run_config(REPO / "configs" / "uvilar_reloc.yaml")
    assert reloc.model_config["pose_range_m"] >= 30 and reloc.model_config["pose_range_deg"] >= 30

    config = tiny_config(tmp_path / "tiny.yaml", 32.0, 32.0, assoc_cell_m=2.0)
    run = tmp_path / "runs" / "kitti_reloc"
    split = next(iter(read_sample_set(train_set).splits))
    assert (
        main(
            [
                "train",
                "--data",
                str(train_set),
                "--config",
                str(config),
                "--train-split",
                split,
                "--no-val",
                "--out",
                str(run),
                "--max-steps",
                "2",
                "-q",
            ]
        )
        == 0
    )
    pred = tmp_path / "preds" / "kitti_test"
    assert (
        main(
            [
                "evaluate",
                "--checkpoint",
                str(run / "checkpoints" / "best.pt"),
                "--data",
                str(test_set),
                "--split",
                "split",
                "--out",
                str(pred),
                "-q",
            ]
        )
        == 0
    )
    return {"root": root, "store": store, "train_set": train_set, "test_set": test_set, "run": run, "pred": pred}


@pytest.mark.slow
def test_walkthrough_kitti_osm_to_reloc_with_the_published_split(kitti_walkthrough: dict[str, Path]) -> None:
    w = kitti_walkthrough
    test = read_sample_set(w["test_set"])
    assert test.noise["name"] == "fixed" and test.splits == {"split": 12}
    # the split file's shifts are the priors: the prior is off the truth by at most max_shift_m
    off = [np.hypot(*(s.prior_pose[:2] - s.frame.pose[:2])) for s in test.samples]
    assert max(off) <= 20.0 * np.sqrt(2) + 1e-6 and max(off) > 1.0
    assert evaluation(w["pred"])["summary"]["num_frames"] == 12
    # predictions are in the store's CRS (UTM 32N), near the drive in Karlsruhe
    fixes = [
        float(v)
        for v in next(
            iter(sorted((w["root"] / "2011_09_26" / "2011_09_26_drive_0001_sync" / "oxts" / "data").glob("*.txt")))
        )
        .read_text()
        .split()[:2]
    ]
    rows = [json.loads(line) for line in (w["pred"] / "predictions.jsonl").read_text().splitlines()]
    lon, lat = Transformer.from_crs("EPSG:32632", "EPSG:4326", always_xy=True).transform(*rows[0]["pose_world"][:2])
    assert abs(lon - fixes[1]) < 0.01 and abs(lat - fixes[0]) < 0.01


@pytest.mark.slow
def test_the_notebook_example_runs_on_the_walkthrough_outputs(
    kitti_walkthrough: dict[str, Path], tmp_path: Path
) -> None:
    w = kitti_walkthrough
    env = {
        **os.environ,
        "MPLBACKEND": "Agg",
        "UVILAR_STORE": str(w["store"]),
        "UVILAR_SET": str(w["test_set"]),
        "UVILAR_CHECKPOINT": str(w["run"] / "checkpoints" / "best.pt"),
        "UVILAR_SPLIT": "split",
    }
    done = subprocess.run(
        [sys.executable, str(REPO / "examples" / "quickstart.py")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "predicted" in done.stdout
    for name in ("crop", "image", "prediction"):
        assert (tmp_path / f"quickstart-{name}.png").stat().st_size > 5_000
