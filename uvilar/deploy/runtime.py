"""An exported model run by onnxruntime, behind the plugin contract.

:class:`OnnxModel` is a :class:`~uvilar.model.contract.LocalizationModel` whose ``forward`` runs
the ONNX graph (``pose_in_crop``, ``sigma``, ``uncertainty``) and whose ``predict`` wraps them in a
:class:`~uvilar.model.contract.Prediction` (no extras: the graph returns no volumes), so that
``uvilar infer`` / ``evaluate`` / ``track`` run it where they run a checkpoint's model, writing
the same prediction folders. :meth:`OnnxModel.check_data` refuses data the model was not exported
for (map classes, crop resolution, cameras, image and crop size), naming both, and :meth:`OnnxModel.run`
refuses a frame whose cameras see BEV cells the graph's matching leaves out (its ``unseen_cells``
output; :mod:`uvilar.deploy.export`), where the graph's answer would not be the model's.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from uvilar.deploy import ONNX_FORMAT
from uvilar.errors import UvilarError, require
from uvilar.model.contract import EXPORT_CHECK, EXPORT_OUTPUTS, LocalizationModel, ModelConfig, Prediction

RUNTIMES = ("torch", "onnxruntime")
_JSON_KEYS = ("model_config", "class_names", "data_config", "image_size", "inputs", "outputs")


def read_metadata(session: Any, path: str | Path) -> dict[str, Any]:
    """The uvilar metadata_props of a loaded session (JSON values parsed); refuses a file without them."""
    props = dict(session.get_modelmeta().custom_metadata_map)
    if props.get("uvilar_format") != ONNX_FORMAT:
        raise UvilarError(
            f"{path} is not a uvilar ONNX model (no {ONNX_FORMAT} metadata); export one with "
            "`uvilar export --checkpoint CKPT --out MODEL.onnx`"
        )
    meta: dict[str, Any] = dict(props)
    for key in _JSON_KEYS:
        meta[key] = json.loads(props[key])
    for key in ("num_cameras", "crop_px"):
        meta[key] = int(props[key])
    meta["map_resolution_m"] = float(props["map_resolution_m"])
    meta["bev_cells"] = json.loads(props["bev_cells"]) if "bev_cells" in props else {"mode": "all"}
    return meta


class OnnxModel(LocalizationModel):
    """An exported model (``path``) in an onnxruntime session (``providers``: its execution providers,
    default CPU; ``threads``: intra-op threads, default onnxruntime's; ``profile_prefix``: write
    onnxruntime's profile of every run to a JSON file with this prefix; ``spinning``: whether idle
    intra-op threads busy-wait, default onnxruntime's)."""

    def __init__(
        self,
        path: str | Path,
        providers: Sequence[str] | None = None,
        threads: int | None = None,
        profile_prefix: str | None = None,
        spinning: bool | None = None,
    ) -> None:
        super().__init__(ModelConfig())
        ort = require("onnxruntime", "onnx", "--runtime onnxruntime")
        path = Path(path)
        if not path.is_file():
            raise UvilarError(f"model {path} not found; export one with `uvilar export --checkpoint CKPT --out {path}`")
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads is not None:
            options.intra_op_num_threads = threads
        if spinning is not None:  # busy-waiting worker threads: faster on an idle CPU, wasteful on a shared one
            options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        if profile_prefix is not None:
            options.enable_profiling = True
            options.profile_file_prefix = profile_prefix
        try:
            self.session = ort.InferenceSession(
                str(path), sess_options=options, providers=list(providers or ["CPUExecutionProvider"])
            )
        except Exception as e:  # onnxruntime raises its own types (InvalidProtobuf, Fail, …)
            raise UvilarError(
                f"{path} does not load in onnxruntime ({' '.join(str(e).split())[:200]}); "
                "export it again with `uvilar export`"
            ) from e
        self.path = path
        self.meta = read_metadata(self.session, path)
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = list(EXPORT_OUTPUTS)
        if EXPORT_CHECK in {o.name for o in self.session.get_outputs()}:
            self.output_names.append(EXPORT_CHECK)
        self.providers = list(self.session.get_providers())

    @property
    def model_name(self) -> str:
        return str(self.meta["model_name"])

    def run(self, batch: Mapping[str, Any]) -> dict[str, NDArray[np.float32]]:
        """The graph on ``batch`` (tensors or arrays) → {output name: array [B, 3]}."""
        feed = {}
        for name in self.input_names:
            value = batch[name]
            arr = value.detach().cpu().numpy() if isinstance(value, Tensor) else np.asarray(value)
            feed[name] = arr.astype(np.float32) if arr.dtype.kind == "f" else arr
        outs = dict(zip(self.output_names, self.session.run(self.output_names, feed), strict=True))
        unseen = outs.pop(EXPORT_CHECK, None)
        if unseen is not None and int(np.max(unseen, initial=0)) > 0:
            cells = self.meta["bev_cells"]
            raise UvilarError(
                f"the cameras of a frame see {int(np.max(unseen))} BEV cell(s) that {self.path} leaves out (it "
                f"matches the {cells.get('kept')} of {cells.get('of')} cells its export frames' cameras see): "
                "these cameras differ from the export's; export again with --data on these frames, or with "
                "--bev-cells all"
            )
        return outs

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self.run(batch).items()}

    def predict(self, output: dict[str, Tensor]) -> Prediction:
        return Prediction(pose_in_crop=output["pose_in_crop"], sigma=output["sigma"], uncertainty=output["uncertainty"])

    def check_data(self, batch: Mapping[str, Any], class_names: Sequence[str] | None, data: str) -> None:
        """Refuse ``data`` (one of its batches, and its map classes) when it is not what the model
        was exported for: one UvilarError line naming both."""
        m, src = self.meta, str(self.path)
        if class_names is not None and m["class_names"] and list(class_names) != list(m["class_names"]):
            raise UvilarError(
                f"the map classes of {data} are {list(class_names)} but {src} was exported for "
                f"{list(m['class_names'])} (channel order matters); use a store built with the "
                "training taxonomy (--store KEY=PATH), or export a model trained on this one"
            )
        res = float(torch.as_tensor(batch["map_resolution_m"]).reshape(-1)[0])
        if abs(res - m["map_resolution_m"]) > 1e-6:
            raise UvilarError(
                f"the map crops of {data} are {res} m/px but {src} was exported for "
                f"{m['map_resolution_m']} m/px; read the data with the model's data config"
            )
        cams = int(batch["images"].shape[1])
        if cams != m["num_cameras"]:
            raise UvilarError(
                f"the frames of {data} have {cams} camera(s) but {src} was exported for "
                f"{m['num_cameras']}; export the model with --data on such a set"
            )
        hw = [int(v) for v in batch["images"].shape[-2:]]
        if hw != list(m["image_size"]):
            raise UvilarError(
                f"the images of {data} are {hw[0]}×{hw[1]} px but {src} was exported for "
                f"{m['image_size'][0]}×{m['image_size'][1]}; read the data with the model's data config"
            )
        crop = int(batch["map"].shape[-1])
        if crop != m["crop_px"]:
            raise UvilarError(
                f"the map crops of {data} are {crop} px but {src} was exported for {m['crop_px']} px; "
                "export the model with --data on a set with this crop size"
            )
