"""``uvilar export``: a checkpoint's model as an ONNX graph with its metadata.

The graph is :meth:`~uvilar.model.contract.LocalizationModel.export_forward` traced by torch's
TorchScript-based ONNX exporter (``torch.onnx.export(dynamo=False)``; opset :data:`OPSET`, which
has GridSample, LayerNormalization and the rest the models use): inputs the plugin's
``export_inputs`` (batch tensors of :mod:`uvilar.batch`; dimension 0, the batch, dynamic), outputs
``pose_in_crop``, ``sigma``, ``uncertainty`` [B, 3]. The number of cameras, the image size and the
crop size are fixed: the image size by the checkpoint's data config, the cameras and the crop by
the sample set given with ``data`` (one of its frames is the example the graph is traced with), or
by ``num_cameras`` / ``crop_m`` without one. Only eval-mode inference is traced: the losses and
what only they use (local association's encoders, the ground-truth centring of the refinement) are
not in the graph. The file's ``metadata_props`` (:data:`uvilar.deploy.META_KEYS`) say what model
it is and what data it takes.

The eager model matches only the visual BEV cells some camera sees (a front camera sees about two
thirds of the BEV); a traced graph cannot choose its cells per frame. With ``bev_cells="cameras"``
(the default) the graph's matching keeps the cells the cameras of the export's frames see (the
sample set's, up to ``cell_frames`` of them; the rig is fixed by the checkpoint's data), dilated by
``cell_margin`` cells (:func:`camera_cells`), and it also returns ``unseen_cells`` [B], the cells a
frame's cameras see outside that set: the runtime refuses a frame where it is not 0
(:class:`~uvilar.deploy.runtime.OnnxModel`), so the outputs always equal PyTorch's. ``"all"``: every
cell (for rigs that change from frame to frame; slower).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uvilar import __version__
from uvilar.deploy import ONNX_FORMAT, require_onnx
from uvilar.errors import UvilarError
from uvilar.model.contract import EXPORT_CHECK, EXPORT_OUTPUTS, LocalizationModel

OPSET = 18
DEFAULT_CROP_M = 64.0  # without a sample set: the demo's 64 m crops
BEV_CELLS = ("cameras", "all")
CELL_FRAMES = 64  # frames of the sample set whose cameras fix the kept BEV cells
CELL_MARGIN = 1  # cells added around them (calibrations that differ a little)


class ExportGraph(nn.Module):
    """The traced module: positional batch tensors → the three outputs and ``unseen_cells`` (always
    in eval mode)."""

    def __init__(self, model: LocalizationModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, *inputs: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.model.export_forward_checked(*inputs)


def camera_cells(
    model: LocalizationModel, batches: Sequence[Mapping[str, Any]], margin: int = CELL_MARGIN
) -> Tensor | None:
    """The visual BEV cells some camera of some frame of ``batches`` sees, dilated by ``margin``
    cells → bool [Hv, Wv] (:meth:`~uvilar.model.frontend.BEVModel.camera_cells`); None for a model
    whose graph does not restrict its cells (the baseline correlates every cell)."""
    cells_of = getattr(model, "camera_cells", None)
    if cells_of is None or not hasattr(model, "export_keep"):  # a matching that reads the cells (U-ViLAR)
        return None
    seen: Tensor | None = None
    with torch.no_grad():
        for batch in batches:
            b = {k: torch.as_tensor(batch[k]) for k in ("images", "intrinsics", "cam_to_vehicle", "camera_valid")}
            frame = cells_of(b).any(0)
            seen = frame if seen is None else seen | frame
    if seen is None:
        return None
    if margin > 0:
        grown = F.max_pool2d(seen.float()[None, None], 2 * margin + 1, stride=1, padding=margin)
        seen = grown[0, 0] > 0
    return seen


def synthetic_inputs(
    image_size: tuple[int, int],
    num_cameras: int,
    crop_px: int,
    in_channels: int,
    map_resolution_m: float,
    batch: int = 2,
    seed: int = 0,
) -> dict[str, Tensor]:
    """A batch of the right shapes and plausible values (pinhole cameras of 90° field of view spread
    around the vehicle, 1.6 m high; a random map crop): the example an export is traced with when
    no sample set is given."""
    g = torch.Generator().manual_seed(seed)
    h, w = image_size
    k = torch.tensor([[w / 2, 0.0, w / 2 - 0.5], [0.0, w / 2, h / 2 - 0.5], [0.0, 0.0, 1.0]])
    cam_axes = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV → vehicle
    rigs = []
    for i in range(num_cameras):
        a = 2 * math.pi * i / num_cameras
        yaw = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        t = torch.eye(4)
        t[:3, :3] = yaw @ cam_axes
        t[2, 3] = 1.6
        rigs.append(t)
    return {
        "images": torch.randn(batch, num_cameras, 3, h, w, generator=g),
        "intrinsics": k.expand(batch, num_cameras, 3, 3).clone(),
        "cam_to_vehicle": torch.stack(rigs).expand(batch, -1, -1, -1).clone(),
        "camera_valid": torch.ones(batch, num_cameras, dtype=torch.bool),
        "map": (torch.rand(batch, in_channels, crop_px, crop_px, generator=g) > 0.7).float(),
        "map_valid": torch.ones(batch, crop_px, crop_px, dtype=torch.bool),
        "map_resolution_m": torch.full((batch,), map_resolution_m),
        "search_radius_m": torch.full((batch,), 2.0),
        "search_yaw_rad": torch.full((batch,), math.radians(2.0)),
    }


def graph_inputs(model: LocalizationModel, batch: Mapping[str, Any]) -> tuple[Tensor, ...]:
    """The tensors of ``batch`` the exported graph takes, in its order (float32 where floating)."""
    missing = [k for k in model.export_inputs if k not in batch]
    if missing:
        raise UvilarError(f"the batch lacks {missing}, which {type(model).__name__}'s exported graph takes")
    out = []
    for k in model.export_inputs:
        t = torch.as_tensor(batch[k])
        out.append(t.float() if t.is_floating_point() else t)
    return tuple(out)


def export_model(
    model: LocalizationModel,
    example: Mapping[str, Any],
    out: str | Path,
    metadata: Mapping[str, Any],
    opset: int = OPSET,
) -> Path:
    """Trace ``model`` (eval mode) on ``example`` into the ONNX file ``out`` (atomically), with
    ``metadata`` as its metadata_props (non-string values as JSON); ``onnx.checker`` must pass."""
    onnx, _ = require_onnx("uvilar export")
    from uvilar.io import atomic_file

    graph = ExportGraph(model).eval()  # the exporter restores the wrapper's mode afterwards: eval
    args = graph_inputs(model, example)
    names = list(model.export_inputs)
    outputs = [*EXPORT_OUTPUTS, EXPORT_CHECK]
    axes = {n: {0: "batch"} for n in [*names, *outputs]}
    out = Path(out)
    with atomic_file(out) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's notes on Python values it keeps as constants
        torch.onnx.export(
            graph,
            args,
            str(tmp),
            input_names=names,
            output_names=outputs,
            dynamic_axes=axes,
            opset_version=opset,
            dynamo=False,
            do_constant_folding=True,
        )
        proto = onnx.load(str(tmp))
        del proto.metadata_props[:]
        for key, value in metadata.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value if isinstance(value, str) else json.dumps(value)
        onnx.checker.check_model(proto)
        onnx.save(proto, str(tmp))
    return out


def export_checkpoint(
    checkpoint: str | Path,
    out: str | Path,
    *,
    data: str | None = None,
    split: str = "val",
    num_cameras: int | None = None,
    crop_m: float | None = None,
    stores: Mapping[str, str] | None = None,
    data_root: str | None = None,
    opset: int = OPSET,
    bev_cells: str = "cameras",
    cell_frames: int = CELL_FRAMES,
    cell_margin: int = CELL_MARGIN,
) -> tuple[Path, dict[str, Any]]:
    """``uvilar export``: the model of ``checkpoint`` as ONNX at ``out``; returns (path, report)
    where the report has the metadata and the parity of onnxruntime with PyTorch on the example
    (``max_abs_diff`` per output). ``data`` (a sample set, or ``synthetic:N[:CAMERAS]``): one
    batch of its ``split`` is the example, and fixes the cameras and the crop; without it
    ``num_cameras`` (default: the data config's max_cameras, else 1) and ``crop_m`` (default
    :data:`DEFAULT_CROP_M`) do. ``bev_cells`` "cameras" | "all": the BEV cells the graph matches
    (the module docstring; the cameras of up to ``cell_frames`` frames of ``data``, else of the
    example, grown by ``cell_margin`` cells)."""
    if bev_cells not in BEV_CELLS:
        raise UvilarError(f"bev_cells {bev_cells!r}: choose one of {', '.join(BEV_CELLS)}")
    from uvilar.engine.checkpoint import check_class_names, class_names_of, model_from_checkpoint
    from uvilar.engine.config import DataConfig

    require_onnx("uvilar export")
    model, ckpt = model_from_checkpoint(str(checkpoint), "cpu")
    data_config = DataConfig.from_dict(ckpt.get("data_config"))
    cfg = model.config
    res = float(getattr(cfg, "map_resolution_m", None) or data_config.map_resolution_m or 0.5)
    in_channels = int(cfg.in_channels or 0)
    if data is not None:
        from uvilar.engine.data import open_dataset

        dataset, collate = open_dataset(data, split, data_config, stores=stores, data_root=data_root)
        check_class_names(ckpt.get("class_names"), class_names_of(dataset), str(checkpoint), f"--data {data}")
        example = collate([dataset[i] for i in range(min(2, len(dataset)))])  # type: ignore[arg-type]
        total = len(dataset)  # type: ignore[arg-type]
        picked = sorted({int(i) for i in np.linspace(0, total - 1, min(cell_frames, total)).round()})
        rig_frames = [collate([dataset[i]]) for i in picked] if bev_cells == "cameras" else []
        if num_cameras is not None and num_cameras != example["images"].shape[1]:
            raise UvilarError(
                f"--cameras {num_cameras} but the frames of --data {data} have "
                f"{example['images'].shape[1]}; drop --cameras (the data fixes them)"
            )
    else:
        cams = num_cameras or data_config.max_cameras or 1
        crop_px = round((crop_m or DEFAULT_CROP_M) / res)
        example = synthetic_inputs(tuple(data_config.image_size), cams, crop_px, in_channels, res)  # type: ignore[arg-type]
        rig_frames = [example]
    cells = camera_cells(model, [*rig_frames, example], cell_margin) if bev_cells == "cameras" else None
    set_cells = getattr(model, "set_export_cells", None)
    if set_cells is not None:
        set_cells(cells)
    cell_record: dict[str, Any] = {"mode": bev_cells if cells is not None else "all"}
    if cells is not None:
        cell_record.update(
            kept=int(cells.sum()), of=int(cells.numel()), frames=len(rig_frames), margin_cells=cell_margin
        )
    cams, crop_px = int(example["images"].shape[1]), int(example["map"].shape[-1])
    classes = list(ckpt.get("class_names") or [])
    metadata: dict[str, Any] = {
        "uvilar_format": ONNX_FORMAT,
        "uvilar_version": __version__,
        "model_name": ckpt["model_name"],
        "model_config": ckpt["model_config"],
        "class_names": classes,
        "data_config": data_config.to_dict(),
        "map_resolution_m": repr(res),
        "num_cameras": str(cams),
        "image_size": list(example["images"].shape[-2:]),
        "crop_px": str(crop_px),
        "inputs": list(model.export_inputs),
        "outputs": list(EXPORT_OUTPUTS),
        "checkpoint": str(checkpoint),
        "step": str(ckpt.get("step")),
        "quantization": "none",
        "bev_cells": cell_record,
    }
    path = export_model(model, example, out, metadata, opset)
    return path, {"metadata": metadata, "parity": parity(model, path, example)}


def parity(model: LocalizationModel, path: str | Path, batch: Mapping[str, Any]) -> dict[str, float]:
    """Largest |onnxruntime − PyTorch| of each output on ``batch`` (poses: m and rad)."""
    from uvilar.deploy.runtime import OnnxModel

    onnx_model = OnnxModel(path)
    with torch.no_grad():
        ref = model.export_forward(*graph_inputs(model, batch))
    got = onnx_model.run(batch)
    return {name: float(np.abs(got[name] - r.numpy()).max()) for name, r in zip(EXPORT_OUTPUTS, ref, strict=True)}
