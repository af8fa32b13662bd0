"""Model plugins, discovered lazily through the ``uvilar.models`` entry-point group.

A package registers a model in its ``pyproject.toml``::

    [project.entry-points."uvilar.models"]
    mymodel = "mypackage.model:MyModel"   # a LocalizationModel subclass

Nothing is imported until a model is asked for by name.
"""

from __future__ import annotations

import math
import pickle
from importlib.metadata import EntryPoint
from typing import Any

import torch

from uvilar.errors import UnknownModelError, UvilarError
from uvilar.model.contract import LocalizationModel, ModelConfig
from uvilar.plugins import entry_points

GROUP = "uvilar.models"


def _entry_points() -> dict[str, EntryPoint]:
    return entry_points(GROUP)


def available_models() -> dict[str, str]:
    """Installed plugin names → their ``module:Class`` targets (nothing is imported)."""
    return {name: ep.value for name, ep in sorted(_entry_points().items())}


def get_model_class(name: str) -> type[LocalizationModel]:
    """Load the plugin class registered as ``name``; an :class:`UnknownModelError` (a ValueError)
    lists the valid names."""
    eps = _entry_points()
    if name not in eps:
        if not eps:
            raise UnknownModelError(
                f"unknown model {name!r}: no model plugins are installed; reinstall uvilar (pip install -e .)"
            )
        raise UnknownModelError(
            f"unknown model {name!r}; installed models: {', '.join(sorted(eps))}; set "
            "model.name to one of them (`uvilar models list`)"
        )
    cls = eps[name].load()
    if not (isinstance(cls, type) and issubclass(cls, LocalizationModel)):
        raise UvilarError(
            f"entry point {name!r} = {eps[name].value} is not a LocalizationModel subclass; "
            'fix the plugin\'s [project.entry-points."uvilar.models"] table'
        )
    return cls


def construct(cls: type[LocalizationModel], cfg: ModelConfig) -> LocalizationModel:
    """``cls(cfg)``; a weights file the config names (``pretrained_backbone``) that holds pickled
    Python objects is one line, not torch's advice to load it unsafely."""
    try:
        return cls(cfg)
    except pickle.UnpicklingError:
        source = getattr(cfg, "pretrained_backbone", None) or "a weights file the model config names"
        raise UvilarError(
            f"{source} holds pickled Python objects besides tensors, which uvilar never loads (they "
            "can run code); give a plain state-dict file of tensors (e.g. torchvision's resnet18 "
            ".pth)"
        ) from None


def build_model(name: str, config: dict[str, Any] | ModelConfig | None = None) -> LocalizationModel:
    """Instantiate plugin ``name`` from a config dict (strictly validated) or config object."""
    cls = get_model_class(name)
    cfg = config if isinstance(config, ModelConfig) else cls.config_class.from_dict(config)
    return construct(cls, cfg)


# the most weights (elements) a model may have: ~50× the largest configs uvilar ships; a config
# asking for more (a hostile or mistyped ``dim``) is refused before anything is allocated
MAX_PARAMETERS = 1_000_000_000


def meta_shapes(cls: type[LocalizationModel], cfg: ModelConfig) -> dict[str, torch.Size]:
    """The state-dict shapes ``cls(cfg)`` would have, from a model built on the ``meta`` device
    (no memory allocated, no file read: the config must not name one to load)."""
    with torch.device("meta"):
        model = cls(cfg)
    return {k: v.shape for k, v in model.state_dict().items()}


def check_size(name: str, shapes: dict[str, torch.Size], fix: str) -> None:
    """A :class:`UvilarError` when ``shapes`` (:func:`meta_shapes`) hold more than :data:`MAX_PARAMETERS`."""
    total = sum(math.prod(s) for s in shapes.values())
    if total > MAX_PARAMETERS:
        raise UvilarError(
            f"model {name!r} with this config would have {total:.3g} weights, more than the "
            f"{MAX_PARAMETERS:.0e} uvilar builds; {fix}"
        )
