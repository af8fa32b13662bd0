"""Deployment: a checkpoint exported to ONNX (:mod:`uvilar.deploy.export`), run by onnxruntime
(:mod:`uvilar.deploy.runtime`) and quantized to INT8 (:mod:`uvilar.deploy.quantize`).

The exported graph is a plugin's :meth:`~uvilar.model.contract.LocalizationModel.export_forward`:
the batch tensors of its ``export_inputs`` (batch dimension dynamic; cameras, image and crop size
fixed) → ``pose_in_crop`` [B, 3], ``sigma`` [B, 3], ``uncertainty`` [B, 3]. The model's identity
and the data it expects are in the file's ``metadata_props`` (:data:`META_KEYS`), which
``uvilar infer --runtime onnxruntime`` checks against the data before it predicts.

These modules need the ``onnx`` extra (``onnx``, ``onnxruntime``):
:func:`require_onnx` names ``pip install 'uvilar[onnx]'`` when it is missing.
"""

from __future__ import annotations

from types import ModuleType

from uvilar.errors import require

ONNX_FORMAT = "uvilar-onnx/1"
# metadata_props of an exported model (values are strings; JSON where marked)
META_KEYS = (
    "uvilar_format",
    "uvilar_version",
    "model_name",
    "model_config",  # model_config: JSON
    "class_names",
    "data_config",  # JSON
    "map_resolution_m",
    "num_cameras",
    "image_size",
    "crop_px",  # image_size: JSON [H, W]
    "inputs",
    "outputs",
    "checkpoint",
    "step",
    "quantization",
    "bev_cells",  # JSON: the visual BEV cells the graph matches ({"mode": "cameras", "kept", "of", ...} or "all")
)


def require_onnx(feature: str) -> tuple[ModuleType, ModuleType]:
    """(onnx, onnxruntime), or a one-line :class:`~uvilar.errors.MissingDependencyError` naming
    ``pip install 'uvilar[onnx]'``."""
    return require("onnx", "onnx", feature), require("onnxruntime", "onnx", feature)
