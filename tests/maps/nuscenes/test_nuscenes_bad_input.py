"""Bad input: clear one-line errors naming the problem and the fix, warnings for empty layers."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from types import ModuleType

import pytest
from shapely.geometry import box

from uvilar.errors import UvilarError
from uvilar.maps.nuscenes import NuScenesMapSource, nuscenes_sources
from uvilar.maps.nuscenes.taxonomy import HDTaxonomy

from .conftest import MAP


def test_missing_expansion_file_names_the_path_and_the_download(tmp_path: Path) -> None:
    with pytest.raises(
        UvilarError,
        match=r"no map expansion file .*maps/expansion/singapore-onenorth\.json.*"
        r"map expansion pack v1\.3",
    ):
        NuScenesMapSource(tmp_path, MAP)
    with pytest.raises(UvilarError, match="does not exist"):
        NuScenesMapSource(tmp_path / "nowhere", MAP)


def test_unknown_map_lists_the_four_valid_ones(tmp_path: Path) -> None:
    with pytest.raises(UvilarError) as e:
        NuScenesMapSource(tmp_path, "singapore-central")
    for name in ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport"):
        assert name in str(e.value)


def test_all_needs_the_four_files_and_says_which_are_missing(tmp_path: Path, generator: ModuleType) -> None:
    generator.generate(tmp_path, MAP, size_m=100.0)
    with pytest.raises(UvilarError, match=r"boston-seaport\.json") as e:
        nuscenes_sources(tmp_path, "all")
    assert "singapore-onenorth.json" not in str(e.value)
    assert [s.map_name for s in nuscenes_sources(tmp_path, MAP)] == [MAP]


@pytest.mark.parametrize(
    "version,match",
    [("1.0", "older than version 1.3"), ("2.0", "version '2.0'"), ("v1", "not of the form MAJOR.MINOR")],
)
def test_unsupported_versions_are_refused(tmp_path: Path, generator: ModuleType, version: str, match: str) -> None:
    generator.write_expansion(tmp_path, MAP, [box(0, 0, 10, 10)], version=version)
    with pytest.raises(UvilarError, match=match):
        NuScenesMapSource(tmp_path, MAP)


def test_broken_files_are_refused(tmp_path: Path, generator: ModuleType) -> None:
    path = generator.write_expansion(tmp_path, MAP, [box(0, 0, 10, 10)])
    obj = json.loads(path.read_text())
    del obj["lane_connector"]
    path.write_text(json.dumps(obj))
    with pytest.raises(UvilarError, match="lacks the layer 'lane_connector'"):
        NuScenesMapSource(tmp_path, MAP)
    obj["lane_connector"] = []
    obj["drivable_area"][0]["polygon_tokens"] = []
    obj["walkway"] = [{"token": "w1", "polygon_token": "no-such-polygon"}]
    path.write_text(json.dumps(obj))
    with pytest.raises(UvilarError, match="inconsistent: a record lacks or refers to a missing 'no-such-polygon'"):
        NuScenesMapSource(tmp_path, MAP)
    path.write_text('{"version": "1.3", "polygon": [')
    with pytest.raises(UvilarError, match="is not valid JSON"):
        NuScenesMapSource(tmp_path, MAP)


def test_empty_layers_warn_and_an_empty_map_is_an_error(
    tmp_path: Path, generator: ModuleType, caplog: pytest.LogCaptureFixture
) -> None:
    generator.write_expansion(tmp_path, MAP, [box(0, 0, 10, 10)])
    with caplog.at_level(logging.WARNING, logger="uvilar.maps.nuscenes"):
        source = NuScenesMapSource(tmp_path, MAP)
    assert "layer(s) walkway are empty; channel 'walkway' will be all zero" in caplog.text
    assert "channel 'drivable_area'" not in caplog.text
    assert {source.taxonomy.class_names[f.class_index] for f in source.features()} == {"drivable_area", "road_boundary"}
    generator.write_expansion(tmp_path, MAP, [])
    with pytest.raises(UvilarError, match="has no records in any layer"):
        NuScenesMapSource(tmp_path, MAP)


def test_taxonomy_errors_name_the_key_and_the_choices() -> None:
    base = {"name": "x", "kind": "line", "rules": {"extract": "lines", "layers": ["lane_divider"], "width_m": 0.2}}
    HDTaxonomy.from_dict({"classes": [base]})
    with pytest.raises(UvilarError, match="unknown keys \\['colour'\\]"):
        HDTaxonomy.from_dict({"classes": [{**base, "colour": "#fff"}]})
    with pytest.raises(UvilarError, match="extract 'lines' cannot read layers \\['walkway'\\]"):
        HDTaxonomy.from_dict({"classes": [{**base, "rules": {**base["rules"], "layers": ["walkway"]}}]})
    with pytest.raises(UvilarError, match="allowed: \\['centrelines', 'lines', 'outline', 'polygons'\\]"):
        HDTaxonomy.from_dict({"classes": [{**base, "rules": {**base["rules"], "extract": "spline"}}]})
    with pytest.raises(UvilarError, match="needs 'width_m' > 0"):
        HDTaxonomy.from_dict({"classes": [{**base, "rules": {"extract": "lines", "layers": ["lane_divider"]}}]})
    with pytest.raises(UvilarError, match="does not exist"):
        HDTaxonomy.from_file("/nonexistent/taxonomy.json")
