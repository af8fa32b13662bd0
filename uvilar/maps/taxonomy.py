"""Class taxonomies: data that says which source elements feed which raster channel.

A taxonomy is a JSON file (the default: ``taxonomies/osm-navigation.json``); users pass
their own with ``--taxonomy FILE``. Its classes and rules are written into the store as
:class:`ClassInfo` records, the channel type every map stage shares (sources, builder, store).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from uvilar.errors import UvilarError
from uvilar.io import read_input_text, short

GEOMETRIES = ("line", "area", "point")
_RULE_KEYS = {"geometry", "tags", "width_m", "outline_m", "width"}
_WIDTH_KEYS = {"tag", "lanes_tag", "lane_width_m", "by", "defaults_m", "default_m"}
_CLASS_KEYS = {"name", "kind", "color", "rules"}
_NUMBER = re.compile(r"^\s*([0-9]+(?:[.,][0-9]+)?)\s*(m|meters?|metres?)?\s*$")
MAX_TAG_WIDTH_M = 100.0
_COLOR = re.compile(r"^#[0-9a-fA-F]{6}$")
# a store has one channel per class: more than this is no map taxonomy (and a hostile file's
# million classes is refused before anything is allocated for them); names show in legends
MAX_CLASSES = 256
MAX_NAME_CHARS = 64
TAXONOMY_KIND = "json"  # uvilar.io.MAX_BYTES: the size bound of a taxonomy file
# the widest line, outline or point disc a taxonomy may draw: wider than any road, and small
# enough that a feature touches a bounded number of blocks
MAX_RULE_WIDTH_M = 200.0


def check_color(color: Any, where: str) -> str:
    """``color`` if it is ``#RRGGBB`` (what stores record and ``maps render`` draws), else an
    error naming ``where`` it came from."""
    if not isinstance(color, str) or not _COLOR.match(color):
        raise UvilarError(
            f"{where}: colour {color!r} is not #RRGGBB (six hex digits, e.g. '#1f77b4'); fix it in the taxonomy"
        )
    return color


def check_width_m(value: Any, where: str, *, zero_ok: bool) -> float:
    """A taxonomy width in metres: a finite number, > 0 (≥ 0 if ``zero_ok``), at most
    ``MAX_RULE_WIDTH_M``; else an error naming ``where`` it came from."""
    low = "≥ 0" if zero_ok else "> 0"
    try:
        w = float(value)
    except (TypeError, ValueError):
        raise UvilarError(f"{where} is {value!r}, not a number; give metres {low}") from None
    if not (math.isfinite(w) and (w >= 0 if zero_ok else w > 0) and w <= MAX_RULE_WIDTH_M):
        raise UvilarError(f"{where} is {value!r} m; give metres {low} and at most {MAX_RULE_WIDTH_M:g}")
    return w


@dataclass(frozen=True)
class ClassInfo:
    """One channel of the store: its name, geometry kind and the source rules that feed it."""

    name: str
    kind: str  # "area", "line" or "point"
    rules: dict[str, Any] = field(default_factory=dict)
    color: str = "#888888"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "rules": self.rules, "color": self.color}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ClassInfo:
        return cls(str(d["name"]), str(d["kind"]), dict(d.get("rules", {})), str(d.get("color", "#888888")))


@dataclass(frozen=True)
class Rule:
    """One tag rule of one class. ``tags``: key → allowed values (``None`` = any but 'no')."""

    class_index: int
    geometry: str
    tags: tuple[tuple[str, frozenset[str] | None], ...]
    width_m: float = 0.0
    outline_m: float = 0.0
    width: Mapping[str, Any] | None = None

    def matches(self, tags: Mapping[str, str]) -> bool:
        for key, values in self.tags:
            v = tags.get(key)
            if v is None or (values is None and v == "no") or (values is not None and v not in values):
                return False
        return True

    def line_width_m(self, tags: Mapping[str, str]) -> float:
        """Drawn width of a line: the ``width`` tag, else lanes × lane width, else a default."""
        w = self.width
        if w is None:
            return self.width_m
        tagged = parse_width_m(tags.get(str(w.get("tag", "width")), ""))
        if tagged is not None:
            return tagged
        lanes_tag = w.get("lanes_tag")
        if lanes_tag:
            lanes = parse_width_m(tags.get(str(lanes_tag), ""))
            if lanes is not None and lanes >= 1:
                return float(round(lanes)) * float(w.get("lane_width_m", 3.25))
        by = w.get("by")
        defaults = w.get("defaults_m", {})
        if by and tags.get(str(by)) in defaults:
            return float(defaults[tags[str(by)]])
        return float(w.get("default_m", self.width_m or 1.0))


def _check_width_spec(width: Mapping[str, Any], at: str) -> None:
    """The numbers of a rule's ``width`` mapping: lane width, per-value defaults, default."""
    if "lane_width_m" in width:
        check_width_m(width["lane_width_m"], f"{at} 'lane_width_m'", zero_ok=False)
    if "default_m" in width:
        check_width_m(width["default_m"], f"{at} 'default_m'", zero_ok=False)
    defaults = width.get("defaults_m", {})
    if not isinstance(defaults, Mapping):
        raise UvilarError(f"{at} 'defaults_m' must map tag values to metres, got {defaults!r}")
    for value, w in defaults.items():
        check_width_m(w, f"{at} 'defaults_m' {value!r}", zero_ok=False)


def parse_width_m(value: str) -> float | None:
    """Parse an OSM width/lanes value ('7', '7.5 m', '3,5') → metres; None if unusable."""
    m = _NUMBER.match(value) if value else None
    if not m:
        return None
    v = float(m.group(1).replace(",", "."))
    return v if 0 < v <= MAX_TAG_WIDTH_M else None


def class_entries(
    d: Mapping[str, Any], allowed_keys: frozenset[str] | set[str], bad: Callable[[str], UvilarError]
) -> list[tuple[Mapping[str, Any], str]]:
    """The ``classes`` list of a taxonomy file (OSM or HD map), each entry checked the same way:
    a non-empty list of at most ``MAX_CLASSES`` objects with only ``allowed_keys`` and unique
    non-empty names of at most ``MAX_NAME_CHARS`` → (entry, name) pairs in order (one pass: the
    duplicate check is a set). ``bad(message)`` makes the error (it names the file)."""
    classes = d.get("classes")
    if not isinstance(classes, list) or not classes:
        raise bad("it needs a non-empty 'classes' list")
    if len(classes) > MAX_CLASSES:
        raise bad(
            f"it has {len(classes):,} classes, more than the {MAX_CLASSES} a store may have (one channel "
            "each); merge classes or split the taxonomy"
        )
    out: list[tuple[Mapping[str, Any], str]] = []
    seen: set[str] = set()
    for ci, c in enumerate(classes):
        if not isinstance(c, Mapping):
            raise bad(f"class #{ci} must be an object, got {short(c)}")
        unknown = set(c) - allowed_keys
        if unknown:
            raise bad(f"class #{ci} has unknown keys {short(sorted(unknown))}; allowed: {sorted(allowed_keys)}")
        name = c.get("name")
        if not isinstance(name, str) or not name:
            raise bad(f"class #{ci} needs a 'name'")
        if len(name) > MAX_NAME_CHARS:
            raise bad(
                f"class #{ci} has a name of {len(name):,} characters ({short(name, 60)}); give at most {MAX_NAME_CHARS}"
            )
        if name in seen:
            raise bad(f"class name {name!r} appears twice")
        seen.add(name)
        out.append((c, name))
    return out


MATCH_CACHE_SIZE = 65536  # distinct relevant-tag combinations a matcher remembers


class TagMatcher:
    """The classes (and drawn widths) one geometry kind's rules give an element's tags, compiled.

    Only the tags some rule looks at (its keys, and its width's ``tag``, ``lanes_tag`` and
    ``by``) decide the answer, and maps repeat few combinations of them (``highway=residential``
    thousands of times): each combination is matched once, rule by rule, then looked up.
    ``__call__(tags)`` → ((class_index, width_m), …) in class order, at most one per class:
    lines and points get :meth:`Rule.line_width_m`, areas their ``outline_m``.
    """

    def __init__(self, rules: tuple[Rule, ...], geometry: str) -> None:
        self.rules, self.geometry = rules, geometry
        keys: set[str] = set()
        for r in rules:
            keys.update(k for k, _ in r.tags)
            if r.width is not None:
                keys.update(str(r.width.get(k)) for k in ("tag", "lanes_tag", "by") if r.width.get(k))
                keys.add(str(r.width.get("tag", "width")))
        self.keys = frozenset(keys)
        self._memo: dict[tuple[tuple[str, str], ...], tuple[tuple[int, float], ...]] = {}

    def __call__(self, tags: Mapping[str, str]) -> tuple[tuple[int, float], ...]:
        key = tuple(sorted((k, v) for k, v in tags.items() if k in self.keys))
        hit = self._memo.get(key)
        if hit is None:
            relevant = dict(key)
            out: list[tuple[int, float]] = []
            seen: set[int] = set()
            for r in self.rules:
                if r.class_index not in seen and r.matches(relevant):
                    width = r.outline_m if self.geometry == "area" else r.line_width_m(relevant)
                    out.append((r.class_index, width))
                    seen.add(r.class_index)
            hit = tuple(out)
            if len(self._memo) >= MATCH_CACHE_SIZE:
                self._memo.clear()
            self._memo[key] = hit
        return hit


@dataclass(frozen=True)
class Taxonomy:
    """Ordered classes and their rules, indexed for fast matching per geometry kind."""

    name: str
    classes: tuple[ClassInfo, ...]
    rules: tuple[Rule, ...]
    source: dict[str, Any] = field(default_factory=dict)
    # the rules and the tag keys of each geometry kind, indexed once (not part of the value)
    _by_geom: dict[str, tuple[Rule, ...]] = field(init=False, repr=False, compare=False)
    _keys: dict[str, frozenset[str]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_geom: dict[str, list[Rule]] = {g: [] for g in GEOMETRIES}
        keys: dict[str, set[str]] = {g: set() for g in GEOMETRIES}
        for r in self.rules:
            by_geom[r.geometry].append(r)
            keys[r.geometry].update(k for k, _ in r.tags)
        object.__setattr__(self, "_by_geom", {g: tuple(v) for g, v in by_geom.items()})
        object.__setattr__(self, "_keys", {g: frozenset(v) for g, v in keys.items()})

    @property
    def class_names(self) -> list[str]:
        return [c.name for c in self.classes]

    def keys_for(self, geometry: str) -> frozenset[str]:
        """Tag keys that any rule of this geometry kind looks at (to skip other objects fast)."""
        return self._keys[geometry]

    def match(self, geometry: str, tags: Mapping[str, str]) -> list[Rule]:
        """All rules (at most one per class) that match an element of this geometry kind."""
        rules = self._by_geom[geometry]
        out: list[Rule] = []
        seen: set[int] = set()
        for r in rules:
            if r.class_index not in seen and r.matches(tags):
                out.append(r)
                seen.add(r.class_index)
        return out

    def matcher(self, geometry: str) -> TagMatcher:
        """A compiled matcher of this geometry kind's rules (see :class:`TagMatcher`)."""
        return TagMatcher(self._by_geom[geometry], geometry)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], origin: str = "<dict>") -> Taxonomy:
        def bad(msg: str) -> UvilarError:
            return UvilarError(f"invalid taxonomy {origin}: {msg}")

        classes: list[ClassInfo] = []
        rules: list[Rule] = []
        for ci, (c, name) in enumerate(class_entries(d, _CLASS_KEYS, bad)):
            kind = c.get("kind", "area")
            if kind not in GEOMETRIES:
                raise bad(f"class {name!r} has kind {kind!r}; allowed: {list(GEOMETRIES)}")
            if not isinstance(c.get("rules", []), list):
                raise bad(f"class {name!r} 'rules' must be a list")
            for ri, r in enumerate(c.get("rules", [])):
                if not isinstance(r, Mapping):
                    raise bad(f"class {name!r} rule #{ri} must be an object, got {r!r}")
                unknown = set(r) - _RULE_KEYS
                if unknown:
                    raise bad(
                        f"class {name!r} rule #{ri} has unknown keys {sorted(unknown)}; allowed: {sorted(_RULE_KEYS)}"
                    )
                geom = r.get("geometry")
                if geom not in GEOMETRIES:
                    raise bad(f"class {name!r} rule #{ri} has geometry {geom!r}; allowed: {list(GEOMETRIES)}")
                tags = r.get("tags")
                if not isinstance(tags, dict) or not tags:
                    raise bad(f"class {name!r} rule #{ri} needs a non-empty 'tags' mapping")
                width = r.get("width")
                if width is not None and not isinstance(width, Mapping):
                    raise bad(f"class {name!r} rule #{ri} 'width' must be an object, got {width!r}")
                if width is not None and set(width) - _WIDTH_KEYS:
                    raise bad(
                        f"class {name!r} rule #{ri} width has unknown keys "
                        f"{sorted(set(width) - _WIDTH_KEYS)}; allowed: {sorted(_WIDTH_KEYS)}"
                    )
                if geom in ("line", "point") and not (r.get("width_m") or width):
                    raise bad(f"class {name!r} rule #{ri}: {geom} rules need 'width_m' > 0")
                at = f"invalid taxonomy {origin}: class {name!r} rule #{ri}"
                width_m = check_width_m(
                    r.get("width_m", 0.0), f"{at} 'width_m'", zero_ok=geom == "area" or width is not None
                )
                outline_m = check_width_m(r.get("outline_m", 0.0), f"{at} 'outline_m'", zero_ok=True)
                if width is not None:
                    _check_width_spec(width, f"{at} 'width'")
                rules.append(
                    Rule(
                        class_index=ci,
                        geometry=geom,
                        tags=tuple(
                            (str(k), None if v == "*" else frozenset([v] if isinstance(v, str) else v))
                            for k, v in tags.items()
                        ),
                        width_m=width_m,
                        outline_m=outline_m,
                        width=width,
                    )
                )
            color = check_color(c.get("color", "#888888"), f"invalid taxonomy {origin}: class {name!r}")
            classes.append(ClassInfo(name, kind, {"rules": c.get("rules", [])}, color))
        return cls(
            str(d.get("name", origin)),
            tuple(classes),
            tuple(rules),
            {"name": d.get("name", origin), "version": d.get("version")},
        )

    @classmethod
    def from_file(cls, path: str | Path) -> Taxonomy:
        return cls.from_dict(read_taxonomy_file(path), origin=str(path))


def read_taxonomy_file(path: str | Path) -> Mapping[str, Any]:
    """The JSON object of a ``--taxonomy`` file, with errors that say what to fix. Only a regular
    file within the size bound of a JSON input is read (a FIFO or ``/dev/zero`` is refused at
    once: :func:`uvilar.io.read_input_text`)."""
    p = Path(path)
    text = read_input_text(p, TAXONOMY_KIND, "taxonomy file")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise UvilarError(f"taxonomy file {short(p)} is not valid JSON ({e})") from None
    except RecursionError:
        raise UvilarError(f"taxonomy file {short(p)} nests too deeply to be a taxonomy; fix the file") from None
    if not isinstance(data, Mapping):
        raise UvilarError(f"taxonomy file {short(p)} must hold a JSON object with a 'classes' list")
    return data


def default_osm_taxonomy() -> Taxonomy:
    """The documented default navigation-map taxonomy (``osm-navigation.json``)."""
    text = resources.files("uvilar.maps").joinpath("taxonomies/osm-navigation.json").read_text()
    return Taxonomy.from_dict(json.loads(text), origin="osm-navigation")
