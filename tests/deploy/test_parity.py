"""ONNX export and onnxruntime inference: the graph, its metadata, and parity with PyTorch."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from uvilar.cli.main import main

from uvilar.datasets.loader import collate
from uvilar.deploy.export import graph_inputs
from uvilar.deploy.runtime import OnnxModel
from uvilar.engine.checkpoint import model_from_checkpoint
from uvilar.errors import MissingDependencyError
from uvilar.sim.synthetic import CLASS_NAMES, SyntheticConfig, SyntheticLocalizationDataset

MODELS = ("uvilar", "template-matching")


def frames(n: int, seed: int, cameras: int = 1) -> dict[str, torch.Tensor]:
    """n synthetic frames the exports were not traced on (another seed)."""
    ds = SyntheticLocalizationDataset(
        SyntheticConfig(num_samples=n, seed=seed, num_cameras=cameras, image_hw=(32, 64), map_resolution_m=0.5)
    )
    return collate([ds[i] for i in range(n)])


@pytest.mark.parametrize("name", MODELS)
def test_onnxruntime_matches_pytorch_at_any_batch_size(
    name: str, checkpoints: dict[str, Path], exported: dict[str, Path]
) -> None:
    model, _ = model_from_checkpoint(checkpoints[name])
    onnx_model = OnnxModel(exported[name])
    for batch_size, seed in ((1, 11), (3, 12)):  # traced on 2 frames: the batch dimension is dynamic
        batch = frames(batch_size, seed)
        with torch.no_grad():
            pred = model.predict(model(batch))
        got = onnx_model.run(batch)
        pose, ref = got["pose_in_crop"], pred.pose_in_crop.numpy()
        assert pose.shape == (batch_size, 3)
        assert np.abs(pose[:, :2] - ref[:, :2]).max() < 1e-3  # m
        assert np.degrees(np.abs(pose[:, 2] - ref[:, 2])).max() < 1e-3  # degrees
        assert np.all(np.abs(got["sigma"] - pred.sigma.numpy()) <= 1e-3 * np.abs(pred.sigma.numpy()) + 1e-9)
        assert np.abs(got["uncertainty"] - pred.uncertainty.numpy()).max() < 1e-3


@pytest.mark.parametrize("name", MODELS)
def test_the_graph_takes_the_batch_tensors_and_records_the_model(
    name: str, checkpoints: dict[str, Path], exported: dict[str, Path]
) -> None:
    import onnx

    proto = onnx.load(str(exported[name]))
    onnx.checker.check_model(proto)
    model, ckpt = model_from_checkpoint(checkpoints[name])
    inputs = {i.name: i for i in proto.graph.input}
    assert set(inputs) <= set(model.export_inputs) and {"images", "map", "map_valid"} <= set(inputs)
    assert not {"gt_pose_in_crop", "gt_pose", "prior_pose"} & set(inputs)  # no ground truth, no world frame
    for i in proto.graph.input:  # dynamic batch, fixed cameras and sizes
        dims = i.type.tensor_type.shape.dim
        assert dims[0].dim_param == "batch" and all(d.dim_value > 0 for d in dims[1:])
    assert all(o.type.tensor_type.shape.dim[0].dim_param == "batch" for o in proto.graph.output)
    # the three predictions and the check the runtime reads (BEV cells seen outside the graph's)
    assert [o.name for o in proto.graph.output] == ["pose_in_crop", "sigma", "uncertainty", "unseen_cells"]
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["model_name"] == name and json.loads(meta["model_config"]) == ckpt["model_config"]
    assert json.loads(meta["class_names"]) == list(CLASS_NAMES)
    assert float(meta["map_resolution_m"]) == 0.5 and meta["num_cameras"] == "1" and meta["crop_px"] == "128"
    assert json.loads(meta["image_size"]) == [32, 64] and meta["uvilar_version"]
    # inference only: local association's encoders (training-only) are not in the graph
    assert not any("/la/" in n.name for n in proto.graph.node)
    if name == "uvilar":
        assert any(k.startswith("la.") for k in model.state_dict())


def test_infer_with_onnxruntime_writes_the_prediction_folder_of_the_torch_runtime(
    checkpoints: dict[str, Path], exported: dict[str, Path], tmp_path: Path
) -> None:
    torch_out, ort_out = tmp_path / "torch", tmp_path / "ort"
    assert (
        main(
            [
                "infer",
                "--checkpoint",
                str(checkpoints["uvilar"]),
                "--data",
                "synthetic:3",
                "--split",
                "test",
                "--out",
                str(torch_out),
                "-q",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "infer",
                "--runtime",
                "onnxruntime",
                "--model",
                str(exported["uvilar"]),
                "--data",
                "synthetic:3",
                "--split",
                "test",
                "--out",
                str(ort_out),
                "-q",
            ]
        )
        == 0
    )
    rows_t = [json.loads(x) for x in (torch_out / "predictions.jsonl").read_text().splitlines()]
    rows_o = [json.loads(x) for x in (ort_out / "predictions.jsonl").read_text().splitlines()]
    assert [r["frame_id"] for r in rows_o] == [r["frame_id"] for r in rows_t]
    for a, b in zip(rows_o, rows_t, strict=True):
        # the same fields but the per-stage diagnostics, which the graph does not return
        assert set(a) == set(b) - {"stage_pose"}
        assert np.allclose(a["pose_world"], b["pose_world"], atol=1e-4) and a["prior_pose"] == b["prior_pose"]
        assert np.allclose(a["sigma"], b["sigma"], rtol=1e-3) and a["gt_pose_world"] == b["gt_pose_world"]
    meta_t = json.loads((torch_out / "meta.json").read_text())
    meta_o = json.loads((ort_out / "meta.json").read_text())
    assert set(meta_t) <= set(meta_o) and meta_o["runtime"] == "onnxruntime"
    assert meta_o["model_name"] == meta_t["model_name"] and meta_o["model_config"] == meta_t["model_config"]
    assert meta_o["checkpoint"] == str(checkpoints["uvilar"]) and meta_o["model"] == str(exported["uvilar"])
    assert (
        main(
            [
                "evaluate",
                "--model",
                str(exported["uvilar"]),
                "--data",
                "synthetic:3",
                "--split",
                "test",
                "--out",
                str(tmp_path / "ev"),
                "-q",
            ]
        )
        == 0
    )
    assert (tmp_path / "ev" / "evaluation.json").is_file()


def test_data_the_model_was_not_exported_for_is_refused_naming_both(
    exported: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = str(exported["template-matching"])
    assert main(["infer", "--model", model, "--data", "synthetic:2:6", "--out", str(tmp_path / "p")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "have 6 camera(s)" in err and "exported for 1" in err and model in err
    assert not (tmp_path / "p").exists()
    # a checkpoint with the onnxruntime runtime, or --set on an exported model: usage errors
    assert (
        main(
            [
                "infer",
                "--runtime",
                "onnxruntime",
                "--checkpoint",
                "x.pt",
                "--data",
                "synthetic:2",
                "--out",
                str(tmp_path / "q"),
            ]
        )
        == 2
    )
    assert (
        main(
            [
                "infer",
                "--model",
                model,
                "--data",
                "synthetic:2",
                "--out",
                str(tmp_path / "q"),
                "--set",
                "model.config.dim=8",
            ]
        )
        == 1
    )
    assert "--set" in capsys.readouterr().err


def test_a_file_that_is_not_an_export_is_refused(tmp_path: Path, exported: dict[str, Path]) -> None:
    import onnx

    proto = onnx.load(str(exported["template-matching"]))
    del proto.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(proto, str(bare))
    from uvilar.errors import UvilarError

    with pytest.raises(UvilarError, match="not a uvilar ONNX model"):
        OnnxModel(bare)
    with pytest.raises(UvilarError, match="not found; export one with `uvilar export"):
        OnnxModel(tmp_path / "none.onnx")


def test_without_the_extra_the_error_names_it(monkeypatch: pytest.MonkeyPatch, exported: dict[str, Path]) -> None:
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(MissingDependencyError, match=r"needs onnxruntime.*pip install 'uvilar\[onnx\]'"):
        OnnxModel(exported["uvilar"])
    from uvilar.deploy import require_onnx

    monkeypatch.setitem(sys.modules, "onnx", None)
    with pytest.raises(MissingDependencyError, match=r"uvilar export needs onnx.*pip install 'uvilar\[onnx\]'"):
        require_onnx("uvilar export")


def test_the_example_tensors_follow_the_export_contract(checkpoints: dict[str, Path]) -> None:
    model, _ = model_from_checkpoint(checkpoints["uvilar"])
    batch = frames(1, 5)
    args = graph_inputs(model, batch)
    assert len(args) == len(model.export_inputs) and all(isinstance(a, torch.Tensor) for a in args)
    with torch.no_grad():
        pose, sigma, unc = model.export_forward(*args)
        pred = model.predict(model(batch))
    assert torch.equal(pose, pred.pose_in_crop) and torch.equal(sigma, pred.sigma)
    assert math.isfinite(float(unc.sum()))
