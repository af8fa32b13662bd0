"""Tile-store metadata and layout: classes, grid, pyramid levels, versions (format 1 and 2).

The ``uvilar`` attributes of the store group (:class:`StoreMetadata`) and the arrays a new
store is created with (:func:`create_level_arrays`); reading them needs nothing else.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zarr
from zarr.codecs import ZstdCodec

from uvilar.errors import UvilarError, require
from uvilar.io import read_input_bytes, short
from uvilar.maps.grid import Grid
from uvilar.maps.shards import CHUNK_PX, LEVEL_FACTORS, OVERVIEW_FACTOR, SHARD_PX, level_array_name
from uvilar.maps.taxonomy import ClassInfo

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
V1_LEVELS = (1, OVERVIEW_FACTOR)
V2_LEVELS = (*LEVEL_FACTORS, OVERVIEW_FACTOR)


@dataclass(frozen=True)
class StoreMetadata:
    """Everything needed to use a store; written to the group attributes under ``uvilar``."""

    crs: str  # pyproj-readable (PROJ string or WKT)
    grid: Grid
    classes: tuple[ClassInfo, ...]
    source: dict[str, Any]  # {"kind": "osm"|"nuscenes", "path": ..., "sha256": ..., ...}
    builder_version: str
    build_time: str
    options: dict[str, Any]
    rows: str = "north_to_south"
    format_version: int = FORMAT_VERSION
    complete: bool = False
    stats: dict[str, Any] = field(default_factory=dict)
    levels: tuple[int, ...] = V2_LEVELS  # area-average factors of the arrays, 1 = full resolution

    @property
    def class_names(self) -> list[str]:
        return [c.name for c in self.classes]

    def to_dict(self) -> dict[str, Any]:
        return {
            "format_version": self.format_version,
            "complete": self.complete,
            "crs": self.crs,
            "grid": self.grid.to_dict(),
            "rows": self.rows,
            "pixel_centre_offset": 0.5,
            "classes": [c.to_dict() for c in self.classes],
            "levels": [
                {"factor": f, "array": level_array_name(f), "resolution_m": self.grid.resolution_m * f}
                for f in self.levels
            ],
            "source": self.source,
            "builder_version": self.builder_version,
            "build_time": self.build_time,
            "options": self.options,
            "stats": self.stats,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StoreMetadata:
        levels = tuple(int(lv["factor"]) for lv in d["levels"]) if "levels" in d else V1_LEVELS
        return cls(
            crs=str(d["crs"]),
            grid=Grid.from_dict(d["grid"]),
            classes=tuple(ClassInfo.from_dict(c) for c in d["classes"]),
            source=dict(d.get("source", {})),
            builder_version=str(d.get("builder_version", "")),
            build_time=str(d.get("build_time", "")),
            options=dict(d.get("options", {})),
            rows=str(d.get("rows", "north_to_south")),
            format_version=int(d["format_version"]),
            complete=bool(d.get("complete", False)),
            stats=dict(d.get("stats", {})),
            levels=levels,
        )


@dataclass(frozen=True)
class Level:
    """One array of the pyramid: coverage area-averaged ``factor``× on its own pixel grid."""

    factor: int
    array: str
    grid: Grid  # same origin as the store; resolution × factor; size rounded up
    shard_px: int | None  # None: plain chunks (the overview)


def level_grid(grid: Grid, factor: int) -> Grid:
    return Grid(
        grid.origin_x_m,
        grid.origin_y_m,
        grid.resolution_m * factor,
        -(-grid.width_px // factor),
        -(-grid.height_px // factor),
    )


def create_level_arrays(group: zarr.Group, num_classes: int, grid: Grid, factors: tuple[int, ...] = V2_LEVELS) -> None:
    """Create the (empty) arrays of a new store: sharded levels and the plain 8× overview.

    Shards of every level cover the same world square (one build block), so a block
    writes exactly one shard (or chunk) of each and blocks never share a file.
    """
    for f in factors:
        g = level_grid(grid, f)
        sharded = f != OVERVIEW_FACTOR
        group.create_array(
            level_array_name(f),
            shape=(num_classes, g.height_px, g.width_px),
            dtype="uint8",
            chunks=(1, CHUNK_PX, CHUNK_PX) if sharded else (num_classes, SHARD_PX // f, SHARD_PX // f),
            shards=(num_classes, SHARD_PX // f, SHARD_PX // f) if sharded else None,
            fill_value=0,
            compressors=ZstdCodec(level=1, checksum=True),
            config={"write_empty_chunks": False},
            dimension_names=("class", "row", "col"),
        )


def is_url(path: str | Path) -> bool:
    """True for fsspec URLs (``s3://…``, ``file://…``); local stores are plain paths."""
    return isinstance(path, str) and "://" in path


# URL protocols whose fsspec filesystem the ``uvilar[remote]`` extra installs
REMOTE_FILESYSTEMS = {"s3": "s3fs", "s3a": "s3fs"}


def require_url_support(url: str) -> None:
    """Check that fsspec, and the filesystem behind ``url``'s protocol, are installed: a
    missing one is a UvilarError naming the extra (``uvilar[remote]``) or package to install."""
    protocol = url.split("://", 1)[0].lower()
    fsspec = require("fsspec", "remote", f"opening the tile store {url} by URL")
    package = REMOTE_FILESYSTEMS.get(protocol)
    if package is not None:
        require(package, "remote", f"{protocol}:// tile stores")
        return
    try:
        fsspec.get_filesystem_class(protocol)
    except ImportError as e:  # fsspec knows the protocol and names its package, e.g. gcsfs for gs://
        raise UvilarError(
            f"{protocol}:// tile stores need a filesystem package that is not installed "
            f"(fsspec: {e}); install that package"
        ) from None
    except ValueError:
        raise UvilarError(
            f"{url}: fsspec knows no protocol {protocol!r}; give a local path or a URL "
            "such as s3://bucket/store.zarr or file:///abs/path/store.zarr"
        ) from None


# URL schemes a remote store may use once remote stores are allowed (UVILAR_REMOTE_SCHEMES, a
# comma-separated list, replaces them: plain http or memory only if listed there); file:// is this disk
REMOTE_SCHEMES = ("s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "https", "file")
ALLOW_REMOTE_ENV = "UVILAR_ALLOW_REMOTE_STORES"
REMOTE_SCHEMES_ENV = "UVILAR_REMOTE_SCHEMES"


def remote_schemes() -> tuple[str, ...]:
    """The URL schemes remote stores may use: ``UVILAR_REMOTE_SCHEMES`` if set, else ``REMOTE_SCHEMES``."""
    listed = os.environ.get(REMOTE_SCHEMES_ENV)
    if listed is None:
        return REMOTE_SCHEMES
    return tuple(x.strip().lower() for x in listed.split(",") if x.strip())


def check_remote_allowed(url: str, allow_remote: bool = False) -> None:
    """Refuse a store given by URL (any ``scheme://``) unless remote stores are allowed (``allow_remote``
    or ``UVILAR_ALLOW_REMOTE_STORES=1``) and its scheme is listed (:func:`remote_schemes`): a shared
    file that names a store must not make uvilar open connections the user did not ask for."""
    scheme = url.split("://", 1)[0].lower()
    shown = short(url, 120)
    if not (allow_remote or os.environ.get(ALLOW_REMOTE_ENV) == "1"):
        raise UvilarError(
            f"tile store {shown} is a URL ({scheme}://): remote stores are opened only when "
            f"allowed; set {ALLOW_REMOTE_ENV}=1 (or pass allow_remote=True), or give a local path"
        )
    schemes = remote_schemes()
    if scheme not in schemes:
        raise UvilarError(
            f"tile store {shown}: the URL scheme {scheme}:// is not one remote stores may use "
            f"({', '.join(schemes) or 'none'}); list it in {REMOTE_SCHEMES_ENV} (e.g. "
            f"{REMOTE_SCHEMES_ENV}={','.join((*schemes, scheme))}) or give a local path"
        )


def read_metadata(path: str | Path, *, allow_remote: bool = False) -> StoreMetadata:
    """Read and validate a store's metadata without opening its array (a path, or an fsspec URL
    where remote stores are allowed: :func:`check_remote_allowed`)."""
    p = path if is_url(path) else Path(path)
    if is_url(path):
        require_url_support(str(path))  # what is installed: no connection yet
        check_remote_allowed(str(path), allow_remote)
        try:
            attrs = zarr.open_group(str(path), mode="r").attrs.asdict().get("uvilar")
        except (FileNotFoundError, KeyError, ValueError) as e:
            raise UvilarError(f"{path} is not a uvilar tile store ({e}); check the URL") from None
        if not isinstance(attrs, dict):
            raise UvilarError(f"{path} is a zarr group but not a uvilar tile store; rebuild it")
    else:
        assert isinstance(p, Path)
        meta_file = p / "zarr.json"
        if not meta_file.is_file():
            raise UvilarError(f"{p} is not a uvilar tile store (no zarr.json); build one with `uvilar maps build`")
        try:
            # only a regular file of a bounded size is read (a FIFO in a shared store must not hang us)
            text = read_input_bytes(meta_file, "json", "tile-store metadata").decode("utf-8")
            attrs = json.loads(text)["attributes"]["uvilar"]
        except (KeyError, TypeError, ValueError, RecursionError) as e:  # ValueError: bad JSON or not UTF-8
            raise UvilarError(
                f"{p} is not a uvilar tile store: its zarr.json has no readable uvilar "
                f"metadata ({type(e).__name__}: {e}); rebuild it with `uvilar maps build "
                "--force`"
            ) from None
        except OSError as e:
            raise UvilarError(f"cannot read {meta_file}: {e.strerror}; check the store's permissions") from None
        if not isinstance(attrs, dict):
            raise UvilarError(
                f"{p} is a zarr group but not a uvilar tile store; rebuild it with `uvilar maps build --force`"
            )
    version = attrs.get("format_version")
    if version not in READABLE_VERSIONS:
        raise UvilarError(
            f"{p} has tile-store format version {version}, this uvilar reads versions "
            f"{' and '.join(map(str, READABLE_VERSIONS))}; rebuild it with `uvilar maps build --force`"
        )
    try:
        meta = StoreMetadata.from_dict(attrs)
    except (KeyError, TypeError, ValueError) as e:
        raise UvilarError(
            f"{p} has damaged tile-store metadata ({type(e).__name__}: {e}); rebuild it with "
            "`uvilar maps build --force`"
        ) from None
    if not meta.complete:
        raise UvilarError(f"{p} is an incomplete tile store (its build did not finish); rerun `uvilar maps build`")
    return meta


def write_metadata(group: zarr.Group, metadata: StoreMetadata) -> None:
    """Write (or replace) the ``uvilar`` attributes of a store group."""
    group.attrs.update({"uvilar": metadata.to_dict()})
