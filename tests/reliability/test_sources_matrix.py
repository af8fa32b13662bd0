"""The bad-input matrix for map sources and corridor builds: `uvilar maps build --source … / *.geojson /
--around … --radius-m …` and `uvilar maps sources`.

Each row asserts: the exit status, one error line naming the problem and its fix, no store whose
metadata says complete, and every input untouched (checksums before and after).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import pytest

from .conftest import REPO, SHARED, assert_one_line_error, assert_untouched, cli, digest

BERLIN = (SHARED / "osm" / "berlin-siegessaeule.osm.gz").resolve()
CITY = REPO / "tests" / "data" / "geojson" / "city.geojson"
TAXONOMY = REPO / "tests" / "data" / "geojson" / "taxonomy.json"
W1 = ("--workers", "1", "--quiet")
SQUARE = {"type": "Polygon", "coordinates": [[[8.4, 49.0], [8.401, 49.0], [8.401, 49.001], [8.4, 49.0]]]}


def _collection(*features: object) -> str:
    return json.dumps({"type": "FeatureCollection", "features": list(features)})


def _feature(geometry: object, **props: object) -> dict[str, object]:
    return {"type": "Feature", "geometry": geometry, "properties": props}


def _complete(path: Path) -> bool:
    try:
        return bool(json.loads((path / "zarr.json").read_text())["attributes"]["uvilar"].get("complete"))
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _write(text: str | bytes) -> Callable[[Path], None]:
    def make(p: Path) -> None:
        if isinstance(text, bytes):
            p.write_bytes(text)
        else:
            p.write_text(text)

    return make


def _fifo(p: Path) -> None:
    os.mkfifo(p)


def _huge(p: Path) -> None:
    with open(p, "wb") as f:  # sparse: 300 MiB that take no disk
        f.truncate(300 << 20)


# (id, how the input file is made (None: not made), extra args, exit status, words of the error line)
GEOJSON_ROWS = [
    ("missing file", None, (), 1, ("does not exist",)),
    ("fifo", _fifo, (), 1, ("FIFO", "regular file")),
    ("huge file", _huge, (), 1, ("more than the 256 MiB", "GeoPackage")),
    ("empty file", _write(""), (), 1, ("not valid JSON",)),
    ("bad JSON", _write('{"type": "FeatureCollection", "features": [}'), (), 1, ("not valid JSON", "line 1")),
    ("not UTF-8", _write(b'{"type": "\xff\xfe"}'), (), 1, ("not UTF-8",)),
    ("deep nesting", _write("[" * 5000 + "]" * 5000), (), 1, ("nests deeper",)),
    ("JSON, not GeoJSON", _write("[1, 2, 3]"), (), 1, ("no GeoJSON object",)),
    ("no features list", _write('{"type": "FeatureCollection", "features": 3}'), (), 1, ("'features' list",)),
    ("a feature that is not one", _write(_collection({"type": "Point"})), (), 1, ("not a GeoJSON Feature",)),
    (
        "unknown geometry type",
        _write(_collection(_feature({"type": "Circle", "coordinates": [0, 0]}, kind="road"))),
        (),
        1,
        ("geometry type 'Circle'", "allowed: Point"),
    ),
    (
        "geometry not an object",
        _write(_collection(_feature([1, 2], kind="road"))),
        (),
        1,
        ("must be a GeoJSON geometry object",),
    ),
    (
        "bad coordinates",
        _write(_collection(_feature({"type": "Polygon", "coordinates": [[1]]}, kind="road"))),
        (),
        1,
        ("bad coordinates", "feature #0"),
    ),
    (
        "coordinates not numbers",
        _write(_collection(_feature({"type": "Point", "coordinates": ["a", "b"]}, kind="pole"))),
        (),
        1,
        ("feature #0",),
    ),
    (
        "coordinates out of lon/lat range",
        _write(_collection(_feature({"type": "Point", "coordinates": [500000.0, 5400000.0]}, kind="pole"))),
        (),
        1,
        ("outside lon/lat range", "name its CRS"),
    ),
    (
        "properties not an object",
        _write(
            json.dumps(
                {"type": "FeatureCollection", "features": [{"type": "Feature", "geometry": SQUARE, "properties": 3}]}
            )
        ),
        (),
        1,
        ("'properties' must be an object",),
    ),
    (
        "crs member of type link",
        _write(
            json.dumps(
                {"type": "FeatureCollection", "crs": {"type": "link", "properties": {"href": "x"}}, "features": []}
            )
        ),
        (),
        1,
        ("only type 'name' is read",),
    ),
    (
        "crs unknown to pyproj",
        _write(
            json.dumps(
                {"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": "EPSG:1"}}, "features": []}
            )
        ),
        (),
        1,
        ("pyproj does not know",),
    ),
    ("no feature of any class", _write(_collection(_feature(SQUARE, kind="lake"))), (), 1, ("no map features",)),
    (
        "unknown class attribute",
        _write(_collection(_feature(SQUARE, kind="road"))),
        ("--source-option", "class-attribute=klass"),
        1,
        ("has the property 'klass'", "its properties: kind"),
    ),
    (
        "unknown --source-option",
        _write(_collection(_feature(SQUARE, kind="road"))),
        ("--source-option", "colour=red"),
        2,
        ("has no option 'colour'", "it accepts: class-attribute, width-m"),
    ),
    (
        "malformed --source-option",
        _write(_collection(_feature(SQUARE, kind="road"))),
        ("--source-option", "colour"),
        2,
        ("not KEY=VALUE",),
    ),
    (
        "bad width-m",
        _write(_collection(_feature(SQUARE, kind="road"))),
        ("--source-option", "width-m=-1"),
        2,
        ("width-m", "> 0"),
    ),
    (
        "unknown source name",
        _write("{}"),
        ("--source", "shapefile9"),
        2,
        ("unknown map source 'shapefile9'", "installed:"),
    ),
]


@pytest.mark.parametrize(
    ("make", "extra", "rc", "words"), [r[1:] for r in GEOJSON_ROWS], ids=[r[0] for r in GEOJSON_ROWS]
)
def test_geojson_bad_input(
    tmp_path: Path, make: Callable[[Path], None] | None, extra: tuple[str, ...], rc: int, words: tuple[str, ...]
) -> None:
    inputs = tmp_path / "in"
    inputs.mkdir()
    src = inputs / "map.geojson"
    if make is not None:
        make(src)
    before = digest(inputs) if make is not _fifo else {}
    out = tmp_path / "s.zarr"
    r = cli("maps", "build", src, "--taxonomy", TAXONOMY, "--out", out, *extra, *W1)
    assert_one_line_error(r, *words, rc=rc)
    assert not _complete(out)
    if make is not _fifo:
        assert_untouched(before, inputs)


def test_an_unknown_file_type_asks_for_source(tmp_path: Path) -> None:
    p = tmp_path / "map.xyz"
    p.write_text("{}")
    r = cli("maps", "build", p, "--out", tmp_path / "s.zarr", *W1)
    assert_one_line_error(r, "file type", "--source NAME", rc=2)


def test_nuscenes_source_needs_its_map_option(tmp_path: Path) -> None:
    r = cli("maps", "build", tmp_path, "--source", "nuscenes", "--out", tmp_path / "s.zarr", *W1)
    assert_one_line_error(r, "--source-option map=NAME", rc=2)
    r = cli("maps", "build", tmp_path, "--source", "nuscenes", "--source-option", "mapp=x", *W1)
    assert_one_line_error(r, "has no option 'mapp'", "it accepts: map", rc=2)


def test_sources_listing_never_fails() -> None:
    r = cli("maps", "sources")
    assert r.rc == 0 and "geojson" in r.out and "osm" in r.out and not r.err


def _csv(text: str | bytes) -> Callable[[Path], Path]:
    def make(d: Path) -> Path:
        p = d / "poses.csv"
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
        return p

    return make


def _folder(d: Path) -> Path:
    p = d / "notaset"
    p.mkdir()
    (p / "x.txt").write_text("x")
    return p


def _set_without_samples(d: Path) -> Path:
    p = d / "set"
    p.mkdir()
    (p / "manifest.json").write_text("{not json")
    return p


def _missing(d: Path) -> Path:
    return d / "nope.csv"


def _around_fifo(d: Path) -> Path:
    p = d / "poses.csv"
    os.mkfifo(p)
    return p


# (id, how the --around input is made, --radius-m, exit status, words)
AROUND_ROWS = [
    ("missing", _missing, "100", 1, ("does not exist",)),
    ("fifo", _around_fifo, "100", 1, ("FIFO",)),
    ("empty file", _csv(""), "100", 1, ("lon,lat or x,y",)),
    ("header only", _csv("lon,lat\n"), "100", 1, ("holds no poses",)),
    ("garbage bytes", _csv(b"\x00\xff\xfe garbage"), "100", 1, ("not UTF-8",)),
    ("no position columns", _csv("a,b\n1,2\n"), "100", 1, ("lon,lat or x,y", "add the header")),
    ("a row without numbers", _csv("lon,lat\n13.35,52.51\nabc,def\n"), "100", 1, ("line 3", "no number")),
    ("a short row", _csv("lon,lat\n13.35\n"), "100", 1, ("line 2",)),
    ("nan", _csv("lon,lat\nnan,52.5\n"), "100", 1, ("not finite",)),
    ("degrees out of range", _csv("lon,lat\n500,52.5\n"), "100", 1, ("outside ±180",)),
    ("a folder that is no set", _folder, "100", 1, ("not a sample set",)),
    ("a damaged set", _set_without_samples, "100", 1, ("manifest",)),
    ("poses far from the map", _csv("lon,lat\n-70.0,-30.0\n"), "100", 1, ("no map features", "within 100 m")),
    ("radius 0", _csv("lon,lat\n13.35,52.51\n"), "0", 2, ("--radius-m",)),
    ("radius nan", _csv("lon,lat\n13.35,52.51\n"), "nan", 2, ("--radius-m",)),
    ("radius not a number", _csv("lon,lat\n13.35,52.51\n"), "far", 2, ("--radius-m",)),
]


@pytest.mark.parametrize(
    ("make", "radius", "rc", "words"), [r[1:] for r in AROUND_ROWS], ids=[r[0] for r in AROUND_ROWS]
)
def test_around_bad_input(
    tmp_path: Path, make: Callable[[Path], Path], radius: str, rc: int, words: tuple[str, ...]
) -> None:
    inputs = tmp_path / "in"
    inputs.mkdir()
    poses = make(inputs)
    before = digest(inputs) if make is not _around_fifo else {}
    out = tmp_path / "s.zarr"
    r = cli("maps", "build", BERLIN, "--out", out, "--around", poses, "--radius-m", radius, *W1)
    assert_one_line_error(r, *words, rc=rc)
    assert not _complete(out)
    if make is not _around_fifo:
        assert_untouched(before, inputs)


def test_around_and_radius_go_together(tmp_path: Path) -> None:
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", "--radius-m", "50", *W1)
    assert_one_line_error(r, "--around and --radius-m go together", rc=2)
    p = _csv("lon,lat\n13.35,52.51\n")(tmp_path)
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", "--around", p, *W1)
    assert_one_line_error(r, "--around and --radius-m go together", rc=2)
    r = cli("maps", "build", "--nuscenes", tmp_path, "--map", "boston-seaport", "--around", p, "--radius-m", "5")
    assert_one_line_error(r, "--source nuscenes", rc=2)


def test_a_good_geojson_and_corridor_build_through_the_cli(tmp_path: Path) -> None:
    """The matrix's control rows: the same commands with good input succeed."""
    out = tmp_path / "city.zarr"
    r = cli("maps", "build", CITY, "--taxonomy", TAXONOMY, "--out", out, *W1)
    assert r.rc == 0, r.err
    assert _complete(out) and "5 classes" in r.out
    poses = _csv("lon,lat\n13.3502,52.5144\n")(tmp_path)
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "c.zarr", "--around", poses, "--radius-m", "60", *W1)
    assert r.rc == 0 and "corridor of" in r.out, r.err
