"""uvilar: map-based visual localization for autonomous driving.

OpenStreetMap and HD maps become multi-channel tile stores (zarr v3); nuScenes, KITTI and
simulated frames become reproducible localization samples; the U-ViLAR model trains and
infers over them as a plugin.

The main entry points are attributes of the package, imported on first use (``import uvilar``
itself loads no torch, zarr or OpenCV)::

    store = uvilar.open_store(PATH)                 # a tile store; store.crop(x, y, yaw, size_m, res_m)
    uvilar.build_store(source, PATH)                # rasterize a FeatureSource (e.g. uvilar.OsmSource(PBF))
    samples = uvilar.read_sample_set(SET)           # frames, priors, stores of a sample set
    model = uvilar.load_model("release:uvilar-demo")
    data = uvilar.open_dataset(SET, "test", model)  # a torch Dataset read as the model was trained
    rows = uvilar.predict(model, data)              # pose, σ and uncertainty per frame
"""

from __future__ import annotations

import importlib
from typing import Any

# public name → module that defines it
_EXPORTS = {
    "open_store": "uvilar.maps.store",
    "TileStore": "uvilar.maps.store",
    "build_store": "uvilar.maps.build",
    "OsmSource": "uvilar.maps.osm.reader",
    "read_sample_set": "uvilar.datasets.samples",
    "SampleSet": "uvilar.datasets.samples",
    "LocalizationDataset": "uvilar.datasets.loader",
    "build_model": "uvilar.model.registry",
    "available_models": "uvilar.model.registry",
    "LocalizationModel": "uvilar.model.contract",
    "load_model": "uvilar.api",
    "open_dataset": "uvilar.api",
    "predict": "uvilar.api",
    "evaluate_predictions": "uvilar.engine.evaluate",
    "resolve_checkpoint": "uvilar.release",
    "UvilarError": "uvilar.errors",
}
__all__ = ["__version__", *_EXPORTS]


def _version() -> str:
    """The installed distribution's version: pyproject.toml is its one source."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("uvilar")
    except PackageNotFoundError:  # a source tree that is not installed
        return "0.0.0+unknown"


def __getattr__(name: str) -> Any:
    if name == "__version__":
        globals()[name] = value = _version()
        return value
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'uvilar' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
