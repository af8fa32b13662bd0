"""What the three plugin registries share (models: :mod:`uvilar.model.registry`, map sources:
:mod:`uvilar.maps.sources`, dataset adapters: :mod:`uvilar.datasets.adapters`): reading an entry-point
group, and the record of a plugin that did not load. Imports nothing heavy: the CLI builds its parser
from the registries."""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import EntryPoint, distributions


def entry_points(group: str) -> dict[str, EntryPoint]:
    """The entry points of ``group`` over *every* distribution on sys.path, the first of each name winning.

    ``importlib.metadata.entry_points`` keeps only the first distribution of each name, so a stale
    ``uvilar.egg-info`` in the working directory would hide the installed plugins.
    """
    found: dict[str, EntryPoint] = {}
    for dist in distributions():
        for ep in dist.entry_points:
            if ep.group == group and ep.name not in found:
                found[ep.name] = ep
    return found


@dataclass(frozen=True)
class LoadFailure:
    """An installed plugin whose entry point did not load, and why (the listing commands show it)."""

    name: str
    target: str
    error: str
