"""The notebook-sized API: open a store, read a set, load a model, predict — each one call.

These are thin, typed entry points over the library's modules (re-exported by ``import uvilar``,
lazily, so that importing the package stays fast)::

    import uvilar

    store = uvilar.open_store("out/monaco.zarr")                  # `uvilar maps build`
    model, data = uvilar.load_model("release:uvilar-demo"), None  # released weights, verified
    data = uvilar.open_dataset("out/sim-monaco", "test", model)   # read as the model was trained
    rows = uvilar.predict(model, data)                            # pose, σ, uncertainty per frame
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch.utils.data import Dataset

    from uvilar.model.contract import LocalizationModel


class LoadedModel:
    """A model rebuilt from a checkpoint (eval mode) with the data config it was trained on."""

    def __init__(self, model: LocalizationModel, checkpoint: dict[str, Any], path: Path) -> None:
        self.model = model
        self.checkpoint = checkpoint
        self.path = path

    @property
    def name(self) -> str:
        """The model plugin's name (``uvilar``, ``template-matching``, …)."""
        return str(self.checkpoint["model_name"])

    def __repr__(self) -> str:
        return f"LoadedModel({self.name!r}, step {self.checkpoint.get('step')}, from {str(self.path)!r})"


def load_model(checkpoint: str | Path, device: str = "cpu") -> LoadedModel:
    """The model of a checkpoint (a ``.pt`` from ``uvilar train`` or ``release:NAME``), loaded with
    ``weights_only`` after its checksum is verified."""
    from uvilar.engine.checkpoint import model_from_checkpoint
    from uvilar.release import resolve_checkpoint

    path = resolve_checkpoint(checkpoint)
    model, ckpt = model_from_checkpoint(path, device)
    return LoadedModel(model, ckpt, path)


class OpenedDataset:
    """A split of a sample set as a torch ``Dataset`` with its ``collate`` function."""

    def __init__(self, dataset: Dataset[Any], collate: Any) -> None:
        self.dataset = dataset
        self.collate = collate

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, index: int) -> Any:
        return self.dataset[index]


def open_dataset(set_dir: str | Path, split: str = "test", model: LoadedModel | None = None) -> OpenedDataset:
    """A split of a sample set, read the way ``model`` was trained (its image size, crop resolution,
    cameras; the defaults without a model). The map classes must be the ones the model was trained on."""
    from uvilar.engine.checkpoint import check_class_names, class_names_of
    from uvilar.engine.config import DataConfig
    from uvilar.engine.data import open_dataset as _open

    cfg = DataConfig.from_dict(model.checkpoint.get("data_config")) if model is not None else None
    dataset, collate = _open(str(set_dir), split, cfg)
    if model is not None:
        check_class_names(model.checkpoint.get("class_names"), class_names_of(dataset), str(model.path), str(set_dir))
    return OpenedDataset(dataset, collate)


def predict(model: LoadedModel, data: OpenedDataset, batch_size: int = 4, quiet: bool = True) -> list[dict[str, Any]]:
    """One row per frame: ``frame_id``, ``pose_world`` (x, y, yaw), ``sigma``, ``uncertainty``, the prior
    and the ground truth where the set has it (the fields of ``predictions.jsonl``)."""
    from uvilar.engine.infer import predict_dataset

    return predict_dataset(model.model, data.dataset, data.collate, batch_size=batch_size, quiet=quiet)
