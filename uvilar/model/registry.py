"""Model plugins, discovered lazily through the ``uvilar.models`` entry-point group.

A package registers a model in its ``pyproject.toml``::

    [project.entry-points."uvilar.models"]
    mymodel = "mypackage.model:MyModel"   # a LocalizationModel subclass

Nothing is imported until a model is asked for by name.
"""

from __future__ import annotations

from importlib.metadata import EntryPoint, distributions
from typing import Any

from uvilar.errors import UnknownModelError, UvilarError
from uvilar.model.contract import LocalizationModel, ModelConfig

GROUP = "uvilar.models"


def _entry_points() -> dict[str, EntryPoint]:
    """Entry points of the group over *every* distribution on sys.path.

    ``importlib.metadata.entry_points`` keeps only the first distribution of each name, so a
    stale ``uvilar.egg-info`` in the working directory would hide the installed plugins;
    here the first definition of each plugin name wins instead.
    """
    found: dict[str, EntryPoint] = {}
    for dist in distributions():
        for ep in dist.entry_points:
            if ep.group == GROUP and ep.name not in found:
                found[ep.name] = ep
    return found


def available_models() -> dict[str, str]:
    """Installed plugin names → their ``module:Class`` targets (nothing is imported)."""
    return {name: ep.value for name, ep in sorted(_entry_points().items())}


def get_model_class(name: str) -> type[LocalizationModel]:
    """Load the plugin class registered as ``name``; an :class:`UnknownModelError` (a ValueError)
    lists the valid names."""
    eps = _entry_points()
    if name not in eps:
        if not eps:
            raise UnknownModelError(f"unknown model {name!r}: no model plugins are installed; reinstall uvilar "
                                    "(pip install -e .)")
        raise UnknownModelError(f"unknown model {name!r}; installed models: {', '.join(sorted(eps))}; set "
                                "model.name to one of them (`uvilar models list`)")
    cls = eps[name].load()
    if not (isinstance(cls, type) and issubclass(cls, LocalizationModel)):
        raise UvilarError(
            f"entry point {name!r} = {eps[name].value} is not a LocalizationModel subclass; "
            "fix the plugin's [project.entry-points.\"uvilar.models\"] table"
        )
    return cls


def build_model(name: str, config: dict[str, Any] | ModelConfig | None = None) -> LocalizationModel:
    """Instantiate plugin ``name`` from a config dict (strictly validated) or config object."""
    cls = get_model_class(name)
    cfg = config if isinstance(config, ModelConfig) else cls.config_class.from_dict(config)
    return cls(cfg)
