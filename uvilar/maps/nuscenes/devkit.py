"""Open a nuScenes map expansion with the real devkit, turning its failures into clear errors.

``nuscenes.map_expansion.map_api.NuScenesMap`` asserts on unknown map names, raises a
bare ``Exception`` for old versions and ``KeyError`` for missing layers; users get a
:class:`UvilarError` that names the file, the problem and the fix instead.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from uvilar.errors import UvilarError, require
from uvilar.maps.nuscenes.crs import MAP_NAMES, check_map_name

if TYPE_CHECKING:
    from nuscenes.map_expansion.map_api import NuScenesMap

# The devkit (1.2.0) reads expansion versions >= 1.3 of format 1; the published one is 1.3.
MIN_VERSION = (1, 3)
SUPPORTED_MAJOR = 1
_VERSION = re.compile(r"^\s*(\d+)\.(\d+)")
# the layers NuScenesMap reads (a missing one raises KeyError with its name)
EXPANSION_LAYERS = frozenset(
    {
        "canvas_edge",
        "polygon",
        "line",
        "node",
        "drivable_area",
        "road_segment",
        "road_block",
        "lane",
        "ped_crossing",
        "walkway",
        "stop_line",
        "carpark_area",
        "road_divider",
        "lane_divider",
        "traffic_light",
        "arcline_path_3",
        "connectivity",
        "lane_connector",
    }
)
DOWNLOAD_HINT = (
    "download the nuScenes map expansion pack v1.3 from https://www.nuscenes.org/download and "
    "unpack it into DATAROOT/maps/"
)


def devkit(module: str, feature: str = "nuScenes HD maps (maps build --nuscenes)") -> ModuleType:
    """A nuscenes-devkit module (the optional ``uvilar[nuscenes]`` extra), imported on first use."""
    return require(module, "nuscenes", feature, package="nuscenes-devkit")


def expansion_path(dataroot: str | Path, map_name: str) -> Path:
    """``DATAROOT/maps/expansion/<map_name>.json`` (the devkit's layout)."""
    return Path(dataroot) / "maps" / "expansion" / f"{check_map_name(map_name)}.json"


def resolve_map_names(map_name: str) -> list[str]:
    """``'all'`` → the four nuScenes maps; a map name → itself (validated)."""
    if map_name == "all":
        return list(MAP_NAMES)
    return [check_map_name(map_name)]


def parse_version(version: object) -> tuple[int, int]:
    """'1.3' → (1, 3); raises UvilarError for anything else."""
    m = _VERSION.match(str(version))
    if not m:
        raise UvilarError(f"map expansion version {version!r} is not of the form MAJOR.MINOR")
    return int(m.group(1)), int(m.group(2))


def check_files(dataroot: str | Path, map_names: list[str]) -> None:
    """Raise one UvilarError naming every missing ``maps/expansion/<name>.json``."""
    missing = [str(expansion_path(dataroot, n)) for n in map_names if not expansion_path(dataroot, n).is_file()]
    if missing:
        where = "" if Path(dataroot).is_dir() else f" (the dataroot {dataroot} does not exist)"
        raise UvilarError(f"no map expansion file {', '.join(missing)}{where}; {DOWNLOAD_HINT}")


def load_map(dataroot: str | Path, map_name: str) -> NuScenesMap:
    """Load one map through the devkit after checking the name, the file and its version."""
    path = expansion_path(dataroot, map_name)
    check_files(dataroot, [map_name])
    map_api = devkit("nuscenes.map_expansion.map_api")
    try:
        nmap = map_api.NuScenesMap(dataroot=str(dataroot), map_name=map_name)
    except json.JSONDecodeError as e:
        raise UvilarError(f"{path} is not valid JSON ({e}); re-download the map expansion pack") from None
    except KeyError as e:
        key = e.args[0] if e.args else ""
        if key in EXPANSION_LAYERS:
            raise UvilarError(
                f"{path} lacks the layer {key!r}, so it is not a nuScenes map expansion v1.3 file; {DOWNLOAD_HINT}"
            ) from None
        raise UvilarError(
            f"{path} is inconsistent: a record lacks or refers to a missing {key!r} "
            f"(a field or a token); re-download it or regenerate it"
        ) from None
    except Exception as e:
        # the devkit signals an old version with a bare Exception
        if "outdated map version" in str(e):
            raise UvilarError(
                f"{path} is a map expansion older than version "
                f"{MIN_VERSION[0]}.{MIN_VERSION[1]}, which nuscenes-devkit no longer reads; "
                f"{DOWNLOAD_HINT}"
            ) from None
        raise
    version = parse_version(nmap.version)
    if version[0] != SUPPORTED_MAJOR or version < MIN_VERSION:
        raise UvilarError(
            f"{path} has map expansion version {nmap.version!r}; this uvilar reads versions "
            f"{MIN_VERSION[0]}.{MIN_VERSION[1]} to {SUPPORTED_MAJOR}.x; {DOWNLOAD_HINT}"
        )
    return nmap
