"""The bad-input matrix, new formats: Lanelet2 maps, Argoverse 2 map archives and Argoverse 2 logs.

Each bad case builds a damaged copy of a committed real-format fixture (tests/data/lanelet2/,
tests/data/av2/) and asserts what the other matrix files assert of the CLI: one error line that
names the problem and the fix (a :class:`~uvilar.errors.UvilarError` of one line), no output that
looks complete (no store, no sample set) and every input untouched (checksums before and after).
The cases run at the plugin objects (``SOURCE.open`` + the shared build, ``prepare_with(ADAPTER)``),
which the CLI's ``--source`` / ``datasets prepare NAME`` dispatch to. Damaged elements inside an
otherwise good file (a lanelet naming a missing way, a malformed lane segment) are skipped with one
warning that counts them, and the rest of the map is built.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from uvilar.datasets.adapters import prepare_with
from uvilar.datasets.av2 import ADAPTER
from uvilar.datasets.prepare import PrepareOptions
from uvilar.errors import UvilarError
from uvilar.maps import av2, lanelet2
from uvilar.maps.build import build_store

from .conftest import REPO, assert_untouched, digest

LANELET2 = REPO / "tests" / "data" / "lanelet2" / "map.osm"
AV2 = REPO / "tests" / "data" / "av2"
TRAIN_LOG = "0a5e3f12-9b4c-3d8e-a1f2-5c6d7e8f9a01"
ORIGIN = {"origin": "49.0,8.4"}


def refused(action: Callable[[], object], inputs: Path, out: Path, *needles: str) -> None:
    """``action`` raises one UvilarError line holding every needle; ``out`` is not written; ``inputs`` untouched."""
    before = digest(inputs)
    with pytest.raises(UvilarError) as e:
        action()
    text = str(e.value)
    assert "\n" not in text and len(text) < 600, text
    for n in needles:
        assert n.lower() in text.lower(), f"{n!r} not in {text!r}"
    assert not out.exists() or not any(out.iterdir()), f"{out} was written"
    assert_untouched(before, inputs)


def build_lanelet2(
    path: Path, out: Path, options: dict[str, str] | None = None, taxonomy: Path | None = None
) -> object:
    src = lanelet2.SOURCE.open(
        path, taxonomy=taxonomy, crs=None, bbox_lonlat=None, options=ORIGIN if options is None else options
    )
    return build_store(src, out, quiet=True)


def build_av2(path: Path, out: Path, options: dict[str, str] | None = None) -> object:
    return build_store(
        av2.SOURCE.open(path, taxonomy=None, crs=None, bbox_lonlat=None, options=options or {}), out, quiet=True
    )


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _sparse(path: Path, size: int) -> Path:
    with open(path, "wb") as f:
        f.truncate(size)
    return path


# --- Lanelet2 maps -------------------------------------------------------------------------------
LANELET2_CASES: dict[str, tuple[Callable[[Path], Path], tuple[str, ...]]] = {
    "missing file": (lambda d: d / "nope.osm", ("does not exist",)),
    "FIFO": (lambda d: _fifo(d / "pipe.osm"), ("FIFO", "not a regular file")),
    "huge file": (lambda d: _sparse(d / "huge.osm", (2 << 30) + 1), ("more than the 2048 MiB", "right file")),
    "empty file": (lambda d: _sparse(d / "empty.osm", 0), ("is empty",)),
    "cut short": (
        lambda d: _write(d / "cut.osm", LANELET2.read_bytes()[: len(LANELET2.read_bytes()) // 2]),
        ("cannot read Lanelet2 map", "malformed or cut short"),
    ),
    "not XML": (lambda d: _write(d / "bin.osm", bytes(range(256)) * 40), ("cannot read Lanelet2 map",)),
    "plain OpenStreetMap": (
        lambda d: _write(d / "plain.osm", _without_lanelets(LANELET2.read_text()).encode()),
        ("no lanelet relations", "without --source lanelet2"),
    ),
}


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _without_lanelets(text: str) -> str:
    return text.replace('v="lanelet"', 'v="road_piece"')


@pytest.mark.parametrize("case", sorted(LANELET2_CASES))
def test_lanelet2_bad_file(case: str, tmp_path: Path) -> None:
    make, needles = LANELET2_CASES[case]
    inputs = tmp_path / "in"
    inputs.mkdir()
    path = make(inputs)
    refused(lambda: build_lanelet2(path, tmp_path / "out.zarr"), inputs, tmp_path / "out.zarr", *needles)


@pytest.mark.parametrize(
    ("options", "needles"),
    [
        ({}, ("no projector origin", "--source-option origin=LAT,LON")),
        ({"origin": "north"}, ("not LAT,LON",)),
        ({"origin": "95,8.4"}, ("outside the UTM range",)),
        ({"origin": "49.0,8.4", "zone": "32"}, ("unknown --source-option 'zone'", "it accepts")),
    ],
)
def test_lanelet2_bad_origin_or_option(options: dict[str, str], needles: tuple[str, ...], tmp_path: Path) -> None:
    inputs = tmp_path / "in"
    shutil.copytree(LANELET2.parent, inputs)
    refused(
        lambda: build_lanelet2(inputs / "map.osm", tmp_path / "out.zarr", options),
        inputs,
        tmp_path / "out.zarr",
        *needles,
    )


def test_lanelet2_bad_taxonomy_and_out_onto_the_input(tmp_path: Path) -> None:
    inputs = tmp_path / "in"
    shutil.copytree(LANELET2.parent, inputs)
    bad = inputs / "tax.json"
    bad.write_text(json.dumps({"classes": [{"name": "x", "kind": "area", "rules": [{"extract": "lanes"}]}]}))
    refused(
        lambda: build_lanelet2(inputs / "map.osm", tmp_path / "o.zarr", taxonomy=bad),
        inputs,
        tmp_path / "o.zarr",
        "extract 'lanes'",
        "knows",
    )
    refused(lambda: build_lanelet2(inputs / "map.osm", inputs / "map.osm"), inputs, tmp_path / "none", "--out")


@pytest.mark.parametrize(
    ("damage", "warning"),
    [
        ("missing way", "references to ways not in the file"),
        ("missing node", "ways with nodes not in the file"),
        ("one bound", "lanelets without a left and a right bound"),
    ],
)
def test_lanelet2_broken_references_are_skipped_with_one_warning(
    damage: str, warning: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    text = LANELET2.read_text()
    if damage == "missing way":
        i = text.index('role="left"')
        j = text.rindex('ref="', 0, i)
        text = text[:j] + 'ref="99999999" ' + text[text.index('role="left"', j) :]
    elif damage == "missing node":
        i = text.index("<nd ref=")
        text = text[:i] + '<nd ref="88888888"/>' + text[text.index("/>", i) + 2 :]
    else:
        i = text.index('role="right"')
        start = text.rindex("<member", 0, i)
        text = text[:start] + text[text.index("/>", i) + 2 :]
    path = tmp_path / "map.osm"
    path.write_text(text)
    with caplog.at_level(logging.WARNING, logger="uvilar.maps.lanelet2"):
        result = build_lanelet2(path, tmp_path / "out.zarr")
    warnings = [r.getMessage() for r in caplog.records if r.name == "uvilar.maps.lanelet2"]
    assert len(warnings) == 1 and warning in warnings[0], warnings
    if damage == "missing way":
        assert "names way 99999999, which is not in the file" in warnings[0]
    assert result.metadata.stats  # the rest of the map is built
    assert (tmp_path / "out.zarr" / "zarr.json").is_file()


# --- Argoverse 2 map archives --------------------------------------------------------------------
def _archive() -> Path:
    return next((AV2 / "train" / TRAIN_LOG / "map").glob("log_map_archive_*.json"))


ARCHIVE_NAME = "log_map_archive_x____PIT_city_1.json"
AV2_MAP_CASES: dict[str, tuple[Callable[[Path], Path], tuple[str, ...]]] = {
    "missing archive": (lambda d: d / ARCHIVE_NAME, ("does not exist",)),
    "FIFO": (lambda d: _fifo(d / ARCHIVE_NAME), ("FIFO", "not a regular file")),
    "huge archive": (lambda d: _sparse(d / ARCHIVE_NAME, (64 << 20) + 1), ("more than the 64 MiB",)),
    "malformed JSON": (lambda d: _write(d / ARCHIVE_NAME, _archive().read_bytes()[:-40]), ("not valid JSON",)),
    "nested too deep": (lambda d: _write(d / ARCHIVE_NAME, b"[" * 5000 + b"]" * 5000), ("nests deeper",)),
    "not an archive": (lambda d: _write(d / ARCHIVE_NAME, b'{"lanes": []}'), ("not an Argoverse 2 map archive",)),
    "no usable element": (
        lambda d: _write(d / ARCHIVE_NAME, b'{"lane_segments": {}, "drivable_areas": {}}'),
        ("hold no usable element",),
    ),
    "folder without archives": (lambda d: d, ("no Argoverse 2 map archive",)),
}


@pytest.mark.parametrize("case", sorted(AV2_MAP_CASES))
def test_av2_bad_archive(case: str, tmp_path: Path) -> None:
    make, needles = AV2_MAP_CASES[case]
    inputs = tmp_path / "in"
    inputs.mkdir()
    path = make(inputs)
    refused(lambda: build_av2(path, tmp_path / "out.zarr"), inputs, tmp_path / "out.zarr", *needles)


def test_av2_malformed_elements_are_skipped_with_one_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    data = json.loads(_archive().read_text())
    lanes = data["lane_segments"]
    first = next(iter(lanes))
    lanes[first]["left_lane_boundary"] = lanes[first]["left_lane_boundary"][:1]  # one point: no line
    second = list(lanes)[1]
    lanes[second]["right_lane_boundary"][0]["x"] = "east"
    data["drivable_areas"]["9"] = "not an object"
    path = tmp_path / ARCHIVE_NAME
    path.write_text(json.dumps(data))
    with caplog.at_level(logging.WARNING, logger="uvilar.maps.av2"):
        build_av2(path, tmp_path / "out.zarr")
    warnings = [r.getMessage() for r in caplog.records if r.name == "uvilar.maps.av2"]
    assert len(warnings) == 1 and "3 malformed elements skipped" in warnings[0], warnings
    assert (tmp_path / "out.zarr" / "zarr.json").is_file()


# --- Argoverse 2 logs ----------------------------------------------------------------------------
# the logs' feather tables need pyarrow (pip install 'uvilar[av2]'; scripts/setup.sh --test installs it)
needs_pyarrow = pytest.mark.skipif(
    importlib.util.find_spec("pyarrow") is None, reason="pyarrow is not installed (pip install 'uvilar[av2]')"
)


@pytest.fixture(scope="module")
def av2_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("av2store") / "pit.zarr"
    build_av2(AV2, out)
    return out


def _log_copy(tmp_path: Path) -> tuple[Path, Path]:
    root = tmp_path / "av2"
    shutil.copytree(AV2 / "train", root / "train")
    return root, root / "train" / TRAIN_LOG


def _corrupt(path: Path) -> None:
    path.write_bytes(b"ARROW1\x00\x00" + bytes(range(200)))


def _drop_columns(path: Path) -> None:
    import pyarrow.feather as feather

    table = feather.read_table(path)
    feather.write_feather(table.drop_columns(["qw"]), str(path))


AV2_LOG_CASES: dict[str, tuple[Callable[[Path], None], tuple[str, ...]]] = {
    "no poses": (
        lambda log: (log / "city_SE3_egovehicle.feather").unlink(),
        ("has no city_SE3_egovehicle.feather", "download"),
    ),
    "no intrinsics": (
        lambda log: (log / "calibration" / "intrinsics.feather").unlink(),
        ("has no calibration/intrinsics.feather",),
    ),
    "no extrinsics": (
        lambda log: (log / "calibration" / "egovehicle_SE3_sensor.feather").unlink(),
        ("has no calibration/egovehicle_SE3_sensor.feather",),
    ),
    "malformed pose table": (lambda log: _corrupt(log / "city_SE3_egovehicle.feather"), ("is not a feather table",)),
    "pose table is a FIFO": (
        lambda log: (
            ((log / "city_SE3_egovehicle.feather").unlink(), _fifo(log / "city_SE3_egovehicle.feather")) and None
        ),
        ("FIFO", "not a regular file"),
    ),
    "huge pose table": (
        lambda log: _sparse(log / "city_SE3_egovehicle.feather", (1 << 30) + 1) and None,
        ("more than the 1024 MiB",),
    ),
    "pose table without qw": (
        lambda log: _drop_columns(log / "city_SE3_egovehicle.feather"),
        ("lacks the column(s) ['qw']",),
    ),
    "no map to tell the city": (lambda log: shutil.rmtree(log / "map"), ("cannot tell the city", "map files")),
    "camera without calibration": (
        lambda log: _drop_camera(log / "calibration" / "intrinsics.feather", "ring_front_center"),
        ("no valid calibration for camera(s) ['ring_front_center']", "--cameras"),
    ),
}


def _drop_camera(path: Path, name: str) -> None:
    import pyarrow as pa
    import pyarrow.feather as feather

    table = feather.read_table(path)
    keep = pa.array([n != name for n in table.column("sensor_name").to_pylist()])
    feather.write_feather(table.filter(keep), str(path))


def _prepare(root: Path, store: Path, out: Path, **values: object) -> object:
    return prepare_with(ADAPTER, out, {"PIT": store}, {"dataroot": root, **values}, PrepareOptions(quiet=True))


@needs_pyarrow
@pytest.mark.parametrize("case", sorted(AV2_LOG_CASES))
def test_av2_bad_log(case: str, tmp_path: Path, av2_store: Path) -> None:
    damage, needles = AV2_LOG_CASES[case]
    root, log = _log_copy(tmp_path)
    damage(log)
    refused(lambda: _prepare(root, av2_store, tmp_path / "set"), root, tmp_path / "set", *needles)


@needs_pyarrow
def test_av2_bad_root_or_option(tmp_path: Path, av2_store: Path) -> None:
    root, _ = _log_copy(tmp_path)
    refused(lambda: _prepare(tmp_path / "nope", av2_store, tmp_path / "s"), root, tmp_path / "s", "is not a folder")
    refused(
        lambda: _prepare(root, av2_store, tmp_path / "s", cameras="front"),
        root,
        tmp_path / "s",
        "unknown Argoverse 2 camera",
    )
    refused(lambda: _prepare(root, av2_store, tmp_path / "s", step=0), root, tmp_path / "s", "--step")
    empty = tmp_path / "empty"
    empty.mkdir()
    refused(lambda: _prepare(empty, av2_store, tmp_path / "s"), root, tmp_path / "s", "no Argoverse 2 log")
    refused(lambda: _prepare(root, av2_store, root / "train"), root, tmp_path / "s", "--out")


@needs_pyarrow
def test_av2_set_images_stay_inside_the_data_root(tmp_path: Path, av2_store: Path) -> None:
    """The adapter lists images only under ``--dataroot`` (links included: the check is lexical, as for
    every dataset), the set records them relative to it, and a set edited to name an image outside
    it is refused when read."""
    from uvilar.datasets.samples import read_sample_set

    root, log = _log_copy(tmp_path)
    outside = tmp_path / "elsewhere.jpg"
    image = sorted((log / "sensors" / "cameras" / "ring_front_center").glob("*.jpg"))[0]
    shutil.copyfile(image, outside)
    image.unlink()
    image.symlink_to(outside)  # a link into another tree is read, under its name inside the root
    sset, _ = _prepare(root, av2_store, tmp_path / "set")  # type: ignore[misc]
    rows = [json.loads(line) for line in (sset / "samples.jsonl").read_text().splitlines()]
    paths = [c["image_path"] for r in rows for c in r["frame"]["cameras"]]
    assert paths and all(not p.startswith(("/", "..")) for p in paths), paths[:3]
    text = (sset / "samples.jsonl").read_text().replace(paths[0], "../../elsewhere.jpg", 1)
    (sset / "samples.jsonl").write_text(text)
    before = digest(root)
    with pytest.raises(UvilarError, match="outside the data root") as e:
        read_sample_set(sset)
    assert "\n" not in str(e.value)
    assert_untouched(before, root)


@needs_pyarrow
def test_av2_unreadable_image_and_missing_pose_are_skipped_with_reasons(tmp_path: Path, av2_store: Path) -> None:
    import pyarrow as pa
    import pyarrow.feather as feather

    root, log = _log_copy(tmp_path)
    images = sorted((log / "sensors" / "cameras" / "ring_front_center").glob("*.jpg"))
    images[0].write_bytes(b"not a jpeg")
    poses = feather.read_table(log / "city_SE3_egovehicle.feather")
    t_last = int(images[-1].stem)
    keep = pa.array([t < t_last - 60_000_000 for t in poses.column("timestamp_ns").to_pylist()])
    feather.write_feather(poses.filter(keep), str(log / "city_SE3_egovehicle.feather"))
    _, skipped = _prepare(root, av2_store, tmp_path / "set")  # type: ignore[misc]
    reasons = sorted(s.reason for s in skipped)
    assert reasons == ["missing_pose", "unreadable_image"], skipped
