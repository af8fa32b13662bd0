"""`uvilar track --model MODEL.onnx`: closed-loop tracking with an exported model on a simulated set."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from uvilar.cli.main import main

from uvilar.maps.build import build_store
from uvilar.maps.osm import OsmSource
from uvilar.sim.simulate import SimulateConfig, simulate
from uvilar.sim.world import WorldConfig

SMALL = SimulateConfig(
    drives=2,
    frames_per_drive=3,
    image_scale=0.12,
    crop_size_m=40.0,
    split_fractions={"train": 1, "test": 1},
    world=WorldConfig(margin_m=40.0),
)


@pytest.fixture(scope="module")
def sim_set(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("deploy-sim")
    store = root / "berlin.zarr"
    build_store(OsmSource(data_dir / "osm" / "berlin-siegessaeule.osm.gz"), store, quiet=True)
    return simulate(store, root / "set", SMALL, calib_root=data_dir, quiet=True)


def test_track_and_infer_run_an_export_of_a_trained_checkpoint_like_the_checkpoint(
    sim_set: Path, tmp_path: Path, tiny_run_config: Callable[..., dict[str, Any]]
) -> None:
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(tiny_run_config()))
    run = tmp_path / "run"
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
    ckpt, model = run / "checkpoints" / "last.pt", tmp_path / "model.onnx"
    assert (
        main(["export", "--checkpoint", str(ckpt), "--out", str(model), "--data", str(sim_set), "--split", "test"]) == 0
    )
    for source in (["--checkpoint", str(ckpt)], ["--model", str(model)]):
        out = tmp_path / ("track-" + source[0].strip("-"))
        assert (
            main(
                ["track", *source, "--data", str(sim_set), "--split", "test", "--out", str(out), "--figures", "0", "-q"]
            )
            == 0
        )
    rows = {
        k: [json.loads(x) for x in (tmp_path / f"track-{k}" / "predictions.jsonl").read_text().splitlines()]
        for k in ("checkpoint", "model")
    }
    assert [r["frame_id"] for r in rows["model"]] == [r["frame_id"] for r in rows["checkpoint"]]
    for a, b in zip(rows["model"], rows["checkpoint"], strict=True):  # the same filter on the same measurements
        assert set(a) == set(b)
        assert np.allclose(a["measurement_world"], b["measurement_world"], atol=1e-3)
        assert np.allclose(a["pose_world"], b["pose_world"], atol=1e-3)
    meta = json.loads((tmp_path / "track-model" / "meta.json").read_text())
    assert meta["runtime"] == "onnxruntime" and meta["checkpoint"] == str(ckpt) and "tracking" in meta
    assert main(["evaluate", str(tmp_path / "track-model")]) == 0
