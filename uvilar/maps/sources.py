"""Map sources as plugins: ``uvilar maps build --source NAME INPUT`` opens INPUT through the registry.

A distribution registers an OBJECT (not a class) under the entry-point group ``uvilar.map_sources``::

    [project.entry-points."uvilar.map_sources"]
    mysource = "mypackage.maps:SOURCE"

The object satisfies :class:`MapSourcePlugin`: ``name`` (the ``--source`` value, equal to the entry
point's name), ``summary`` (one line for ``uvilar maps sources``), ``suffixes`` (file endings it claims
when ``--source`` is not given; ``()``: never detected), ``extra`` (the pip extra it needs, None for
the core) and ``open(path, *, taxonomy, crs, bbox_lonlat, options) -> FeatureSource``
(:class:`uvilar.maps.features.FeatureSource`), which checks its input and its ``options`` (the
``--source-option KEY=VALUE`` pairs; an unknown key is one line listing the keys it accepts:
:func:`check_options`). The shared build (:func:`uvilar.maps.build.build_store`) does the rest.

Built-ins (``osm``, ``nuscenes``, ``geojson``) are registered through the same entry points in
uvilar's ``pyproject.toml``. Nothing is imported until :func:`available` or :func:`get` is called;
a plugin that fails to load is listed as a :class:`LoadFailure`, never crashes the listing.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Protocol, runtime_checkable

from uvilar.errors import MissingDependencyError, UsageError, UvilarError
from uvilar.io import brief, short
from uvilar.maps.features import FeatureSource
from uvilar.plugins import LoadFailure as LoadFailure  # re-exported: the listing commands test for it
from uvilar.plugins import entry_points

GROUP = "uvilar.map_sources"
log = logging.getLogger(__name__)


@runtime_checkable
class MapSourcePlugin(Protocol):
    """The object a ``uvilar.map_sources`` entry point names (see the module docstring)."""

    name: str
    summary: str
    suffixes: tuple[str, ...]
    extra: str | None

    def open(
        self,
        path: Path,
        *,
        taxonomy: Path | None,
        crs: str | None,
        bbox_lonlat: tuple[float, float, float, float] | None,
        options: Mapping[str, str],
    ) -> FeatureSource:
        """The feature source over ``path``; bad input is a one-line :class:`UvilarError`."""
        ...


def _entry_points() -> dict[str, EntryPoint]:
    return entry_points(GROUP)


def plugin_problem(obj: object) -> str | None:
    """Why ``obj`` does not satisfy :class:`MapSourcePlugin` (None when it does)."""
    if isinstance(obj, type):
        return "the entry point names a class; it must name a source object (an instance)"
    for attr in ("name", "summary"):
        if not isinstance(getattr(obj, attr, None), str):
            return f"its {attr!r} is not a str"
    suffixes = getattr(obj, "suffixes", None)
    if not (isinstance(suffixes, tuple) and all(isinstance(s, str) and s for s in suffixes)):
        return "its 'suffixes' is not a tuple of non-empty str"
    extra = getattr(obj, "extra", "")
    if not (extra is None or isinstance(extra, str)):
        return "its 'extra' is not a str or None"
    if not callable(getattr(obj, "open", None)):
        return "it has no open() method"
    return None


def _load(ep: EntryPoint) -> MapSourcePlugin | LoadFailure:
    try:
        obj = ep.load()
    except Exception as e:  # a broken plugin is listed with its error
        return LoadFailure(ep.name, ep.value, f"{type(e).__name__}: {e}")
    problem = plugin_problem(obj)
    if problem is None and obj.name != ep.name:
        problem = f"its name is {obj.name!r}, not the entry point's {ep.name!r}"
    if problem is not None:
        return LoadFailure(ep.name, ep.value, problem)
    plugin: MapSourcePlugin = obj
    return plugin


def available() -> dict[str, MapSourcePlugin | LoadFailure]:
    """Installed sources by name (sorted), each loaded, or the :class:`LoadFailure` saying why not."""
    return {name: _load(ep) for name, ep in sorted(_entry_points().items())}


def get(name: str) -> MapSourcePlugin:
    """The source registered as ``name``; an unknown name is one line listing the installed ones."""
    eps = _entry_points()
    if name not in eps:
        names = ", ".join(sorted(eps)) or "none (reinstall uvilar: pip install -e .)"
        raise UsageError(f"unknown map source {brief(name)}; installed: {names} (`uvilar maps sources`)")
    got = _load(eps[name])
    if isinstance(got, LoadFailure):
        raise UvilarError(f"map source {name!r} ({got.target}) does not load: {got.error}; fix or reinstall the plugin")
    return got


def detect(path: str | Path) -> MapSourcePlugin:
    """The source whose suffix ends ``path``'s name (the longest match wins: ``.osm.pbf`` before
    ``.pbf``); none is a one-line error asking for ``--source``."""
    name = Path(path).name.lower()
    best: tuple[int, MapSourcePlugin] | None = None
    for plugin in available().values():
        if isinstance(plugin, LoadFailure):
            continue
        for suffix in plugin.suffixes:
            if name.endswith(suffix.lower()) and (best is None or len(suffix) > best[0]):
                best = (len(suffix), plugin)
    if best is None:
        claimed = sorted(
            {s for p in available().values() if not isinstance(p, LoadFailure) for s in p.suffixes}, key=len
        )
        raise UsageError(
            f"no map source claims the file type of {short(Path(path).name)} (known endings: "
            f"{', '.join(claimed)}); name one with --source NAME (`uvilar maps sources`)"
        )
    return best[1]


def parse_options(items: Iterable[str]) -> dict[str, str]:
    """``--source-option KEY=VALUE`` items → dict; a malformed or repeated one is a UsageError."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UsageError(
                f"--source-option {short(item)} is not KEY=VALUE, e.g. --source-option class-attribute=kind"
            )
        if key in out:
            raise UsageError(f"--source-option {key!r} given twice")
        out[key] = value
    return out


def check_options(source: str, options: Mapping[str, str], accepted: Sequence[str]) -> None:
    """Refuse, in one line listing the accepted keys, an option ``source`` does not take."""
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        takes = ", ".join(accepted) if accepted else "none"
        raise UsageError(f"map source {source!r} has no option {brief(unknown[0])}; it accepts: {takes}")


def open_source(
    path: str | Path,
    name: str | None = None,
    *,
    taxonomy: Path | None = None,
    crs: str | None = None,
    bbox_lonlat: tuple[float, float, float, float] | None = None,
    options: Mapping[str, str] | None = None,
) -> FeatureSource:
    """Open ``path`` with the source ``name`` (None: by its suffix, :func:`detect`).

    A plugin whose optional dependency is missing (an ImportError from ``open``) is one line
    naming the extra that installs it."""
    plugin = get(name) if name is not None else detect(path)
    try:
        return plugin.open(Path(path), taxonomy=taxonomy, crs=crs, bbox_lonlat=bbox_lonlat, options=dict(options or {}))
    except ImportError as e:
        if plugin.extra is None:
            raise
        raise MissingDependencyError(
            f"map source {plugin.name!r} needs {e.name or 'a package'}, which is not installed; install it with: "
            f"pip install 'uvilar[{plugin.extra}]'"
        ) from e
