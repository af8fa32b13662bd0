"""Map-source plugins: the registry, detection by file type, and an outside plugin installed as a
distribution (a ``.dist-info`` with its own ``entry_points.txt`` on the path) building a store."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from uvilar.errors import UsageError
from uvilar.maps import sources
from uvilar.maps.store import open_store

REPO = Path(__file__).resolve().parents[2]

PLUGIN = '''
"""An outside map source: squares.txt holds one "x y side" line per square, in metres."""
from pathlib import Path

import shapely

from uvilar.errors import UvilarError
from uvilar.io import read_input_text
from uvilar.maps.features import Feature
from uvilar.maps.sources import check_options
from uvilar.maps.taxonomy import ClassInfo


class Squares:
    def __init__(self, path, side_scale):
        self.path = Path(path)
        rows = [line.split() for line in read_input_text(path, "text", "squares file").splitlines() if line.strip()]
        if not rows:
            raise UvilarError(f"squares file {path} is empty; write one 'x y side' line per square")
        self.squares = [(float(x), float(y), float(s) * side_scale) for x, y, s in rows]

    crs = "EPSG:32633"
    classes = (ClassInfo("square", "area", {}, "#ff0000"), ClassInfo("edge", "line", {}, "#0000ff"))

    def bounds(self):
        xs = [x for x, _, _ in self.squares]
        ys = [y for _, y, _ in self.squares]
        return (min(xs) - 50, min(ys) - 50, max(xs) + 50, max(ys) + 50)

    def clip_box_m(self):
        return None

    def features(self):
        for i, (x, y, s) in enumerate(self.squares):
            box = shapely.box(x - s / 2, y - s / 2, x + s / 2, y + s / 2)
            yield Feature(0, box, 0.0, f"sq{i}")
            yield Feature(1, box.exterior, 2.0, f"sq{i}")

    def describe(self):
        return {"kind": "squares", "path": str(self.path.resolve())}


class SquaresPlugin:
    name = "squares"
    summary = "squares from a text file (a test plugin)"
    suffixes = (".squares",)
    extra = None

    def open(self, path, *, taxonomy, crs, bbox_lonlat, options):
        check_options(self.name, options, ("scale",))
        return Squares(path, float(options.get("scale", "1")))


SOURCE = SquaresPlugin()
'''


def install_plugin(site: Path, name: str, module: str, source: str, entry: str) -> None:
    """A distribution as pip leaves it: the module and a ``NAME-0.1.dist-info`` with METADATA and
    ``entry_points.txt`` (importlib.metadata finds it on sys.path)."""
    site.mkdir(parents=True, exist_ok=True)
    (site / f"{module}.py").write_text(source)
    info = site / f"{name}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[uvilar.map_sources]\n{entry}\n")


def run(site: Path, *args: str | Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(REPO)])}
    return subprocess.run(
        [sys.executable, "-m", "uvilar.cli.main", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_builtins_are_registered() -> None:
    found = sources.available()
    assert {"osm", "nuscenes", "geojson", "ogr"} <= set(found)
    assert not any(isinstance(p, sources.LoadFailure) for n, p in found.items() if n in ("osm", "geojson"))
    assert sources.get("osm").extra is None and sources.get("nuscenes").extra == "nuscenes"


def test_detection_by_file_type() -> None:
    assert sources.detect("a/monaco.osm.pbf").name == "osm"
    assert sources.detect("B.OSM.GZ").name == "osm"
    assert sources.detect("city.geojson").name == "geojson"
    assert sources.detect("lanes.gpkg").name == "ogr"
    with pytest.raises(UsageError, match="--source NAME"):
        sources.detect("map.xyz")


def test_unknown_name_and_option_are_one_line() -> None:
    with pytest.raises(UsageError, match=r"unknown map source 'nope'; installed: .*geojson.*osm"):
        sources.get("nope")
    with pytest.raises(UsageError, match="has no option 'colour'; it accepts: class-attribute, width-m"):
        sources.check_options("geojson", {"colour": "red"}, ("class-attribute", "width-m"))
    with pytest.raises(UsageError, match="not KEY=VALUE"):
        sources.parse_options(["novalue"])
    assert sources.parse_options(["a=1", "b=x=y"]) == {"a": "1", "b": "x=y"}


def test_an_outside_plugin_builds_a_store(tmp_path: Path) -> None:
    site = tmp_path / "site"
    install_plugin(site, "uvilar_squares", "uvilar_squares", PLUGIN, "squares = uvilar_squares:SOURCE")
    # and a broken one: listed with its error, never crashing the listing
    install_plugin(
        site, "broken_src", "broken_src", "raise ImportError('needs libfoo')\n", "broken = broken_src:SOURCE"
    )
    listing = run(site, "maps", "sources", "--json", cwd=tmp_path)
    assert listing.returncode == 0, listing.stderr
    rows = {r["name"]: r for r in json.loads(listing.stdout)}
    assert rows["squares"]["suffixes"] == [".squares"] and rows["squares"]["summary"].startswith("squares")
    assert "needs libfoo" in rows["broken"]["error"] and "osm" in rows
    text = run(site, "maps", "sources", cwd=tmp_path)
    assert text.returncode == 0 and "broken" in text.stdout and "does not load" in text.stdout

    (tmp_path / "city.squares").write_text("0 0 40\n300 100 20\n")
    built = run(
        site, "maps", "build", "city.squares", "--out", "sq.zarr", "--source-option", "scale=2", "-q", cwd=tmp_path
    )
    assert built.returncode == 0, built.stderr
    store = open_store(tmp_path / "sq.zarr")
    assert store.class_names == ["square", "edge"] and store.metadata.source["kind"] == "squares"
    crop = store.crop(0.0, 0.0, 0.0, 100.0)
    # the 80 m square (side 40 × scale 2) fills the middle; its edge line is drawn at ±40 m
    assert crop[0, 200, 200] == 255 and crop[0, 200, 200 + 170] == 0
    assert crop[1, 200, 200 + 160] > 0 and crop[1, 200, 200] == 0

    bad = run(site, "maps", "build", "city.squares", "--source", "squares", "--source-option", "size=3", cwd=tmp_path)
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0
    assert "has no option 'size'; it accepts: scale" in bad.stderr
    broken = run(site, "maps", "build", "city.squares", "--source", "broken", cwd=tmp_path)
    assert broken.returncode == 1 and "does not load" in broken.stderr and "needs libfoo" in broken.stderr


def test_osm_through_the_registry_equals_the_direct_source(tmp_path: Path, data_dir: Path) -> None:
    from uvilar.maps.build import build_store
    from uvilar.maps.osm import OsmSource

    extract = data_dir / "osm" / "berlin-siegessaeule.osm.gz"
    via = sources.open_source(extract, taxonomy=None)
    assert type(via) is OsmSource and via.crs == OsmSource(extract).crs
    a = build_store(via, tmp_path / "a.zarr", quiet=True, resolution_m=0.5)
    b = build_store(OsmSource(extract), tmp_path / "b.zarr", quiet=True, resolution_m=0.5)
    sa, sb = open_store(a.path), open_store(b.path)
    assert np.array_equal(sa.crop(0, 0, 0.3, 200.0), sb.crop(0, 0, 0.3, 200.0))
    assert textwrap.dedent(a.metadata.source["kind"]) == "osm"
