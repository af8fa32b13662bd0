"""INT8 static quantization of an exported model (onnxruntime's ``quantize_static``).

Activation ranges are calibrated on frames of a sample set (:class:`FrameReader`, a
``CalibrationDataReader``); weights are quantized per output channel (int8), activations as
uint8, in the QDQ format (QuantizeLinear / DequantizeLinear pairs around each quantized node,
which onnxruntime's CPU provider fuses into integer kernels and TensorRT reads as INT8 layers).
Only the Conv / MatMul / Gemm nodes of the model parts in ``scope`` are quantized — by default
the image encoder (``backbone``), the view transform (``view``) and the map encoder
(``map_encoder``), the BEV encoders the paper quantizes —, the matching (association, the
registration's softmax / argmax and refinement) stays float32.
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from uvilar.deploy import require_onnx
from uvilar.errors import UvilarError

DEFAULT_SCOPE = ("backbone", "view", "map_encoder")
QUANTIZED_OPS = ("Conv", "MatMul", "Gemm")
# activation-range calibration (onnxruntime's CalibrationMethod): the observed range, or the
# 99.999th percentile of |activation| (robust to rare outliers), or the range of least KL divergence
CALIBRATION_METHODS = ("minmax", "percentile", "entropy")


def int8_path(fp32_path: str | Path) -> Path:
    """Where the INT8 model of ``model.onnx`` goes: ``model.int8.onnx``."""
    p = Path(fp32_path)
    return p.with_name(p.stem + ".int8.onnx")


def scope_nodes(model_path: str | Path, scope: Sequence[str]) -> list[str]:
    """Names of the quantizable nodes (:data:`QUANTIZED_OPS`) inside the model parts ``scope``
    (the exporter names a node after the module path it was traced in: ``/backbone/…``)."""
    onnx, _ = require_onnx("uvilar export --quantize")
    proto = onnx.load(str(model_path), load_external_data=False)
    prefixes = tuple(f"/{s.strip('/')}/" for s in scope)
    return [n.name for n in proto.graph.node if n.op_type in QUANTIZED_OPS and n.name.startswith(prefixes)]


class FrameReader:
    """onnxruntime's ``CalibrationDataReader`` protocol over frames of a dataset: one batch of
    ``batch_size`` frames per ``get_next`` (the graph's inputs only), ``None`` when done."""

    def __init__(self, batches: Iterator[Mapping[str, Any]], input_names: Sequence[str]) -> None:
        self.batches = batches
        self.input_names = list(input_names)

    def get_next(self) -> dict[str, NDArray[Any]] | None:
        batch = next(self.batches, None)
        if batch is None:
            return None
        feed = {}
        for name in self.input_names:
            arr = np.asarray(batch[name].numpy() if hasattr(batch[name], "numpy") else batch[name])
            feed[name] = arr.astype(np.float32) if arr.dtype.kind == "f" else arr
        return feed


def quantize_model(
    fp32_path: str | Path,
    out: str | Path,
    reader: FrameReader,
    scope: Sequence[str] = DEFAULT_SCOPE,
    extra_metadata: Mapping[str, str] | None = None,
    method: str = "minmax",
) -> tuple[Path, int]:
    """Quantize ``fp32_path``'s nodes in ``scope`` to INT8 with activation ranges from ``reader``
    (calibrated by ``method``, one of :data:`CALIBRATION_METHODS`) into ``out`` (atomically; the
    uvilar metadata carried over with ``quantization`` set); returns (out, number of nodes quantized)."""
    onnx, _ = require_onnx("uvilar export --quantize")
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    from uvilar.io import atomic_file

    if method not in CALIBRATION_METHODS:
        raise UvilarError(f"calibration method {method!r}: choose one of {', '.join(CALIBRATION_METHODS)}")
    calibrate = {
        "minmax": CalibrationMethod.MinMax,
        "percentile": CalibrationMethod.Percentile,
        "entropy": CalibrationMethod.Entropy,
    }[method]
    nodes = scope_nodes(fp32_path, scope)
    if not nodes:
        raise UvilarError(
            f"no Conv / MatMul / Gemm nodes of {', '.join(scope)} in {fp32_path}; give model parts it "
            "has with --quantize-scope (e.g. backbone,view,map_encoder)"
        )
    out = Path(out)
    with atomic_file(out) as tmp:
        prepared = tmp.with_name(tmp.name + ".pre.onnx")
        try:  # onnxruntime's recommended pre-processing: graph optimization and shape inference
            from onnxruntime.quantization.shape_inference import quant_pre_process

            src_path, dst_path = str(Path(fp32_path).resolve()), str(prepared.resolve())
            with tempfile.TemporaryDirectory() as work, contextlib.chdir(work):  # it leaves files in the cwd
                try:
                    quant_pre_process(src_path, dst_path, skip_symbolic_shape=False)
                except Exception:  # symbolic shape inference does not know every op: ONNX's own inference
                    quant_pre_process(src_path, dst_path, skip_symbolic_shape=True)
            source = prepared
        except Exception:  # the quantizer also runs on the graph as exported
            source = Path(fp32_path)
        nodes = scope_nodes(source, scope)
        quantize_static(
            str(source),
            str(tmp),
            reader,
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=list(QUANTIZED_OPS),
            nodes_to_quantize=nodes,
            calibrate_method=calibrate,
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
        )
        proto = onnx.load(str(tmp))
        src = {p.key: p.value for p in onnx.load(str(fp32_path), load_external_data=False).metadata_props}
        src.update(extra_metadata or {})
        del proto.metadata_props[:]
        for key, value in src.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.checker.check_model(proto)
        onnx.save(proto, str(tmp))
        prepared.unlink(missing_ok=True)
    return out, len(nodes)


def quantize_checkpoint_export(
    fp32_path: str | Path,
    calibration: str,
    *,
    split: str = "train",
    frames: int = 32,
    out: str | Path | None = None,
    stores: Mapping[str, str] | None = None,
    data_root: str | None = None,
    scope: str | Sequence[str] = DEFAULT_SCOPE,
    batch_size: int = 1,
    method: str = "minmax",
) -> tuple[Path, dict[str, Any]]:
    """``uvilar export --quantize int8``: the INT8 model of the export ``fp32_path`` (default
    :func:`int8_path`), calibrated on ``frames`` frames spread evenly over ``split`` of the sample set
    ``calibration`` (read with the model's data config; refused when it is not what the model
    was exported for). Returns (path, report: scope, quantized_nodes, frames)."""
    import torch
    from torch.utils.data import DataLoader, Subset

    from uvilar.deploy.runtime import OnnxModel
    from uvilar.engine.checkpoint import class_names_of
    from uvilar.engine.config import DataConfig
    from uvilar.engine.data import open_dataset

    parts = [s.strip() for s in scope.split(",")] if isinstance(scope, str) else list(scope)
    fp32 = OnnxModel(fp32_path)
    dataset, collate = open_dataset(
        calibration, split, DataConfig.from_dict(fp32.meta["data_config"]), stores=stores, data_root=data_root
    )
    fp32.check_data(collate([dataset[0]]), class_names_of(dataset), f"--calibration {calibration}")
    total = len(dataset)  # type: ignore[arg-type]
    n = min(frames, total)
    picked = sorted({int(i) for i in np.linspace(0, total - 1, n).round()})  # spread over the split's drives
    loader = DataLoader(
        Subset(dataset, picked), batch_size=batch_size, shuffle=False, collate_fn=collate, generator=torch.Generator()
    )
    reader = FrameReader(iter(loader), fp32.input_names)
    label = (
        f"int8 static (QDQ, per-channel int8 weights, uint8 activations) of {','.join(parts)}; "
        f"{method} ranges calibrated on {n} frames of {calibration} ({split})"
    )
    path, count = quantize_model(
        fp32_path, out or int8_path(fp32_path), reader, parts, {"quantization": label}, method=method
    )
    return path, {"scope": parts, "quantized_nodes": count, "frames": n, "quantization": label, "method": method}
