"""`uvilar export --quantize int8`: static INT8 of the encoders, the matching left in float32."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from uvilar.cli.main import main

from uvilar.deploy.runtime import OnnxModel

from .test_parity import frames


def test_export_quantize_int8_writes_a_calibrated_model_next_to_the_fp32_one(
    checkpoints: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import onnx

    out = tmp_path / "tm.onnx"
    assert (
        main(
            [
                "export",
                "--checkpoint",
                str(checkpoints["template-matching"]),
                "--out",
                str(out),
                "--data",
                "synthetic:2",
                "--quantize",
                "int8",
                "--calibration",
                "synthetic:6",
                "--calibration-frames",
                "4",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    int8 = tmp_path / "tm.int8.onnx"
    assert f"exported: {out}" in printed and f"quantized: {int8}" in printed
    proto = onnx.load(str(int8))
    onnx.checker.check_model(proto)
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["quantization"].startswith("int8 static") and "4 frames of synthetic:6" in meta["quantization"]
    assert json.loads(meta["class_names"]) == json.loads(
        {p.key: p.value for p in onnx.load(str(out)).metadata_props}["class_names"]
    )
    # the encoders' convolutions are quantized (QDQ pairs around them); the matching is not
    q_nodes = [n for n in proto.graph.node if n.op_type == "DequantizeLinear"]
    assert q_nodes and all(not n.name.startswith("/reg") for n in q_nodes)
    convs = {n.name for n in proto.graph.node if n.op_type == "Conv"}
    dq_outputs = {o for n in q_nodes for o in n.output}
    assert any(
        set(n.input) & dq_outputs for n in proto.graph.node if n.name in convs and n.name.startswith("/backbone/")
    )
    assert int8.stat().st_size < out.stat().st_size
    batch = frames(2, 21)
    a, b = OnnxModel(out).run(batch), OnnxModel(int8).run(batch)
    assert np.all(np.isfinite(b["pose_in_crop"])) and np.all(b["sigma"] > 0)
    # within the search region like the fp32 model (untrained weights: the accuracy change is measured on
    # the trained demo models by benchmarks/bench_deploy.py)
    assert np.abs(b["pose_in_crop"][:, :2]).max() <= np.abs(a["pose_in_crop"][:, :2]).max() + 1.0


def test_quantize_needs_a_calibration_set(checkpoints: dict[str, Path], tmp_path: Path) -> None:
    assert (
        main(
            [
                "export",
                "--checkpoint",
                str(checkpoints["uvilar"]),
                "--out",
                str(tmp_path / "m.onnx"),
                "--quantize",
                "int8",
            ]
        )
        == 2
    )
    assert not (tmp_path / "m.onnx").exists()
