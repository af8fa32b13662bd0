"""HD-map taxonomies: which nuScenes map-expansion layers feed which raster channel.

A taxonomy is a JSON file (default: ``uvilar/maps/taxonomies/nuscenes-hd.json``, whose
``description`` documents the extractors); users pass their own with ``--taxonomy FILE``,
e.g. to merge layers into one channel or change line widths. Its classes and rules are
written into the store through :class:`uvilar.maps.taxonomy.ClassInfo`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from uvilar.errors import UvilarError
from uvilar.maps.taxonomy import (
    ClassInfo,
    check_color,
    check_width_m,
    class_entries,
    read_taxonomy_file,
)

POLYGON_LAYERS = (
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "lane_connector",
)
LINE_LAYERS = ("road_divider", "lane_divider", "traffic_light")
CENTRELINE_LAYERS = ("lane", "lane_connector")
# extractor → (layers it accepts, store kind, whether it needs width_m)
EXTRACTORS: dict[str, tuple[tuple[str, ...], str, bool]] = {
    "polygons": (POLYGON_LAYERS, "area", False),
    "lines": (LINE_LAYERS, "line", True),
    "centrelines": (CENTRELINE_LAYERS, "line", True),
    "outline": (POLYGON_LAYERS, "line", True),
}
_CLASS_KEYS = {"name", "kind", "color", "rules"}
_RULE_KEYS = {"extract", "layers", "width_m", "discretization_m"}
DEFAULT_DISCRETIZATION_M = 0.25


@dataclass(frozen=True)
class HDClass:
    """One channel: the extractor, the devkit layers it reads and the drawn line width."""

    name: str
    extract: str
    layers: tuple[str, ...]
    width_m: float = 0.0
    discretization_m: float = DEFAULT_DISCRETIZATION_M
    color: str = "#888888"

    @property
    def kind(self) -> str:
        return EXTRACTORS[self.extract][1]

    def info(self) -> ClassInfo:
        rules: dict[str, Any] = {"extract": self.extract, "layers": list(self.layers)}
        if self.kind == "line":
            rules["width_m"] = self.width_m
        if self.extract == "centrelines":
            rules["discretization_m"] = self.discretization_m
        return ClassInfo(self.name, self.kind, rules, self.color)


@dataclass(frozen=True)
class HDTaxonomy:
    """Ordered HD-map classes; ``hd_classes[i]`` (how it is extracted) feeds store channel ``i``,
    recorded as ``classes[i]`` (its :class:`ClassInfo`, as :attr:`Taxonomy.classes
    <uvilar.maps.taxonomy.Taxonomy.classes>` holds for OSM)."""

    name: str
    version: int | None
    hd_classes: tuple[HDClass, ...]

    @property
    def classes(self) -> tuple[ClassInfo, ...]:
        """The store's channels, in order (what every taxonomy's ``classes`` holds)."""
        return tuple(c.info() for c in self.hd_classes)

    @property
    def class_names(self) -> list[str]:
        return [c.name for c in self.hd_classes]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], origin: str = "<dict>") -> HDTaxonomy:
        def bad(msg: str) -> UvilarError:
            return UvilarError(f"invalid HD-map taxonomy {origin}: {msg}")

        classes: list[HDClass] = []
        for c, name in class_entries(d, _CLASS_KEYS, bad):
            r = c.get("rules")
            if not isinstance(r, Mapping):
                raise bad(f"class {name!r} needs a 'rules' object")
            unknown = set(r) - _RULE_KEYS
            if unknown:
                raise bad(f"class {name!r} rules have unknown keys {sorted(unknown)}; allowed: {sorted(_RULE_KEYS)}")
            extract = r.get("extract")
            if extract not in EXTRACTORS:
                raise bad(f"class {name!r} has extract {extract!r}; allowed: {sorted(EXTRACTORS)}")
            allowed, kind, needs_width = EXTRACTORS[extract]
            layers = r.get("layers")
            if isinstance(layers, str):
                layers = [layers]
            if not isinstance(layers, list) or not layers:
                raise bad(f"class {name!r} needs a non-empty 'layers' list")
            wrong = [x for x in layers if x not in allowed]
            if wrong:
                raise bad(f"class {name!r}: extract {extract!r} cannot read layers {wrong}; allowed: {list(allowed)}")
            if c.get("kind", kind) != kind:
                raise bad(f"class {name!r} has kind {c['kind']!r} but extract {extract!r} makes {kind!r}")
            at = f"invalid HD-map taxonomy {origin}: class {name!r}"
            if needs_width and not r.get("width_m"):
                raise bad(f"class {name!r}: extract {extract!r} needs 'width_m' > 0 (metres)")
            width = check_width_m(r.get("width_m", 0.0), f"{at} 'width_m'", zero_ok=not needs_width)
            step = check_width_m(
                r.get("discretization_m", DEFAULT_DISCRETIZATION_M), f"{at} 'discretization_m'", zero_ok=False
            )
            color = check_color(c.get("color", "#888888"), at)
            classes.append(HDClass(name, str(extract), tuple(layers), width, step, color))
        version = d.get("version")
        return cls(str(d.get("name", origin)), int(version) if version is not None else None, tuple(classes))

    @classmethod
    def from_file(cls, path: str | Path) -> HDTaxonomy:
        return cls.from_dict(read_taxonomy_file(path), origin=str(path))


def default_hd_taxonomy() -> HDTaxonomy:
    """The documented default HD-map taxonomy (``nuscenes-hd.json``)."""
    text = resources.files("uvilar.maps").joinpath("taxonomies/nuscenes-hd.json").read_text()
    return HDTaxonomy.from_dict(json.loads(text), origin="nuscenes-hd")
