"""The bad-input matrix, datasets and simulator side: `uvilar datasets prepare|simulate|info`.

Each bad case asserts: the exit status, one error line that names the fix, no sample set that
looks complete (no ``manifest.json`` under ``--out``) and every input untouched (checksums of the
input folder before and after). The few good cases (relative paths, a real overwrite) check that
the set works: it opens with ``LocalizationDataset`` and an item loads.
"""

from __future__ import annotations

import importlib.util
import json
import os
import socket
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np
import pytest

from uvilar.io import write_image

from .conftest import (
    REPO,
    SHARED,
    assert_nothing_read_outside,
    assert_one_line_error,
    assert_untouched,
    cli,
    cli_subprocess,
    digest,
    files_opened,
)

UTM32 = "EPSG:32632"
# a store around the real first KITTI packet (Karlsruhe), as tests/datasets uses
BOUNDS = (458400.0, 5429050.0, 458850.0, 5429500.0)
HEADER = "image_path,fx,fy,cx,cy,cam_z_m,x_m,y_m,yaw_deg\n"
GOOD_ROW = "img/a.png,50,50,30,20,1.5,458600,5429200,10\n"


def _load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small real tile store (the datasets tests' ``make_store``)."""
    make_store = _load(REPO / "tests" / "datasets" / "conftest.py", "uvilar_reliability_datasets_conftest").make_store
    return Path(make_store(tmp_path_factory.mktemp("store") / "k.zarr", UTM32, BOUNDS, 0.5, 3).path)


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory: pytest.TempPathFactory, load_generator: Callable[[str], ModuleType]) -> Path:
    gen = load_generator("kitti")
    return Path(gen.generate(tmp_path_factory.mktemp("kitti-data") / "kitti", SHARED, num_frames=3))


def write_table(folder: Path, rows: str = GOOD_ROW, header: str = HEADER, name: str = "good.csv") -> Path:
    """``folder/name`` (a custom table) and ``folder/img/a.png`` (a real 60×40 image)."""
    (folder / "img").mkdir(parents=True, exist_ok=True)
    write_image(folder / "img" / "a.png", np.full((40, 60, 3), 90, np.uint8))  # any path: OpenCV gets bytes
    table = folder / name
    table.write_text(header + rows)
    return table


def prepare_custom(table: Path, store: Path, out: Path, *extra: str | Path) -> list[str | Path]:
    return ["datasets", "prepare", "custom", "--table", table, "--store", store, "--out", out, "--quiet", *extra]


def assert_no_new_set(out: Path) -> None:
    """No sample set at ``out`` (none existed before) and no staging folder beside it."""
    assert not (out / "manifest.json").exists(), f"{out} looks complete after a failed command"
    assert not list(out.parent.glob(f".{out.name}.*")), "staging folders left behind"


def check_refused(
    args: list[str | Path], inputs: Path, out: Path, *words: str, rc: int = 1, run: Callable[..., object] = cli
) -> None:
    """The case contract: exit ``rc``, one line naming the fix, no new set, ``inputs`` untouched."""
    before = digest(inputs)
    had_set = (out / "manifest.json").exists()
    r = run(*args)
    assert_one_line_error(r, *words, rc=rc)  # type: ignore[arg-type]
    assert_untouched(before, inputs)
    if not had_set:
        assert_no_new_set(out)


# --- 1. data loss: --overwrite replaces only a sample set, never an input or a foreign folder ------------


def test_overwrite_out_is_the_table_folder(tmp_path: Path, store: Path) -> None:
    """The reported data loss: the table, its images and the folder survive."""
    table = write_table(tmp_path / "cust")
    check_refused(
        prepare_custom(table, store, tmp_path / "cust", "--overwrite"),
        tmp_path,
        tmp_path / "cust",
        "holds an input",
        "choose an --out",
    )


def test_overwrite_out_is_a_foreign_folder(tmp_path: Path, store: Path) -> None:
    table = write_table(tmp_path / "cust")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("years of work")
    check_refused(
        prepare_custom(table, store, tmp_path / "mine", "--overwrite"),
        tmp_path,
        tmp_path / "mine",
        "not a sample set",
        "choose another --out",
    )


def test_overwrite_out_is_a_set_that_holds_the_images(tmp_path: Path, store: Path) -> None:
    """A real sample set, but the table's images live inside it: replacing it would delete them."""
    table = write_table(tmp_path / "cust")
    out = tmp_path / "set"
    assert cli(*prepare_custom(table, store, out)).rc == 0
    (out / "img").mkdir()
    (out / "img" / "b.png").write_bytes((tmp_path / "cust" / "img" / "a.png").read_bytes())
    table2 = tmp_path / "cust" / "inside.csv"
    table2.write_text(HEADER + f"{out / 'img' / 'b.png'},50,50,30,20,1.5,458600,5429200,10\n")
    check_refused(
        prepare_custom(table2, store, out, "--overwrite", "--data-root", tmp_path), tmp_path, out, "holds an input"
    )


def test_overwrite_out_is_the_store(tmp_path: Path, store: Path) -> None:
    table = write_table(tmp_path / "cust")
    before = digest(store)
    check_refused(prepare_custom(table, store, store, "--overwrite"), tmp_path, store, "holds an input")
    assert_untouched(before, store)


def test_overwrite_out_is_the_kitti_root(tmp_path: Path, kitti_root: Path, store: Path) -> None:
    check_refused(
        [
            "datasets",
            "prepare",
            "kitti",
            "--root",
            kitti_root,
            "--store",
            store,
            "--out",
            kitti_root,
            "--overwrite",
            "--quiet",
        ],
        kitti_root,
        kitti_root,
        "holds an input",
    )


def test_out_is_a_regular_file(tmp_path: Path, store: Path) -> None:
    table = write_table(tmp_path / "cust")
    (tmp_path / "notes.txt").write_text("keep me")
    check_refused(
        prepare_custom(table, store, tmp_path / "notes.txt", "--overwrite"),
        tmp_path,
        tmp_path / "notes.txt",
        "regular file",
        "choose another --out",
    )


@pytest.mark.parametrize("command", ["prepare", "simulate"])
def test_out_under_a_regular_file(tmp_path: Path, store: Path, command: str) -> None:
    table = write_table(tmp_path / "cust")
    (tmp_path / "notes.txt").write_text("keep me")
    out = tmp_path / "notes.txt" / "set"
    args = (
        prepare_custom(table, store, out)
        if command == "prepare"
        else ["datasets", "simulate", "--store", store, "--out", out, "--quiet"]
    )
    before = digest(tmp_path)
    r = cli(*args)
    assert_one_line_error(r, "regular file", "choose a --out", rc=1)
    assert_untouched(before, tmp_path)


@pytest.mark.parametrize("what", ["store", "foreign"])
def test_simulate_overwrite_refuses_what_it_did_not_write(tmp_path: Path, store: Path, what: str) -> None:
    out = store if what == "store" else tmp_path / "mine"
    if what == "foreign":
        out.mkdir()
        (out / "data.bin").write_bytes(b"\x00" * 64)
    check_refused(
        ["datasets", "simulate", "--store", store, "--out", out, "--overwrite", "--quiet"],
        out,
        out,
        "holds an input" if what == "store" else "not a sample set",
    )


def test_overwrite_replaces_a_set_it_wrote(tmp_path: Path, store: Path) -> None:
    """The control case: a set is replaced whole, with nothing left beside it."""
    table = write_table(tmp_path / "cust")
    out = tmp_path / "set"
    assert cli(*prepare_custom(table, store, out)).rc == 0
    first = (out / "manifest.json").read_text()
    assert cli(*prepare_custom(table, store, out, "--overwrite", "--seed", "3")).rc == 0
    assert (out / "manifest.json").read_text() != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cust", "set"]


# --- 2. relative paths: resolved once against the current directory ------------------------------------


def _loads(set_dir: Path) -> None:
    from uvilar.datasets.loader import LocalizationDataset

    item = LocalizationDataset(set_dir, image_size=(16, 32), map_resolution_m=1.0)[0]
    assert item["images"].shape == (1, 3, 16, 32)


def test_relative_table_path_from_another_directory(tmp_path: Path, store: Path) -> None:
    write_table(tmp_path / "cust")
    r = cli_subprocess(
        "datasets",
        "prepare",
        "custom",
        "--table",
        "cust/good.csv",
        "--store",
        store,
        "--out",
        "sets/rel",
        "--quiet",
        cwd=tmp_path,
    )
    assert r.rc == 0, r.err
    sample = json.loads((tmp_path / "sets" / "rel" / "samples.jsonl").read_text().splitlines()[0])
    assert sample["frame"]["cameras"][0]["image_path"] == "img/a.png"  # relative to its data root, not doubled
    manifest = json.loads((tmp_path / "sets" / "rel" / "manifest.json").read_text())
    assert manifest["data_root"] == str((tmp_path / "cust").resolve())
    _loads(tmp_path / "sets" / "rel")


def test_relative_kitti_root_from_another_directory(tmp_path: Path, kitti_root: Path, store: Path) -> None:
    r = cli_subprocess(
        "datasets",
        "prepare",
        "kitti",
        "--root",
        kitti_root.name,
        "--store",
        store,
        "--out",
        tmp_path / "k",
        "--quiet",
        cwd=kitti_root.parent,
    )
    assert r.rc == 0, r.err
    sample = json.loads((tmp_path / "k" / "samples.jsonl").read_text().splitlines()[0])
    assert sample["frame"]["cameras"][0]["image_path"].startswith("2011_09_26/")
    _loads(tmp_path / "k")


# --- 3. bad values ---------------------------------------------------------------------------------------

BAD_CAMERAS = {
    "fx_zero": ("fx", "0", "fx and fy must be > 0"),
    "fx_negative": ("fx", "-50", "fx and fy must be > 0"),
    "cx_nan": ("cx", "nan", "intrinsics are not finite"),
    "fy_inf": ("fy", "inf", "intrinsics are not finite"),
    "mount_inf": ("cam_z_m", "inf", "mount (cam_to_vehicle) is not a rigid transform"),
    "mount_pitch_nan": ("cam_pitch_deg", "nan", "mount (cam_to_vehicle) is not a rigid transform"),
}


@pytest.mark.parametrize("case", sorted(BAD_CAMERAS))
def test_bad_camera_values(tmp_path: Path, store: Path, case: str) -> None:
    column, value, words = BAD_CAMERAS[case]
    header = HEADER.rstrip("\n") + ("" if column in HEADER else f",{column}") + "\n"
    cols = header.strip().split(",")
    vals = GOOD_ROW.strip().split(",") + ([] if column in HEADER else ["0"])
    vals[cols.index(column)] = value
    table = write_table(tmp_path / "cust", ",".join(vals) + "\n", header)
    check_refused(
        prepare_custom(table, store, tmp_path / "set"),
        tmp_path,
        tmp_path / "set",
        "invalid_camera",
        words,
        "fix those frames",
    )


@pytest.mark.parametrize("content", [b"", b"this is not a picture\n"], ids=["zero_bytes", "text"])
def test_undecodable_images_are_found_at_prepare_time(tmp_path: Path, store: Path, content: bytes) -> None:
    table = write_table(tmp_path / "cust")
    (tmp_path / "cust" / "img" / "a.png").write_bytes(content)
    check_refused(
        prepare_custom(table, store, tmp_path / "set"),
        tmp_path,
        tmp_path / "set",
        "unreadable_image",
        "fix those frames",
    )


def test_an_undecodable_image_among_good_ones_is_skipped_and_counted(tmp_path: Path, store: Path) -> None:
    table = write_table(tmp_path / "cust", GOOD_ROW + GOOD_ROW.replace("a.png", "b.png"))
    (tmp_path / "cust" / "img" / "b.png").write_bytes(b"")
    r = cli(*prepare_custom(table, store, tmp_path / "set"))
    assert r.rc == 0, r.err
    assert "skipped 1 frames: unreadable_image 1" in r.out
    _loads(tmp_path / "set")


@pytest.mark.parametrize("value", ["1", "-64", "0", "nan", "inf"])
@pytest.mark.parametrize("command", ["prepare", "simulate"])
def test_bad_crop_size(tmp_path: Path, store: Path, command: str, value: str) -> None:
    table = write_table(tmp_path / "cust")
    out = tmp_path / "set"
    args = (
        prepare_custom(table, store, out)
        if command == "prepare"
        else ["datasets", "simulate", "--store", store, "--out", out, "--quiet"]
    )
    check_refused([*args, f"--crop-size-m={value}"], tmp_path, out, "--crop-size-m")


@pytest.mark.parametrize("value", ["nan", "inf", "0", "-2"])
def test_simulate_bad_fps(tmp_path: Path, store: Path, value: str) -> None:
    check_refused(
        ["datasets", "simulate", "--store", store, "--out", tmp_path / "set", f"--fps={value}", "--quiet"],
        store,
        tmp_path / "set",
        "--fps",
        "finite number > 0",
        rc=2,
    )


@pytest.mark.parametrize("command", ["prepare", "simulate"])
def test_negative_seed(tmp_path: Path, store: Path, command: str) -> None:
    table = write_table(tmp_path / "cust")
    args = (
        prepare_custom(table, store, tmp_path / "set")
        if command == "prepare"
        else ["datasets", "simulate", "--store", store, "--out", tmp_path / "set", "--quiet"]
    )
    check_refused([*args, "--seed=-1"], tmp_path, tmp_path / "set", "--seed", "≥ 0")


MALFORMED_TABLES = {
    "json_syntax": ("t.json", b'[{"image_path": "img/a.png", "fx": 50,', ("not valid JSON (expecting", "fix the file")),
    "json_not_rows": ("t.json", b"[1, 2, 3]", ("list of row objects", "one object per camera image")),
    "jsonl_syntax": ("t.jsonl", b'{"image_path": "img/a.png"}\n{oops}\n', ("not valid JSON", "fix the file")),
    "csv_not_utf8": (
        "t.csv",
        HEADER.encode() + b"img/\xff\xfe.png,50,50,30,20,1.5,458600,5429200,10\n",
        ("is not UTF-8 text", "save it as UTF-8"),
    ),
    "csv_nul_bytes": (
        "t.csv",
        HEADER.encode() + GOOD_ROW.replace("50,", "5\x000,", 1).encode(),
        ("NUL bytes", "export the table again"),
    ),
    "header_only": ("t.csv", HEADER.encode(), ("has no rows", "add one row per camera image")),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_TABLES))
def test_malformed_tables(tmp_path: Path, store: Path, case: str) -> None:
    name, content, words = MALFORMED_TABLES[case]
    write_table(tmp_path / "cust")
    (tmp_path / "cust" / name).write_bytes(content)
    check_refused(prepare_custom(tmp_path / "cust" / name, store, tmp_path / "set"), tmp_path, tmp_path / "set", *words)


@pytest.mark.parametrize(
    ("drop", "named"),
    [
        ("fx", "fx"),
        ("yaw_deg", "yaw_deg or heading_deg"),
        ("x_m,y_m", "lat_deg, lon_deg or x_m, y_m"),
        ("image_path", "image_path"),
    ],
)
def test_a_missing_required_column_is_named(tmp_path: Path, store: Path, drop: str, named: str) -> None:
    cols = HEADER.strip().split(",")
    vals = GOOD_ROW.strip().split(",")
    keep = [i for i, c in enumerate(cols) if c not in drop.split(",")]
    table = write_table(
        tmp_path / "cust", ",".join(vals[i] for i in keep) + "\n", ",".join(cols[i] for i in keep) + "\n"
    )
    check_refused(
        prepare_custom(table, store, tmp_path / "set"),
        tmp_path,
        tmp_path / "set",
        f"lacks required column(s) {named}",
        "add them",
        "required:",
    )


# --- 4. the rest of the lists on this side ---------------------------------------------------------


@pytest.mark.parametrize(
    ("flag", "value"), [("--step", "0"), ("--max-shift-m", "nan"), ("--max-shift-m", "-5"), ("--max-yaw-deg", "inf")]
)
def test_kitti_bad_numbers(tmp_path: Path, kitti_root: Path, store: Path, flag: str, value: str) -> None:
    check_refused(
        [
            "datasets",
            "prepare",
            "kitti",
            "--root",
            kitti_root,
            "--store",
            store,
            "--out",
            tmp_path / "k",
            f"{flag}={value}",
            "--quiet",
        ],
        kitti_root,
        tmp_path / "k",
        flag,
    )


@pytest.mark.parametrize(
    "line",
    [
        "2011_09_26/2011_09_26_drive_0001_sync/abc.png 0 0 0",
        "2011_09_26/2011_09_26_drive_0001_sync/0000000000.png nan 0 0",
        "2011_09_26/2011_09_26_drive_0001_sync/0000000000.png 0.1 x 0",
    ],
)
def test_kitti_bad_split_file_lines(tmp_path: Path, kitti_root: Path, store: Path, line: str) -> None:
    split = tmp_path / "split.txt"
    split.write_text(line + "\n")
    check_refused(
        [
            "datasets",
            "prepare",
            "kitti",
            "--root",
            kitti_root,
            "--store",
            store,
            "--split-file",
            split,
            "--out",
            tmp_path / "k",
            "--quiet",
        ],
        kitti_root,
        tmp_path / "k",
        "split.txt:1",
        "fix that line",
    )


def test_info_plot_under_a_regular_file(tmp_path: Path, store: Path) -> None:
    table = write_table(tmp_path / "cust")
    assert cli(*prepare_custom(table, store, tmp_path / "set")).rc == 0
    (tmp_path / "notes.txt").write_text("keep me")
    before = digest(tmp_path)
    r = cli("datasets", "info", tmp_path / "set", "--plot", tmp_path / "notes.txt" / "plot.png")
    assert_one_line_error(r, "--plot", "regular file", rc=1)
    assert_untouched(before, tmp_path)


def test_overwrite_out_is_the_nuscenes_dataroot(tmp_path: Path, store: Path) -> None:
    """Refused before the devkit reads anything."""
    root = tmp_path / "nuscenes"
    (root / "v1.0-mini").mkdir(parents=True)
    (root / "v1.0-mini" / "scene.json").write_text("[]")
    check_refused(
        [
            "datasets",
            "prepare",
            "nuscenes",
            "--dataroot",
            root,
            "--store",
            store,
            "--out",
            root,
            "--overwrite",
            "--quiet",
        ],
        root,
        root,
        "holds an input",
    )


def test_out_is_a_symlink(tmp_path: Path, store: Path) -> None:
    table = write_table(tmp_path / "cust")
    (tmp_path / "link").symlink_to(tmp_path / "cust")
    check_refused(
        prepare_custom(table, store, tmp_path / "link", "--overwrite"),
        tmp_path,
        tmp_path / "link",
        "symbolic link",
        "pass the folder it points to",
    )


def test_a_second_writer_of_the_same_out_stops_at_once(tmp_path: Path, store: Path) -> None:
    """Another live uvilar holds the lock: a one-line refusal naming it; its lock stays."""
    table = write_table(tmp_path / "cust")
    lock = tmp_path / ".set.lock"
    lock.write_text(json.dumps({"pid": os.getppid(), "host": socket.gethostname(), "started": "earlier"}))
    before = digest(tmp_path / "cust")
    r = cli(*prepare_custom(table, store, tmp_path / "set"))
    assert_one_line_error(r, "being written by another uvilar", f"pid {os.getppid()}", "wait for it", rc=1)
    assert_untouched(before, tmp_path / "cust")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".set.lock", "cust"]  # the owner's lock stays


@pytest.mark.parametrize(
    ("columns", "values", "words"),
    [
        ("width_px,height_px", "0,40", "image size must be > 0"),
        ("timestamp_s", "nan", "timestamp_s is not finite"),
    ],
)
def test_bad_sizes_and_timestamps(tmp_path: Path, store: Path, columns: str, values: str, words: str) -> None:
    table = write_table(
        tmp_path / "cust", GOOD_ROW.rstrip("\n") + f",{values}\n", HEADER.rstrip("\n") + f",{columns}\n"
    )
    check_refused(prepare_custom(table, store, tmp_path / "set"), tmp_path, tmp_path / "set", words, "fix those frames")


def test_a_json_row_with_a_bad_matrix(tmp_path: Path, store: Path) -> None:
    write_table(tmp_path / "cust")
    rows = [{"image_path": "img/a.png", "intrinsics": "fifty", "x_m": 458600, "y_m": 5429200, "yaw_deg": 0}]
    (tmp_path / "cust" / "t.json").write_text(json.dumps(rows))
    check_refused(
        prepare_custom(tmp_path / "cust" / "t.json", store, tmp_path / "set"),
        tmp_path,
        tmp_path / "set",
        "invalid_camera",
        "intrinsics must be a matrix of numbers",
        "fix those frames",
    )


def test_a_gnss_log_without_a_prior_heading(tmp_path: Path, store: Path) -> None:
    table = write_table(
        tmp_path / "cust", "img/a.png,50,50,30,20,458600,5429200\n", "image_path,fx,fy,cx,cy,prior_x_m,prior_y_m\n"
    )
    check_refused(
        prepare_custom(table, store, tmp_path / "set"),
        tmp_path,
        tmp_path / "set",
        "lacks required column(s) prior_yaw_deg or prior_heading_deg",
        "add them",
    )


def test_simulate_image_scale_nan(tmp_path: Path, store: Path) -> None:
    check_refused(
        ["datasets", "simulate", "--store", store, "--out", tmp_path / "set", "--image-scale=nan", "--quiet"],
        store,
        tmp_path / "set",
        "--image-scale",
        "finite number",
    )


def test_info_plot_is_a_folder(tmp_path: Path, store: Path) -> None:
    table = write_table(tmp_path / "cust")
    assert cli(*prepare_custom(table, store, tmp_path / "set")).rc == 0
    before = digest(tmp_path)
    r = cli("datasets", "info", tmp_path / "set", "--plot", tmp_path / "cust")
    assert_one_line_error(r, "--plot", "is a folder", "pass the path of a png file", rc=1)
    assert_untouched(before, tmp_path)


@pytest.fixture(scope="module")
def osm_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real OSM-built store (Berlin, Siegessäule), as the simulator needs."""
    from uvilar.maps.build import build_store
    from uvilar.maps.osm import OsmSource

    out = tmp_path_factory.mktemp("osm-store") / "berlin.zarr"
    build_store(OsmSource(SHARED / "osm" / "berlin-siegessaeule.osm.gz"), out, quiet=True)
    return out


def test_simulate_over_a_damaged_overview(tmp_path: Path, osm_store: Path) -> None:
    """64 flipped bytes in the overview shard: one line naming the store and the rebuild."""
    import shutil

    store = tmp_path / "berlin.zarr"
    shutil.copytree(osm_store, store)
    shard = next(p for p in sorted((store / "overview").rglob("*")) if p.is_file() and p.name != "zarr.json")
    data = bytearray(shard.read_bytes())
    for i in range(len(data) // 3, len(data) // 3 + 64):
        data[i] ^= 0xFF
    shard.write_bytes(bytes(data))
    check_refused(
        [
            "datasets",
            "simulate",
            "--store",
            store,
            "--out",
            tmp_path / "set",
            "--drives",
            "1",
            "--frames-per-drive",
            "1",
            "--image-scale",
            "0.05",
            "--workers",
            "1",
            "--quiet",
        ],
        store,
        tmp_path / "set",
        "overview",
        "rebuild it with `uvilar maps build --force`",
    )


DAMAGED_SETS = {
    "samples_line_garbled": ("samples.jsonl", lambda t: t[: len(t) // 2] + "\n", "line 1 is not a valid record"),
    "samples_record_wrong": ("samples.jsonl", lambda t: '{"frame": 3}\n', "line 1 is not a valid record"),
    "samples_missing": ("samples.jsonl", None, "cannot read"),
    "manifest_a_list": ("manifest.json", lambda t: "[1, 2]", "not a sample-set manifest"),
    "manifest_without_stores": (
        "manifest.json",
        lambda t: json.dumps({k: v for k, v in json.loads(t).items() if k != "stores"}),
        "lacks stores",
    ),
}


@pytest.mark.parametrize("case", sorted(DAMAGED_SETS))
def test_info_on_a_damaged_set(tmp_path: Path, store: Path, case: str) -> None:
    name, damage, words = DAMAGED_SETS[case]
    table = write_table(tmp_path / "cust")
    assert cli(*prepare_custom(table, store, tmp_path / "set")).rc == 0
    target = tmp_path / "set" / name
    if damage is None:
        target.unlink()
    else:
        target.write_text(damage(target.read_text()))
    before = digest(tmp_path)
    r = cli("datasets", "info", tmp_path / "set")
    assert_one_line_error(r, words, "prepare", rc=1)
    assert_untouched(before, tmp_path)


@pytest.mark.parametrize("command", ["prepare", "simulate"])
def test_out_inside_the_store(tmp_path: Path, store: Path, command: str) -> None:
    table = write_table(tmp_path / "cust")
    out = store / "sets" / "a"
    args: list[str | Path] = (
        prepare_custom(table, store, out)
        if command == "prepare"
        else ["datasets", "simulate", "--store", store, "--out", out, "--quiet"]
    )
    check_refused(args, store, out, "inside the tile store", "choose an --out outside the store")
    assert not (store / "sets").exists()


@pytest.mark.parametrize("which", ["missing", "folder"])
def test_table_missing_or_a_folder(tmp_path: Path, store: Path, which: str) -> None:
    write_table(tmp_path / "cust")
    table = tmp_path / "cust" / ("nosuch.csv" if which == "missing" else "img")
    check_refused(
        prepare_custom(table, store, tmp_path / "set"),
        tmp_path,
        tmp_path / "set",
        "does not exist" if which == "missing" else "is a folder",
        "pass --table",
    )


@pytest.mark.parametrize("value", ["train=nan", "train=inf,test=1", "train=-1,test=2", "train=0", "train:1"])
def test_simulate_bad_split_fractions(tmp_path: Path, store: Path, value: str) -> None:
    check_refused(
        ["datasets", "simulate", "--store", store, "--out", tmp_path / "set", f"--split-fractions={value}", "--quiet"],
        store,
        tmp_path / "set",
        "--split-fractions",
        "train=0.8,val=0.1,test=0.1",
    )


# --- a shared set's noise record, re-read by training to draw fresh priors (data.fresh_priors)

HOSTILE_NOISE = {
    "nan": {"name": "fine", "params": {"max_translation_m": float("nan")}},
    "inf-drift": {"name": "drift", "params": {"max_translation_m": float("inf")}},
    "negative": {"name": "fine", "params": {"max_translation_m": -1}},
    "huge": {"name": "fine", "params": {"max_translation_m": 1e9}},
    "string": {"name": "fine", "params": {"max_translation_m": "x"}},
    "unknown-key": {"name": "fine", "params": {"bogus": 1}},
    "params-a-list": {"name": "fine", "params": [1, 2]},
    "name-a-list": {"name": ["x"]},
}


@pytest.mark.parametrize("record", HOSTILE_NOISE.values(), ids=HOSTILE_NOISE.keys())
def test_a_hostile_noise_record_keeps_the_stored_priors_and_says_why(record: dict[str, object]) -> None:
    """No exception, no model whose draws could leave the set's ±2 m / ±2° search region: training
    keeps the stored priors and logs the reason (``recorded_noise_model``)."""
    from uvilar.datasets.noise import recorded_noise_model

    model, why = recorded_noise_model(record, 2.0, 2.0)
    assert model is None, why
    assert why and "\n" not in why


# --- files from strangers: a set, a table or a manifest names only files inside its data root ---------------


def _set_with(
    tmp_path: Path,
    store: Path,
    edit: Callable[[dict[str, object]], None] | None = None,
    manifest_edit: Callable[[dict[str, object]], None] | None = None,
) -> Path:
    """A good custom set at ``tmp_path/set`` whose first sample (and manifest) ``edit`` changes."""
    table = write_table(tmp_path / "cust")
    out = tmp_path / "set"
    assert cli(*prepare_custom(table, store, out)).rc == 0
    if edit is not None:
        lines = (out / "samples.jsonl").read_text().splitlines()
        first = json.loads(lines[0])
        edit(first)
        (out / "samples.jsonl").write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")
    if manifest_edit is not None:
        m = json.loads((out / "manifest.json").read_text())
        manifest_edit(m)
        (out / "manifest.json").write_text(json.dumps(m))
    return out


def _image_path(value: str) -> Callable[[dict[str, object]], None]:
    def edit(sample: dict[str, object]) -> None:
        sample["frame"]["cameras"][0]["image_path"] = value  # type: ignore[index]

    return edit


OUTSIDE_PATHS = {
    "dotdot_passwd": "../../../../../../../../etc/passwd",
    "absolute_passwd": "/etc/passwd",
    "dotdot_sibling": "../set/samples.jsonl",
}


@pytest.mark.parametrize("case", sorted(OUTSIDE_PATHS))
def test_info_refuses_a_set_naming_a_file_outside_its_data_root(tmp_path: Path, store: Path, case: str) -> None:
    out = _set_with(tmp_path, store, _image_path(OUTSIDE_PATHS[case]))
    before = digest(tmp_path)
    with files_opened() as opened:
        r = cli("datasets", "info", out)
    assert_one_line_error(r, "lies outside the data root", "--data-root", rc=1)
    assert any(p.endswith("samples.jsonl") for p in opened)  # the hook sees the reads
    assert_nothing_read_outside(opened, tmp_path)
    assert_untouched(before, tmp_path)


def test_an_image_outside_the_data_root_is_read_with_an_explicit_data_root(tmp_path: Path, store: Path) -> None:
    """The control: the user names a root that holds the image (``--data-root``), and the set reads."""
    other = tmp_path / "elsewhere"
    (other / "img").mkdir(parents=True)
    cv2.imwrite(str(other / "img" / "a.png"), np.full((40, 60, 3), 90, np.uint8))
    out = _set_with(tmp_path, store, _image_path(str(other / "img" / "a.png")))
    assert_one_line_error(cli("datasets", "info", out), "lies outside the data root", "--data-root")
    r = cli("datasets", "info", out, "--data-root", tmp_path)
    assert r.rc == 0, r.err


@pytest.mark.parametrize("root", ["/", "/etc"])
def test_a_manifest_recording_a_system_folder_as_data_root_is_refused(tmp_path: Path, store: Path, root: str) -> None:
    out = _set_with(tmp_path, store, _image_path("passwd"), lambda m: m.update(data_root=root))
    assert_one_line_error(cli("datasets", "info", out), "system folder", "--data-root", rc=1)


@pytest.fixture()
def listener() -> Iterator[socket.socket]:
    """A TCP port on 127.0.0.1 that records whether anything connected to it."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    srv.setblocking(False)
    yield srv
    srv.close()


def _connected(srv: socket.socket) -> bool:
    try:
        conn, _ = srv.accept()
    except BlockingIOError:
        return False
    conn.close()
    return True


@pytest.mark.parametrize("scheme", ["http", "s3", "file"])
def test_a_url_store_in_a_manifest_is_reported_remote_and_not_opened(
    tmp_path: Path, store: Path, scheme: str, listener: socket.socket, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``datasets info`` says where the stores live and opens none; reading the set for data refuses."""
    from uvilar.datasets.loader import LocalizationDataset

    monkeypatch.delenv("UVILAR_ALLOW_REMOTE_STORES", raising=False)
    port = listener.getsockname()[1]
    url = {"http": f"http://127.0.0.1:{port}/store.zarr", "s3": "s3://bucket/store.zarr", "file": f"file://{store}"}[
        scheme
    ]
    out = _set_with(tmp_path, store, None, lambda m: m["stores"]["default"].update(path=url))  # type: ignore[index]
    with files_opened() as opened:
        r = cli("datasets", "info", out)
    assert_nothing_read_outside(opened, out)  # not even the local store a file:// URL names
    assert r.rc == 0, r.err
    assert "remote (not opened" in r.out and "UVILAR_ALLOW_REMOTE_STORES=1" in r.out
    r = cli("datasets", "info", out, "--json")
    assert json.loads(r.out)["store_locations"] == {"default": "remote"}
    plot = tmp_path / "plot.png"
    assert cli("datasets", "info", out, "--plot", plot).rc == 0 and plot.is_file()
    from uvilar.errors import UvilarError

    with pytest.raises(UvilarError, match=r"is a URL .*UVILAR_ALLOW_REMOTE_STORES=1, or pass --store default=PATH"):
        LocalizationDataset(out)
    assert not _connected(listener), "a request was sent to the URL of a shared set's store"


@pytest.mark.parametrize("kind", ["fifo", "folder", "devnull"])
def test_a_table_image_that_is_not_a_regular_file_is_skipped_and_counted(
    tmp_path: Path, store: Path, kind: str
) -> None:
    table = write_table(tmp_path / "cust", GOOD_ROW + GOOD_ROW.replace("a.png", "b.png"))
    b = tmp_path / "cust" / "img" / "b.png"
    if kind == "fifo":
        os.mkfifo(b)
    elif kind == "folder":
        b.mkdir()
    else:
        b.symlink_to("/dev/null")
    r = cli_subprocess(*prepare_custom(table, store, tmp_path / "set"), timeout=120)  # a FIFO must not block
    assert r.rc == 0, r.err
    assert "skipped 1 frames: missing_image 1" in r.out
    _loads(tmp_path / "set")


def test_a_set_image_replaced_by_a_fifo_fails_at_once(tmp_path: Path, store: Path) -> None:
    from uvilar.datasets.loader import LocalizationDataset
    from uvilar.errors import UvilarError

    out = _set_with(tmp_path, store)
    image = tmp_path / "cust" / "img" / "a.png"
    image.unlink()
    os.mkfifo(image)
    with pytest.raises(UvilarError, match=r"is a FIFO .*not a regular file"):
        LocalizationDataset(out, image_size=(16, 32), map_resolution_m=1.0)[0]


@pytest.mark.parametrize("image", ["../outside.png", "/etc/hostname"])
def test_a_table_naming_an_image_outside_its_folder_is_refused(tmp_path: Path, store: Path, image: str) -> None:
    cv2.imwrite(str(tmp_path / "outside.png"), np.full((40, 60, 3), 90, np.uint8))
    table = write_table(tmp_path / "cust", GOOD_ROW.replace("img/a.png", image))
    recorded: list[str] = []

    def run(*args: str | Path) -> object:
        with files_opened() as opened:
            r = cli(*args)
        recorded.extend(opened)
        return r

    check_refused(
        prepare_custom(table, store, tmp_path / "set"),
        tmp_path,
        tmp_path / "set",
        "row 1",
        "lies outside the data root",
        "--data-root",
        run=run,
    )
    assert_nothing_read_outside(recorded, tmp_path / "cust", tmp_path / ".set.lock", tmp_path / "set", store)


def test_a_table_naming_an_image_outside_its_folder_prepares_with_data_root(tmp_path: Path, store: Path) -> None:
    """The control: ``--data-root`` names the folder that holds the images."""
    cv2.imwrite(str(tmp_path / "outside.png"), np.full((40, 60, 3), 90, np.uint8))
    table = write_table(tmp_path / "cust", GOOD_ROW.replace("img/a.png", "../outside.png"))
    r = cli(*prepare_custom(table, store, tmp_path / "set", "--data-root", tmp_path))
    assert r.rc == 0, r.err
    sample = json.loads((tmp_path / "set" / "samples.jsonl").read_text().splitlines()[0])
    assert sample["frame"]["cameras"][0]["image_path"] == "outside.png"
    _loads(tmp_path / "set")


def test_two_rows_for_one_camera_of_a_frame_are_refused(tmp_path: Path, store: Path) -> None:
    header = HEADER.rstrip("\n") + ",frame_id,camera\n"
    rows = GOOD_ROW.rstrip("\n") + ",f1,front\n" + GOOD_ROW.replace("458600", "458650").rstrip("\n") + ",f1,front\n"
    table = write_table(tmp_path / "cust", rows, header)
    check_refused(
        prepare_custom(table, store, tmp_path / "set"),
        tmp_path,
        tmp_path / "set",
        "rows 1 and 2",
        "camera 'front' of frame 'f1'",
    )


def test_rows_of_one_frame_with_poses_80_m_apart_are_refused(tmp_path: Path, store: Path) -> None:
    header = HEADER.rstrip("\n") + ",frame_id,camera\n"
    rows = GOOD_ROW.rstrip("\n") + ",f1,front\n" + GOOD_ROW.replace("458600", "458680").rstrip("\n") + ",f1,rear\n"
    table = write_table(tmp_path / "cust", rows, header)
    check_refused(
        prepare_custom(table, store, tmp_path / "set"),
        tmp_path,
        tmp_path / "set",
        "rows 1 and 2",
        "80 m",
        "fix the poses",
    )


@pytest.mark.parametrize("side", [1, 4])
def test_a_tiny_image_is_skipped_and_counted(tmp_path: Path, store: Path, side: int) -> None:
    table = write_table(tmp_path / "cust", GOOD_ROW + GOOD_ROW.replace("a.png", "b.png"))
    cv2.imwrite(str(tmp_path / "cust" / "img" / "b.png"), np.full((side, side, 3), 90, np.uint8))
    r = cli(*prepare_custom(table, store, tmp_path / "set"))
    assert r.rc == 0, r.err
    assert "skipped 1 frames: unreadable_image 1" in r.out
    skipped = json.loads((tmp_path / "set" / "skipped.jsonl").read_text().splitlines()[0])
    assert f"{side}×{side} px, smaller than" in skipped["detail"]
    _loads(tmp_path / "set")


def test_only_tiny_images_is_one_line(tmp_path: Path, store: Path) -> None:
    table = write_table(tmp_path / "cust")
    cv2.imwrite(str(tmp_path / "cust" / "img" / "a.png"), np.full((1, 1, 3), 90, np.uint8))
    check_refused(
        prepare_custom(table, store, tmp_path / "set"),
        tmp_path,
        tmp_path / "set",
        "unreadable_image",
        "smaller than",
        "fix those frames",
    )


NON_UTF8 = os.fsdecode(b"caf\xe9-\xff")  # a Latin-1 folder name: not UTF-8 (surrogate-escaped in Python)


def test_a_table_and_images_under_a_non_utf8_path(tmp_path: Path, store: Path) -> None:
    folder = Path(os.fsdecode(os.fsencode(tmp_path)) + "/" + NON_UTF8)
    table = write_table(folder)
    r = cli(*prepare_custom(table, store, tmp_path / NON_UTF8 / ".." / "set"))
    assert r.rc == 0, r.err
    _loads(tmp_path / "set")


PLOT_TARGETS = {
    "set_image": lambda t: t / "cust" / "img" / "a.png",
    "set_manifest": lambda t: t / "set" / "manifest.json",
    "inside_set": lambda t: t / "set" / "plot.png",
    "inside_data_root": lambda t: t / "cust" / "plot.png",
}


@pytest.mark.parametrize("case", sorted(PLOT_TARGETS))
def test_info_plot_never_overwrites_an_input(tmp_path: Path, store: Path, case: str) -> None:
    out = _set_with(tmp_path, store)
    before, store_before = digest(tmp_path), digest(store)
    r = cli("datasets", "info", out, "--plot", PLOT_TARGETS[case](tmp_path))
    assert_one_line_error(r, "--plot", "an input of this command", "choose a --plot path outside it", rc=1)
    assert_untouched(before, tmp_path)
    assert_untouched(store_before, store)


def test_info_plot_inside_the_store_is_refused(tmp_path: Path, store: Path) -> None:
    out = _set_with(tmp_path, store)
    before = digest(store)
    r = cli("datasets", "info", out, "--plot", store / "pic.png")
    assert_one_line_error(r, "--plot", "inside store 'default'", rc=1)
    assert_untouched(before, store)


def test_a_deeply_nested_manifest_is_one_line(tmp_path: Path, store: Path) -> None:
    out = _set_with(tmp_path, store)
    (out / "manifest.json").write_text("[" * 100000 + "]" * 100000)
    assert_one_line_error(cli("datasets", "info", out), "nests deeper than", "prepare the set again", rc=1)


def test_a_manifest_that_is_a_fifo_or_huge_is_refused(tmp_path: Path, store: Path) -> None:
    out = _set_with(tmp_path, store)
    samples = out / "samples.jsonl"
    samples.unlink()
    os.mkfifo(samples)
    r = cli_subprocess("datasets", "info", out, timeout=120)
    assert_one_line_error(r, "samples.jsonl", "not a regular file", "prepare it again", rc=1)


# --- processes: simulate's pool workers end with their parent, however it ends --------------------------


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT", "SIGKILL"])
def test_simulate_workers_end_with_their_parent(tmp_path: Path, osm_store: Path, sig: str) -> None:
    import signal
    import subprocess
    import sys
    import time

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvilar.cli.main",
            "datasets",
            "simulate",
            "--store",
            str(osm_store),
            "--out",
            str(tmp_path / "set"),
            "--drives",
            "2",
            "--frames-per-drive",
            "400",
            "--image-scale",
            "0.05",
            "--workers",
            "2",
            "--quiet",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 90
        workers: list[int] = []
        while time.monotonic() < deadline and len(workers) < 2 and child.poll() is None:
            time.sleep(0.5)
            workers = [
                p
                for p in _children(child.pid)
                if b"multiprocessing" in Path(f"/proc/{p}/cmdline").read_bytes()
                and b"resource_tracker" not in Path(f"/proc/{p}/cmdline").read_bytes()
            ]
        assert len(workers) >= 2, "the pool did not start"
        time.sleep(2.0)  # the workers are rendering
        tracked = [*workers, *_children(child.pid)]
        child.send_signal(getattr(signal, sig))
        child.wait(timeout=60)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(_alive(p) for p in tracked):
            time.sleep(0.2)
        left = [p for p in tracked if _alive(p)]
        assert not left, f"processes left behind after {sig} of their parent: {left}"
        assert not (tmp_path / "set" / "manifest.json").exists()
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


def test_simulate_into_a_non_utf8_path(tmp_path: Path, osm_store: Path) -> None:
    """The images are encoded by OpenCV and written by uvilar: a path with any bytes works."""
    out = tmp_path / NON_UTF8 / "set"
    r = cli(
        "datasets",
        "simulate",
        "--store",
        osm_store,
        "--out",
        out,
        "--drives",
        "1",
        "--frames-per-drive",
        "2",
        "--image-scale",
        "0.05",
        "--workers",
        "1",
        "--quiet",
    )
    assert r.rc == 0, r.err
    from uvilar.datasets.loader import LocalizationDataset

    item = LocalizationDataset(out, image_size=(16, 32), map_resolution_m=1.0)[0]
    assert item["images"].shape[1:] == (3, 16, 32)


def test_a_lock_file_that_is_a_fifo_does_not_block(tmp_path: Path, store: Path) -> None:
    table = write_table(tmp_path / "cust")
    os.mkfifo(tmp_path / ".set.lock")
    r = cli_subprocess(*prepare_custom(table, store, tmp_path / "set"), timeout=120)
    assert r.rc in (0, 1) and "Traceback" not in r.err, r.err  # taken over as stale, or refused: never a hang


@pytest.mark.parametrize("column", ["fx", "frame_id", "camera", "image_path"])
def test_a_huge_value_in_a_table_is_quoted_briefly(tmp_path: Path, store: Path, column: str) -> None:
    header = HEADER.rstrip("\n") + ("" if column in HEADER else f",{column}") + "\n"
    cols = header.strip().split(",")
    vals = GOOD_ROW.strip().split(",") + ([] if column in HEADER else ["f"])
    vals[cols.index(column)] = "9" * 50_000 + "x"
    table = write_table(tmp_path / "cust", ",".join(vals) + "\n", header)
    r = cli(*prepare_custom(table, store, tmp_path / "set"))
    assert r.rc == 1 and "Traceback" not in r.err
    assert len(r.err) < 1000, r.err[:300]
