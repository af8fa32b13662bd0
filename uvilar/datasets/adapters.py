"""Dataset adapters as plugins: ``uvilar datasets prepare NAME`` dispatches through the registry.

The contract (what a plugin implements; the built-ins ``nuscenes``, ``kitti`` and ``custom`` are
written against it, as an Argoverse 2 adapter is)
------------------------------------------------------------------------------------------------

A distribution registers an OBJECT (not a class) under the entry-point group
``uvilar.dataset_adapters``::

    [project.entry-points."uvilar.dataset_adapters"]
    av2 = "uvilar.datasets.av2:ADAPTER"

The object satisfies :class:`DatasetAdapter`:

- ``name: str`` — the ``NAME`` of ``uvilar datasets prepare NAME`` (equal to the entry point's name);
- ``summary: str`` — one line for ``uvilar datasets adapters`` and ``--help``;
- ``extra: str | None`` — the pip extra it needs (``"av2"``), None when the core suffices; shown by
  ``uvilar datasets adapters``;
- ``options: tuple[AdapterOption, ...]`` — its own flags (``--dataroot``, ``--log`` …), declared as
  data; the CLI adds them to the subcommand beside the common ones every adapter gets (``--out``,
  ``--store``, ``--noise``, ``--noise-param``, ``--seed``, ``--odometry-param``, ``--crop-size-m``,
  ``--overwrite``, ``--quiet``), so an option must not reuse one of those flags. The value an
  option takes is keyed by :attr:`AdapterOption.key` (``--split-file`` → ``split_file``); ``path``
  values arrive absolute (resolved once against the current directory);
- ``inputs(values) -> Sequence[Path]`` — the files and folders ``values`` names that the set must
  never be written onto (its data root, a table, a split file); checked against ``--out`` before
  anything is read;
- ``read(request: AdapterRequest) -> AdapterRead`` — reads the frames (ground-truth poses in the
  stores' CRS, or in a frame ``AdapterRead.to_store`` converts into it) and says how the common tail
  (:func:`uvilar.datasets.prepare.prepare_sample_set`) writes them: source record, options record,
  data root, fixed priors, split name;
- ``report(path) -> list[str]`` — lines printed after the set at ``path`` is written (may be empty).

Rules a plugin keeps: importing the module that holds the object is cheap and never fails for a
missing extra (import optional packages inside ``read``, through :func:`uvilar.errors.require`, so
that a missing one is the ``pip install 'uvilar[EXTRA]'`` line); every user error is a
:class:`uvilar.errors.UvilarError` of one line naming the problem and the fix; inputs are opened
through :mod:`uvilar.io` (regular files, size caps). Library callers use :func:`prepare_with`
(option values by key, defaults filled in, unknown keys refused), as the CLI does.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

from uvilar.errors import UsageError, UvilarError
from uvilar.plugins import LoadFailure as LoadFailure  # re-exported: the listing commands test for it
from uvilar.plugins import entry_points

if TYPE_CHECKING:  # the CLI builds its parser from the registry: importing this module stays cheap
    from uvilar.datasets.frames import AdapterFrames, Frame, Skipped
    from uvilar.datasets.prepare import FixedPriors, PrepareOptions
    from uvilar.maps.store import TileStore

GROUP = "uvilar.dataset_adapters"
log = logging.getLogger(__name__)

OptionType = Literal["path", "str", "int", "float", "flag"]
# flags the CLI gives every adapter's subcommand; an adapter's own options may not reuse them
COMMON_FLAGS = frozenset(
    {
        "--out",
        "--store",
        "--noise",
        "--noise-param",
        "--seed",
        "--odometry-param",
        "--crop-size-m",
        "--overwrite",
        "--quiet",
        "--help",
    }
)


@dataclass(frozen=True)
class AdapterOption:
    """One flag of an adapter: ``--flag VALUE`` (``type`` path/str/int/float) or ``--flag`` (flag).

    ``repeatable``: the flag may be given several times; its value is then a list (``default``
    None when not given). ``required``: the subcommand refuses to run without it.
    """

    flag: str
    help: str
    type: OptionType = "str"
    required: bool = False
    default: Any = None
    repeatable: bool = False
    metavar: str | None = None

    @property
    def key(self) -> str:
        """The key of the value in :attr:`AdapterRequest.values`: ``--split-file`` → ``split_file``."""
        return self.flag.lstrip("-").replace("-", "_")


@dataclass(frozen=True, kw_only=True)
class AdapterRequest:
    """What an adapter's ``read`` is given.

    ``values``: option key → value (every declared option present, defaults filled in, paths
    absolute); ``stores``: store key (a location, or ``default``) → path or URL; ``noise`` /
    ``noise_params``: the noise model the set is drawn with (an adapter with recorded priors bounds
    them by its search region).
    """

    values: Mapping[str, Any]
    stores: Mapping[str, str | Path]
    noise: str = "fine"
    noise_params: Mapping[str, Any] = field(default_factory=dict)

    def store_crs(self, what: str) -> str:
        """The one CRS of the stores (an adapter that reads world coordinates projects into it);
        stores in different CRSs are a UsageError. ``what`` names the dataset in it (``KITTI``)."""
        from uvilar.datasets.prepare import shared_crs

        return shared_crs(self.stores, what)


@dataclass(frozen=True, kw_only=True)
class AdapterRead:
    """What an adapter read, and how :func:`uvilar.datasets.prepare.prepare_sample_set` writes it.

    ``frames``: the frames (:class:`uvilar.datasets.frames.AdapterFrames`); ``source``: the manifest's
    ``source`` record (``{"kind": NAME, ...}``); ``source_options``: the arguments recorded as its
    ``options``; ``data_root``: the folder the image paths are written relative to (every image must
    lie in it); ``extra_inputs``: further files read (a table, a split file), never overwritten;
    ``fixed_priors``: priors given per frame instead of drawn; ``split``: the split of frames the
    source assigns none; ``to_store``: converts a frame into its store's CRS; ``crop_size_m``: the
    crop size used when ``--crop-size-m`` is not given (None: the noise model's).
    """

    frames: AdapterFrames
    source: Mapping[str, Any]
    source_options: Mapping[str, Any]
    data_root: Path | None = None
    extra_inputs: Sequence[Path] = ()
    fixed_priors: FixedPriors | None = None
    split: str = "all"
    to_store: Callable[[Frame, TileStore], Frame] | None = None
    crop_size_m: float | None = None


@runtime_checkable
class DatasetAdapter(Protocol):
    """The object a ``uvilar.dataset_adapters`` entry point names (see the module docstring)."""

    name: str
    summary: str
    extra: str | None
    options: tuple[AdapterOption, ...]

    def inputs(self, values: Mapping[str, Any]) -> Sequence[Path]:
        """The inputs ``values`` names, which the set must never be written onto."""
        ...

    def read(self, request: AdapterRequest) -> AdapterRead:
        """Read the frames; see :class:`AdapterRead`."""
        ...

    def report(self, path: Path) -> list[str]:
        """Lines to print after the set at ``path`` was written."""
        ...


# --- the registry ------------------------------------------------------------------------------


def _entry_points() -> dict[str, EntryPoint]:
    return entry_points(GROUP)


def _load(ep: EntryPoint) -> DatasetAdapter | LoadFailure:
    try:
        obj = ep.load()
    except Exception as e:  # a broken plugin is listed with its error, never crashes the CLI
        return LoadFailure(ep.name, ep.value, f"{type(e).__name__}: {e}")
    problem = adapter_problem(obj)
    if problem is not None:
        return LoadFailure(ep.name, ep.value, problem)
    if obj.name != ep.name:
        return LoadFailure(ep.name, ep.value, f"its name is {obj.name!r}, not the entry point's {ep.name!r}")
    return obj  # type: ignore[no-any-return]


def adapter_problem(obj: Any) -> str | None:
    """Why ``obj`` does not satisfy :class:`DatasetAdapter` (None when it does)."""
    if isinstance(obj, type):
        return "the entry point names a class; it must name an adapter object (an instance)"
    for attr, kind in (("name", str), ("summary", str), ("options", tuple)):
        if not isinstance(getattr(obj, attr, None), kind):
            return f"its {attr!r} is not a {kind.__name__}"
    if not hasattr(obj, "extra") or not (obj.extra is None or isinstance(obj.extra, str)):
        return "its 'extra' is not a str or None"
    for method in ("inputs", "read", "report"):
        if not callable(getattr(obj, method, None)):
            return f"it has no {method}() method"
    for opt in obj.options:
        if not isinstance(opt, AdapterOption):
            return f"its options hold {type(opt).__name__}, not AdapterOption"
        if opt.flag in COMMON_FLAGS or not opt.flag.startswith("--"):
            return f"its option {opt.flag!r} is not a --flag of its own (the common flags are {sorted(COMMON_FLAGS)})"
    return None


def available() -> dict[str, DatasetAdapter | LoadFailure]:
    """Installed adapters by name (sorted), each loaded, or the :class:`LoadFailure` that says why not."""
    return {name: _load(ep) for name, ep in sorted(_entry_points().items())}


def get(name: str) -> DatasetAdapter:
    """The adapter registered as ``name``; an unknown name, or one whose plugin fails to load, is one
    line naming the installed adapters."""
    eps = _entry_points()
    if name not in eps:
        names = ", ".join(sorted(eps)) or "none (reinstall uvilar: pip install -e .)"
        raise UsageError(f"unknown dataset adapter {name!r}; installed: {names} (`uvilar datasets adapters`)")
    got = _load(eps[name])
    if isinstance(got, LoadFailure):
        raise UvilarError(
            f"dataset adapter {name!r} ({got.target}) does not load: {got.error}; fix or reinstall the plugin"
        )
    return got


def resolve_values(adapter: DatasetAdapter, given: Mapping[str, Any]) -> dict[str, Any]:
    """``given`` (option key → value) with every option of ``adapter`` present: defaults filled in,
    paths absolute; an unknown key or a missing required option is one line listing the keys."""
    by_key = {o.key: o for o in adapter.options}
    unknown = sorted(set(given) - set(by_key))
    if unknown:
        raise UsageError(
            f"dataset adapter {adapter.name!r} has no option {unknown[0]!r}; its options: {', '.join(sorted(by_key))}"
        )
    values: dict[str, Any] = {}
    for key, opt in by_key.items():
        value = given.get(key, opt.default)
        if value is None and opt.required:
            raise UsageError(f"dataset adapter {adapter.name!r} needs {opt.flag}: {opt.help}")
        if opt.type == "path" and value is not None:
            value = [_absolute(v) for v in value] if opt.repeatable else _absolute(value)
        values[key] = value
    return values


def _absolute(path: str | Path) -> Path:
    return Path(os.path.abspath(path))


def prepare_with(
    adapter: DatasetAdapter | str,
    out_dir: str | Path,
    stores: Mapping[str, str | Path],
    values: Mapping[str, Any],
    options: PrepareOptions | None = None,
) -> tuple[Path, list[Skipped]]:
    """Write a sample set into ``out_dir`` with ``adapter`` (an object or a registered name).

    ``values``: the adapter's option values by key (:func:`resolve_values`); ``options``: the common
    settings (noise, seed, crop size, overwrite …; the adapter's :class:`AdapterRead` fills in the
    source record, data root, priors and split). ``out_dir`` is checked against the stores and the
    adapter's inputs before anything is read. Returns (path, skipped frames).
    """
    from dataclasses import replace

    from uvilar.datasets.output import check_set_output
    from uvilar.datasets.prepare import PrepareOptions, prepare_sample_set
    from uvilar.maps.store import is_url

    ad = get(adapter) if isinstance(adapter, str) else adapter
    opts = options or PrepareOptions()
    resolved = resolve_values(ad, values)
    local = [p for p in stores.values() if not is_url(p)]
    check_set_output(
        out_dir, overwrite=opts.overwrite, inputs=[*local, *ad.inputs(resolved)], stores=local
    )  # before any reading; prepare_sample_set checks again with the images
    got = ad.read(AdapterRequest(values=resolved, stores=stores, noise=opts.noise, noise_params=opts.noise_params))
    opts = replace(
        opts,
        source=dict(got.source),
        source_options=dict(got.source_options),
        data_root=got.data_root,
        extra_inputs=[*opts.extra_inputs, *got.extra_inputs],
        fixed_priors=got.fixed_priors if got.fixed_priors is not None else opts.fixed_priors,
        split=got.split,
        to_store=got.to_store,
        crop_size_m=opts.crop_size_m if opts.crop_size_m is not None else got.crop_size_m,
    )
    return prepare_sample_set(out_dir, got.frames, stores, opts)


# --- the built-in adapters ---------------------------------------------------------------------


class NuScenesAdapter:
    """nuScenes keyframes from the devkit's tables (:mod:`uvilar.datasets.nuscenes`)."""

    name = "nuscenes"
    summary = "nuScenes keyframes (real devkit tables)"
    extra: str | None = "nuscenes"
    options = (
        AdapterOption("--dataroot", "the nuScenes folder (holding v1.0-*/ and samples/)", "path", required=True),
        AdapterOption("--version", "table version", default="v1.0-mini"),
        AdapterOption("--cameras", "comma-separated channels or 'all'", default="CAM_FRONT"),
        AdapterOption("--split", "official split(s) to keep, repeatable", repeatable=True),
        AdapterOption("--scene", "scene name(s) to keep, repeatable", repeatable=True),
    )

    def inputs(self, values: Mapping[str, Any]) -> Sequence[Path]:
        return [values["dataroot"]]

    def read(self, request: AdapterRequest) -> AdapterRead:
        from uvilar.datasets.nuscenes import nuscenes_frames
        from uvilar.datasets.prepare import nuscenes_to_store

        v = request.values
        frames = nuscenes_frames(
            v["dataroot"], v["version"], cameras=v["cameras"], splits=v["split"], scenes=v["scene"]
        )
        options = {
            "dataroot": str(v["dataroot"]),
            "version": v["version"],
            "cameras": v["cameras"],
            "splits": v["split"],
            "scenes": v["scene"],
            "reference_sensor": "LIDAR_TOP",
        }
        return AdapterRead(
            frames=frames,
            source={"kind": "nuscenes", "version": v["version"]},
            source_options=options,
            data_root=v["dataroot"],
            to_store=nuscenes_to_store,
        )

    def report(self, path: Path) -> list[str]:
        return []


class KittiAdapter:
    """KITTI raw drives: OXTS poses and camera 2 (:mod:`uvilar.datasets.kitti`)."""

    name = "kitti"
    summary = "KITTI raw drives (OXTS + camera 2)"
    extra: str | None = None
    options = (
        AdapterOption("--root", "folder holding the <date>/ folders", "path", required=True),
        AdapterOption("--drive", "drive folder name(s), repeatable", repeatable=True),
        AdapterOption("--split-file", "OrienterNet / Shi et al. split file; its shifts become the priors", "path"),
        AdapterOption("--split-name", "split name recorded (default: split file stem or 'all')"),
        AdapterOption("--max-shift-m", "split-file shift scale (default 20)", "float", default=20.0),
        AdapterOption("--max-yaw-deg", "split-file theta scale (default 10)", "float", default=10.0),
        AdapterOption("--step", "keep every n-th frame (default 1)", "int", default=1),
    )

    def inputs(self, values: Mapping[str, Any]) -> Sequence[Path]:
        return [p for p in (values["root"], values["split_file"]) if p is not None]

    def read(self, request: AdapterRequest) -> AdapterRead:
        from uvilar.datasets.kitti import kitti_frames, split_file_crop_size_m, split_file_priors

        v = request.values
        frames = kitti_frames(
            v["root"],
            request.store_crs("KITTI"),
            drives=v["drive"],
            split_file=v["split_file"],
            max_shift_m=v["max_shift_m"],
            max_yaw_deg=v["max_yaw_deg"],
            step=v["step"],
        )
        fixed = None
        if frames.priors is not None:
            fixed = split_file_priors(frames.priors, v["split_file"], v["max_shift_m"], v["max_yaw_deg"])
        options = {
            "root": str(v["root"]),
            "drives": v["drive"],
            "split_file": None if v["split_file"] is None else str(v["split_file"]),
            "step": v["step"],
            "camera": "image_02",
        }
        return AdapterRead(
            frames=frames,
            source={"kind": "kitti"},
            source_options=options,
            data_root=v["root"],
            extra_inputs=[v["split_file"]] if v["split_file"] else [],
            fixed_priors=fixed,
            split=v["split_name"] or (v["split_file"].stem if v["split_file"] else "all"),
            crop_size_m=None if fixed is None else split_file_crop_size_m(fixed),
        )

    def report(self, path: Path) -> list[str]:
        return []


class CustomAdapter:
    """Your own data: a CSV/JSON table of images, cameras and poses (:mod:`uvilar.datasets.custom`)."""

    name = "custom"
    summary = "your own data: a CSV/JSON table (see uvilar.datasets.custom)"
    extra: str | None = None
    options = (
        AdapterOption("--table", "the CSV or JSON table of frames", "path", required=True),
        AdapterOption("--split-name", "split name recorded (default 'all')", default="all"),
        AdapterOption(
            "--data-root",
            "the folder every image of the table lies in (default: the table's folder); images outside it are refused",
            "path",
            metavar="DIR",
        ),
    )

    def _root(self, values: Mapping[str, Any]) -> Path:
        root: Path = values["data_root"] or values["table"].parent
        if not root.is_dir():
            raise UvilarError(f"--data-root {root} is not a folder; pass the folder the table's images lie in")
        return root

    def inputs(self, values: Mapping[str, Any]) -> Sequence[Path]:
        return [self._root(values), values["table"]]

    def read(self, request: AdapterRequest) -> AdapterRead:
        from uvilar.datasets.custom import custom_frames, recorded_priors

        v = request.values
        root = self._root(v)
        table = custom_frames(v["table"], request.store_crs("custom-data"), data_root=root)
        # a GNSS log: its priors, bounded by the --noise preset's search region
        fixed = recorded_priors(table, v["table"], request.noise, dict(request.noise_params))
        return AdapterRead(
            frames=table,
            source={"kind": "custom", "table": str(v["table"])},
            source_options={"table": str(v["table"])},
            data_root=root,
            extra_inputs=[v["table"]],
            fixed_priors=fixed,
            split=v["split_name"],
        )

    def report(self, path: Path) -> list[str]:
        from uvilar.datasets.custom import recorded_prior_summary
        from uvilar.datasets.samples import read_manifest

        if read_manifest(path)["noise"]["name"] != "recorded":
            return []
        s = recorded_prior_summary(path)
        r, y = s.search_radius_m, s.search_yaw_deg
        lines = [
            f"priors: recorded (GNSS log) for all {s.num_samples} samples, {s.with_sigma} with a σ; search region "
            f"{s.sigma_search_factor:g}σ within ±{r:g} m / ±{y:g}° (the {s.bounds_from!r} preset)"
            + (
                f"; {s.cut_to_bounds} frames' 3σ is wider and was cut to it (a wider preset: --noise reloc)"
                if s.cut_to_bounds
                else ""
            )
        ]
        if s.num_with_gt != s.num_samples:
            lines.append(
                f"ground truth: {s.num_with_gt} of {s.num_samples} samples (`uvilar infer` predicts all; "
                "`uvilar evaluate` scores only those with ground truth; training needs it for every sample)"
            )
        return lines


NUSCENES = NuScenesAdapter()
KITTI = KittiAdapter()
CUSTOM = CustomAdapter()
