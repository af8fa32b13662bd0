"""The bad-input matrix, maps side: `uvilar maps build | info | render`.

Each bad case asserts: the exit status, one error line that names the fix, no output that looks
complete (no store whose metadata says complete, no picture) and every input untouched (checksums
before and after). Inputs are small and real: the Siegessäule extract (Berlin), the Monaco PBF cut
at a block boundary, OSM XML written here and a generated nuScenes map expansion.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from .conftest import (
    REPO,
    SHARED,
    Result,
    assert_one_line_error,
    assert_untouched,
    cli,
    cli_closed_stdout,
    cli_subprocess,
    digest,
)

BERLIN = (SHARED / "osm" / "berlin-siegessaeule.osm.gz").resolve()
MONACO = (SHARED / "osm" / "monaco-2016.osm.pbf").resolve()
CENTRE_LONLAT = "13.3502,52.5144"  # the Siegessäule
W1 = ("--workers", "1", "--quiet")


def looks_complete(path: Path) -> bool:
    """True if ``path`` holds a tile store whose metadata says it is complete."""
    try:
        meta = json.loads((path / "zarr.json").read_text())["attributes"]["uvilar"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return bool(meta.get("complete"))


def refused(r: Result, *words: str, rc: int = 1) -> None:
    assert_one_line_error(r, *words, rc=rc)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The Berlin store, built once through the CLI (4 blocks at 0.25 m/px)."""
    out = tmp_path_factory.mktemp("built") / "berlin.zarr"
    r = cli("maps", "build", BERLIN, "--out", out, *W1)
    assert r.rc == 0, r.err
    return out


@pytest.fixture
def copy(store: Path, tmp_path: Path) -> Path:
    """A private copy of the store, to damage."""
    return Path(shutil.copytree(store, tmp_path / "copy.zarr"))


def _shards(store: Path, array: str = "coverage") -> list[Path]:
    return sorted(p for p in (store / array / "c").glob("*/*/*") if p.is_file())


def _written(store: Path) -> list[tuple[int, int]]:
    meta = json.loads((store / "zarr.json").read_text())["attributes"]["uvilar"]
    return [tuple(rc) for rc in meta["stats"]["shards"]]


def _centre_of_block(store: Path, row: int, col: int, chunk: tuple[int, int] | None = None) -> str:
    """X,Y (store CRS) of the centre of build block (row, col), or of its 512-px chunk square."""
    g = json.loads((store / "zarr.json").read_text())["attributes"]["uvilar"]["grid"]
    res = g["resolution_m"]
    if chunk is None:
        u, v = (col + 0.5) * 2048, (row + 0.5) * 2048
    else:
        u, v = col * 2048 + (chunk[1] + 0.5) * 512, row * 2048 + (chunk[0] + 0.5) * 512
    return f"{g['origin_x_m'] + u * res},{g['origin_y_m'] - v * res}"


# --- 1. --force replaces only a store uvilar wrote ------------------------------------------


def test_force_out_a_folder_holding_a_users_file(tmp_path: Path) -> None:
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("three years of work")
    before, src = digest(mine), digest(BERLIN)
    r = cli("maps", "build", BERLIN, "--out", mine, "--force", *W1)
    refused(r, "not a uvilar tile store", "thesis.tex", "choose another --out")
    assert_untouched(before, mine)
    assert_untouched(src, BERLIN)
    assert not (tmp_path / "mine.partial").exists()


def test_force_out_the_extract_itself(tmp_path: Path) -> None:
    inputs = tmp_path / "in"
    inputs.mkdir()
    extract = Path(shutil.copy(BERLIN, inputs / "berlin.osm.gz"))
    before = digest(inputs)
    r = cli("maps", "build", extract, "--out", extract, "--force", *W1)
    refused(r, "is an input", "choose another --out")
    assert_untouched(before, inputs)


def test_force_out_the_folder_holding_the_extract(tmp_path: Path) -> None:
    inputs = tmp_path / "in"
    inputs.mkdir()
    extract = Path(shutil.copy(BERLIN, inputs / "berlin.osm.gz"))
    before = digest(inputs)
    r = cli("maps", "build", extract, "--out", inputs, "--force", *W1)
    refused(r, "holds berlin.osm.gz", "input", "choose another --out")
    assert_untouched(before, inputs)


def test_force_out_a_store_that_also_holds_a_users_file(copy: Path) -> None:
    (copy / "notes.txt").write_text("mine")
    before = digest(copy)
    r = cli("maps", "build", BERLIN, "--out", copy, "--force", *W1)
    refused(r, "notes.txt", "move those out of it or choose another --out")
    assert_untouched(before, copy)


def test_force_out_a_regular_file(tmp_path: Path) -> None:
    target = tmp_path / "notes.txt"
    target.write_text("mine")
    before = digest(tmp_path)
    r = cli("maps", "build", BERLIN, "--out", target, "--force", *W1)
    refused(r, "is a file, not a tile store", "choose another --out")
    assert_untouched(before, tmp_path)


def test_out_whose_build_folder_is_a_users_folder(tmp_path: Path) -> None:
    partial = tmp_path / "s.zarr.partial"
    partial.mkdir()
    (partial / "data.csv").write_text("a,b\n")
    before = digest(tmp_path)
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", *W1)
    refused(r, "data.csv", "which no build wrote", "move it away")
    assert_untouched(before, tmp_path)


# --- 2. a lock on builds --------------------------------------------------------------------


def _lock_of(pid: int, started_unix: float) -> str:
    return json.dumps(
        {
            "pid": pid,
            "host": socket.gethostname(),
            "started": "now",
            "started_unix": started_unix,
            "command": "uvilar maps build",
        }
    )


def test_build_while_another_holds_the_lock(tmp_path: Path) -> None:
    owner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        partial = tmp_path / "s.zarr.partial"
        partial.mkdir()
        (partial / "lock.json").write_text(_lock_of(owner.pid, time.time()))
        before = digest(tmp_path)
        t0 = time.perf_counter()
        r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", *W1)
        refused(r, "another build", f"pid {owner.pid}", "wait for it to finish")
        assert time.perf_counter() - t0 < 10
        assert_untouched(before, tmp_path)
    finally:
        owner.kill()
        owner.wait()


def test_second_concurrent_build_fails_at_once_and_the_first_is_right(store: Path, tmp_path: Path) -> None:
    """Two real processes: the first is paused (SIGSTOP) while it holds the lock; the second
    fails at once; the first, resumed, writes exactly the store a clean build writes."""
    out = tmp_path / "s.zarr"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    first = subprocess.Popen(
        [sys.executable, "-m", "uvilar.cli.main", "maps", "build", str(BERLIN), "--out", str(out), *W1],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lock_file = out.with_name("s.zarr.partial") / "lock.json"
    try:
        deadline = time.monotonic() + 60
        while not lock_file.exists() and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        first.send_signal(signal.SIGSTOP)
        if not lock_file.exists():
            pytest.fail(f"the first build never took the lock (rc {first.poll()}): {first.stderr}")
        t0 = time.perf_counter()
        second = cli("maps", "build", BERLIN, "--out", out, *W1)
        refused(second, "another build", f"pid {first.pid}", "wait for it to finish")
        assert time.perf_counter() - t0 < 10
        assert not looks_complete(out)
    finally:
        first.send_signal(signal.SIGCONT)
    _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    assert not lock_file.parent.exists() and not (out / "lock.json").exists()
    clean, built = digest(store), digest(out)
    for d in (clean, built):
        d.pop("zarr.json")  # build time and paths differ
    assert built == clean
    a = json.loads((out / "zarr.json").read_text())["attributes"]["uvilar"]
    b = json.loads((store / "zarr.json").read_text())["attributes"]["uvilar"]
    assert a["stats"] == b["stats"]


# --- 3. verified reads ----------------------------------------------------------------------


def _swap_index_entries(shard: Path, num_classes: int) -> tuple[int, int]:
    """Swap the index entries of two classes in the chunk square (i, j) of a shard holding the
    most classes (its crc32c left as it was); returns (i, j)."""
    data = bytearray(shard.read_bytes())
    nbytes = num_classes * 4 * 4 * 16
    index = np.frombuffer(bytes(data[-(nbytes + 4) : -4]), "<u8").reshape(num_classes, 4, 4, 2).copy()
    used = index[..., 0] != np.iinfo(np.uint64).max
    i, j = np.unravel_index(np.argmax(used.sum(axis=0)), (4, 4))
    k1, k2 = np.flatnonzero(used[:, i, j])[:2]
    index[[k1, k2], i, j] = index[[k2, k1], i, j]
    data[-(nbytes + 4) : -4] = index.tobytes()
    shard.write_bytes(bytes(data))
    return int(i), int(j)


def _num_classes(store: Path) -> int:
    return len(json.loads((store / "zarr.json").read_text())["attributes"]["uvilar"]["classes"])


def _render(store: Path, png: Path, *extra: str) -> Result:
    return cli("maps", "render", store, "--out", png, *extra)


def test_render_over_swapped_shard_index_entries(copy: Path, tmp_path: Path) -> None:
    row, col = _written(copy)[0]
    shard = copy / "coverage" / "c" / "0" / str(row) / str(col)
    chunk = _swap_index_entries(shard, _num_classes(copy))
    before, png = digest(copy), tmp_path / "m.png"
    r = _render(copy, png, "--center", _centre_of_block(copy, row, col, chunk), "--size", "100")
    refused(r, str(shard), "checksum", "uvilar maps build --force")
    assert not png.exists()
    assert_untouched(before, copy)


@pytest.mark.parametrize("array", ["coverage", "coverage_2x", "overview"])
def test_render_over_a_deleted_shard(copy: Path, tmp_path: Path, array: str) -> None:
    row, col = _written(copy)[0]
    (copy / array / "c" / "0" / str(row) / str(col)).unlink()
    before, png = digest(copy), tmp_path / "m.png"
    view = {
        "coverage": ("--center", _centre_of_block(copy, row, col), "--size", "300"),
        "coverage_2x": (),
        "overview": ("--max-px", "64"),
    }[array]
    r = _render(copy, png, *view)
    refused(r, "is missing", "uvilar maps build --force")
    assert not png.exists()
    assert_untouched(before, copy)


def test_info_on_a_store_with_a_deleted_shard(copy: Path) -> None:
    row, col = _written(copy)[-1]
    (copy / "coverage" / "c" / "0" / str(row) / str(col)).unlink()
    before = digest(copy)
    r = cli("maps", "info", copy)
    refused(r, "missing 1 shard file", "uvilar maps build --force")
    assert r.out == ""
    assert_untouched(before, copy)


@pytest.mark.parametrize("array", ["coverage_2x", "overview"])
def test_render_over_corrupt_bytes(copy: Path, tmp_path: Path, array: str) -> None:
    row, col = _written(copy)[0]
    path = copy / array / "c" / "0" / str(row) / str(col)
    data = bytearray(path.read_bytes())
    for pos in range(20, len(data) // 2, 101):
        data[pos] ^= 0x20
    path.write_bytes(bytes(data))
    before, png = digest(copy), tmp_path / "m.png"
    r = _render(copy, png, *(("--max-px", "64") if array == "overview" else ()))
    refused(r, "uvilar maps build --force")
    assert not png.exists()
    assert_untouched(before, copy)


@pytest.mark.parametrize(
    "text",
    [
        b"\x89PNG\r\n\x1a\n\x00\xff",
        b'{"zarr_format": 3, "attributes": []}',
        b'{"attributes": {"uvilar": {"format_version": 2, "complete": true}}}',
    ],
)
def test_info_on_damaged_store_metadata(copy: Path, text: bytes) -> None:
    (copy / "zarr.json").write_bytes(text)
    before = digest(copy)
    r = cli("maps", "info", copy)
    refused(r, "rebuild it with `uvilar maps build --force`")
    assert_untouched(before, copy)


def test_pbf_cut_at_a_block_boundary(tmp_path: Path, pbf_block_starts: Callable[[bytes], list[int]]) -> None:
    """Monaco cut after its first data block (nodes only): it reads cleanly, and is refused."""
    inputs = tmp_path / "in"
    inputs.mkdir()
    data = MONACO.read_bytes()
    cut = inputs / "monaco-cut.osm.pbf"
    cut.write_bytes(data[: pbf_block_starts(data)[2]])
    before, out = digest(inputs), tmp_path / "m.zarr"
    r = cli("maps", "build", cut, "--out", out, "--bbox", "7.42,43.73,7.425,43.735", *W1)
    refused(r, "no ways or relations", "cut short", "download the extract again")
    assert not looks_complete(out) and not out.exists()
    assert_untouched(before, inputs)


# --- 4. resource bounds ---------------------------------------------------------------------


@pytest.mark.parametrize("resolution", ["0.001", "1e-6"])
def test_resolution_far_too_fine_is_refused_before_work(tmp_path: Path, resolution: str) -> None:
    out = tmp_path / "s.zarr"
    t0 = time.perf_counter()
    r = cli("maps", "build", BERLIN, "--out", out, "--resolution", resolution, *W1)
    refused(r, "gigapixels", "coarser --resolution", "--max-pixels")
    assert time.perf_counter() - t0 < 10
    assert list(tmp_path.iterdir()) == []  # not a spill file written


def test_max_pixels_below_the_map_is_refused(tmp_path: Path) -> None:
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", "--max-pixels", "1e6", *W1)
    refused(r, "--max-pixels 1,000,000", "raise --max-pixels")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("max_px", ["12288", "100000", "0", "-5"])
def test_render_max_px_out_of_bounds(store: Path, tmp_path: Path, max_px: str) -> None:
    before, png = digest(store), tmp_path / "m.png"
    t0 = time.perf_counter()
    r = _render(store, png, "--max-px", max_px)
    refused(r, f"--max-px {max_px}", "--max-px ≤ 8192")
    assert time.perf_counter() - t0 < 10
    assert not png.exists()
    assert_untouched(before, store)


def _taxonomy(folder: Path, rule: dict[str, object], color: object = "#404040") -> Path:
    path = folder / "tax.json"
    path.write_text(
        json.dumps(
            {
                "name": "t",
                "classes": [
                    {
                        "name": "road",
                        "kind": "line",
                        "color": color,
                        "rules": [{"geometry": "line", "tags": {"highway": "*"}, **rule}],
                    }
                ],
            }
        )
    )
    return path


@pytest.mark.parametrize(
    ("rule", "words"),
    [
        ({"width_m": -3.0}, ("'width_m' is -3.0 m", "> 0")),
        ({"width_m": 0.0}, ("need 'width_m' > 0",)),
        ({"width_m": 1e6}, ("'width_m' is 1000000.0 m", "at most 200")),
        ({"width_m": float("nan")}, ("'width_m' is nan m",)),
        ({"width_m": "wide"}, ("'width_m' is 'wide', not a number",)),
        ({"width_m": 5.0, "outline_m": -1.0}, ("'outline_m' is -1.0 m", "≥ 0")),
        ({"width": {"lanes_tag": "lanes", "lane_width_m": 0}}, ("'lane_width_m' is 0 m", "> 0")),
        ({"width": {"defaults_m": {"primary": 1e9}}}, ("'defaults_m' 'primary'", "at most 200")),
    ],
)
def test_taxonomy_with_a_bad_width(tmp_path: Path, rule: dict[str, object], words: tuple[str, ...]) -> None:
    tax = _taxonomy(tmp_path, rule)
    before = digest(tmp_path)
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", "--taxonomy", tax, *W1)
    refused(r, "invalid taxonomy", *words)
    assert_untouched(before, tmp_path)


@pytest.mark.parametrize("color", ["red", "#12345", "#gggggg", 42])
def test_taxonomy_with_a_bad_colour_is_refused_at_build(tmp_path: Path, color: object) -> None:
    tax = _taxonomy(tmp_path, {"width_m": 5.0}, color)
    before = digest(tmp_path)
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", "--taxonomy", tax, *W1)
    refused(r, f"colour {color!r}", "#RRGGBB")
    assert_untouched(before, tmp_path)


def test_render_of_a_store_with_a_bad_colour(copy: Path, tmp_path: Path) -> None:
    doc = json.loads((copy / "zarr.json").read_text())
    doc["attributes"]["uvilar"]["classes"][0]["color"] = "reddish"
    (copy / "zarr.json").write_text(json.dumps(doc))
    before, png = digest(copy), tmp_path / "m.png"
    r = _render(copy, png)
    refused(r, "colour 'reddish'", "uvilar maps build --force")
    assert not png.exists()
    assert_untouched(before, copy)


# --- 5. one line, never a traceback ---------------------------------------------------------


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--size", "nan"),
        ("--size", "inf"),
        ("--size", "-50"),
        ("--size", "0"),
        ("--center-lonlat", "nan,52.5"),
        ("--center-lonlat", "inf,0"),
        ("--center-lonlat", "200,95"),
        ("--center", "nan,0"),
        ("--center", "1e400,0"),
    ],
)
def test_render_with_a_non_finite_value(store: Path, tmp_path: Path, flag: str, value: str) -> None:
    before, png = digest(store), tmp_path / "m.png"
    extra = ("--center-lonlat", CENTRE_LONLAT) if flag == "--size" else ()
    r = _render(store, png, *extra, f"{flag}={value}")
    refused(r, flag, rc=2)
    assert not png.exists()
    assert_untouched(before, store)


@pytest.mark.parametrize("value", ["nan", "inf", "-0.25", "0"])
def test_build_with_a_bad_resolution(tmp_path: Path, value: str) -> None:
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", f"--resolution={value}", *W1)
    refused(r, "--resolution", "finite number of metres per pixel > 0", rc=2)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("depth", [("s.zarr",), ("a", "b", "s.zarr")])
def test_build_out_under_a_regular_file(tmp_path: Path, depth: tuple[str, ...]) -> None:
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    before = digest(tmp_path)
    r = cli("maps", "build", BERLIN, "--out", blocker.joinpath(*depth), *W1)
    refused(r, "which is a file, not a folder", "choose another --out")
    assert_untouched(before, tmp_path)


def test_render_out_under_a_regular_file(store: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    before = digest(tmp_path)
    r = _render(store, blocker / "m.png")
    refused(r, "which is a file, not a folder", "choose another --out")
    assert_untouched(before, tmp_path)


def test_osm_xml_with_a_coordinate_that_is_not_a_number(tmp_path: Path) -> None:
    inputs = tmp_path / "in"
    inputs.mkdir()
    xml = inputs / "bad.osm"
    xml.write_text(
        "<?xml version='1.0' encoding='UTF-8'?>\n<osm version=\"0.6\">\n"
        '<node id="1" version="1" lat="abc" lon="13.35"/>\n'
        '<node id="2" version="1" lat="52.51" lon="13.36"/>\n'
        '<way id="3" version="1"><nd ref="1"/><nd ref="2"/><tag k="highway" v="primary"/></way>\n'
        "</osm>\n"
    )
    before, out = digest(inputs), tmp_path / "s.zarr"
    r = cli("maps", "build", xml, "--out", out, *W1)
    refused(r, "cannot read OSM file", "'abc'", "download it again")
    assert not out.exists()
    assert_untouched(before, inputs)


def test_info_json_into_a_closed_pipe(store: Path) -> None:
    before = digest(store)
    r = cli_closed_stdout("maps", "info", store, "--json")
    assert "Traceback" not in r.err and r.err.strip() == "", r.err
    assert r.rc in (0, 141), r.rc
    shell = subprocess.run(
        f"{sys.executable} -m uvilar.cli.main maps info {store} --json | head -c 10",
        shell=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert shell.stdout == '{\n  "path"'[:10] and "Traceback" not in shell.stderr, shell.stderr
    assert_untouched(before, store)


def _children(pid: int) -> list[int]:
    """Child processes of ``pid`` (of any of its threads)."""
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += [int(p) for p in (task / "children").read_text().split()]
        except OSError:
            continue
    return found


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="finds the workers through /proc")
def test_killed_build_worker_is_one_line_and_the_rerun_resumes(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.zarr"
    args = ["maps", "build", str(BERLIN), "--out", str(out), "--workers", "2", "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    build = subprocess.Popen(
        [sys.executable, "-m", "uvilar.cli.main", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline, victim = time.monotonic() + 60, None
    while victim is None and build.poll() is None and time.monotonic() < deadline:
        for child in _children(build.pid):
            try:
                cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
            except OSError:
                continue
            if b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
                victim = child
                break
        time.sleep(0.01)
    assert victim is not None, f"no worker seen (rc {build.poll()})"
    os.kill(victim, signal.SIGKILL)
    _, err = build.communicate(timeout=120)
    r = Result(build.returncode, "", err)
    if r.rc == 0:
        pytest.skip("the build finished before its worker was killed")
    refused(r, "worker process died", "rerun the same command to resume")
    assert not looks_complete(out)
    again = cli_subprocess(*args)
    assert again.rc == 0, again.err
    clean, built = digest(store), digest(out)
    clean.pop("zarr.json")
    built.pop("zarr.json")
    assert built == clean


# --- 6. messages that name the fix ----------------------------------------------------------


def test_western_hemisphere_bbox_is_read_as_a_value(tmp_path: Path) -> None:
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", "--bbox", "-3.71,40.4,-3.69,40.42", *W1)
    refused(r, "--bbox (-3.71, 40.4, -3.69, 40.42) does not overlap the extract")
    assert list(tmp_path.iterdir()) == []


def test_bbox_without_a_value_names_the_equals_form(tmp_path: Path) -> None:
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", "--bbox", "-w,40.4", *W1)
    refused(r, "--bbox", "expected one argument", "--bbox=-3.71", rc=2)


@pytest.mark.parametrize(
    ("crs", "words"),
    [
        ("EPSG:4978", ("geocentric", "projected metric crs")),
        ("EPSG:4326", ("geographic (in degrees)", "projected")),
    ],
)
def test_crs_that_is_not_a_map_projection(tmp_path: Path, crs: str, words: tuple[str, ...]) -> None:
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", "--crs", crs, *W1)
    refused(r, crs, *words)
    assert list(tmp_path.iterdir()) == []


# --- the same rules for nuScenes HD-map builds ----------------------------------------------


@pytest.fixture(scope="module")
def hd_root(tmp_path_factory: pytest.TempPathFactory, load_generator: Callable[[str], ModuleType]) -> Path:
    """A dataroot with a small generated singapore-onenorth map expansion (real schema)."""
    pytest.importorskip("nuscenes")
    root = tmp_path_factory.mktemp("nuscenes")
    load_generator("nuscenes_map").generate(root, "singapore-onenorth", size_m=150.0, seed=0)
    return root


def test_nuscenes_force_out_the_dataroot(hd_root: Path) -> None:
    before = digest(hd_root)
    r = cli("maps", "build", "--nuscenes", hd_root, "--map", "singapore-onenorth", "--out", hd_root, "--force", *W1)
    refused(r, "holds singapore-onenorth.json, which is an input", "choose another --out")
    assert_untouched(before, hd_root)


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"color": "blue"}, ("colour 'blue'", "#RRGGBB")),
        ({"rules": {"extract": "lines", "layers": ["lane_divider"], "width_m": -0.2}}, ("'width_m' is -0.2 m",)),
        ({"rules": {"extract": "lines", "layers": ["lane_divider"], "width_m": 1e6}}, ("at most 200",)),
    ],
)
def test_nuscenes_taxonomy_with_a_bad_value(
    hd_root: Path, tmp_path: Path, change: dict[str, object], words: tuple[str, ...]
) -> None:
    tax = tmp_path / "hd.json"
    tax.write_text(
        json.dumps(
            {
                "name": "hd",
                "classes": [
                    {
                        "name": "divider",
                        "kind": "line",
                        "color": "#202020",
                        "rules": {"extract": "lines", "layers": ["lane_divider"], "width_m": 0.2},
                        **change,
                    }
                ],
            }
        )
    )
    before = digest(hd_root)
    r = cli(
        "maps",
        "build",
        "--nuscenes",
        hd_root,
        "--map",
        "singapore-onenorth",
        "--out",
        tmp_path / "s.zarr",
        "--taxonomy",
        tax,
        *W1,
    )
    refused(r, "invalid HD-map taxonomy", *words)
    assert_untouched(before, hd_root)
    assert not (tmp_path / "s.zarr").exists()


# --- 7. hostile files and faults (issue 28): bounds, non-regular files, URLs, outputs, orphans ----


@pytest.mark.parametrize("resolution", ["1e9", "500", "60"])
def test_resolution_far_too_coarse_for_the_extract_is_refused_before_work(tmp_path: Path, resolution: str) -> None:
    out = tmp_path / "s.zarr"
    r = cli("maps", "build", BERLIN, "--out", out, "--resolution", resolution, *W1)
    refused(r, f"--resolution {float(resolution):g} m/px is too coarse", "give at most", "px across")
    assert list(tmp_path.iterdir()) == []  # no store, no build folder, no lock


def _classes_taxonomy(folder: Path, n: int, name_chars: int = 8) -> Path:
    rule = {"geometry": "area", "tags": {"building": "*"}}
    # a million minimal classes (no rules) stay under the size bound of a JSON file: the class bound speaks
    classes = [{"name": f"c{i}".ljust(name_chars, "x"), **({"rules": [rule]} if n < 1000 else {})} for i in range(n)]
    path = folder / "tax.json"
    path.write_text(json.dumps({"name": "big", "classes": classes}))
    return path


@pytest.mark.parametrize(
    ("n", "name_chars", "words"),
    [
        (1_000_000, 8, ("1,000,000 classes", "more than the 256")),
        (3, 5000, ("name of 5,000 characters", "at most 64")),
    ],
)
def test_taxonomy_with_too_many_classes_or_too_long_names(
    tmp_path: Path, n: int, name_chars: int, words: tuple[str, ...]
) -> None:
    tax = _classes_taxonomy(tmp_path, n, name_chars)
    before = digest(tax)
    t0 = time.perf_counter()
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", "--taxonomy", tax, *W1)
    refused(r, "invalid taxonomy", *words)
    assert time.perf_counter() - t0 < 60  # the duplicate check is linear: no O(N²) hang
    assert not (tmp_path / "s.zarr").exists() and not (tmp_path / "s.zarr.partial").exists()
    assert_untouched(before, tax)


@pytest.mark.parametrize("kind", ["fifo", "devzero", "folder"])
def test_taxonomy_that_is_not_a_regular_file_is_refused_at_once(tmp_path: Path, kind: str) -> None:
    if kind == "fifo":
        tax = tmp_path / "tax.json"
        os.mkfifo(tax)
    elif kind == "devzero":
        tax = Path("/dev/zero")
    else:
        tax = tmp_path / "taxdir"
        tax.mkdir()
    out = tmp_path / "s.zarr"
    r = cli_subprocess("maps", "build", BERLIN, "--out", out, "--taxonomy", tax, *W1, timeout=60)
    refused(r, "taxonomy file", "regular file" if kind != "folder" else "folder")
    assert not out.exists() and not (tmp_path / "s.zarr.partial").exists()  # no lock left behind


@pytest.mark.parametrize("array", ["coverage", "coverage_2x", "overview"])
def test_render_over_a_shard_that_is_a_fifo(copy: Path, tmp_path: Path, array: str) -> None:
    row, col = _written(copy)[0]
    shard = copy / array / "c" / "0" / str(row) / str(col)
    shard.unlink()
    os.mkfifo(shard)
    png = tmp_path / "p.png"
    view = {
        "coverage": ("--center", _centre_of_block(copy, row, col), "--size", "300"),
        "coverage_2x": (),
        "overview": ("--max-px", "64"),
    }[array]
    r = cli_subprocess("maps", "render", copy, "--out", png, *view, timeout=60)
    refused(r, "is corrupt", "not a regular file", "--force")
    assert not png.exists()


def test_info_on_a_store_whose_metadata_is_a_fifo(copy: Path) -> None:
    meta = copy / "coverage" / "zarr.json"
    meta.unlink()
    os.mkfifo(meta)
    r = cli_subprocess("maps", "render", copy, "--out", copy.parent / "p.png", timeout=60)
    assert r.rc != 0 or "Traceback" not in r.err  # it ends (no hang): an error or zarr's own reader


@pytest.mark.parametrize("scheme", ["http", "s3", "file"])
def test_a_store_given_by_url_is_refused_and_not_contacted(
    store: Path, scheme: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("fsspec")
    monkeypatch.delenv("UVILAR_ALLOW_REMOTE_STORES", raising=False)
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    srv.setblocking(False)
    try:
        port = srv.getsockname()[1]
        url = {
            "http": f"http://127.0.0.1:{port}/store.zarr",
            "s3": "s3://bucket/store.zarr",
            "file": f"file://{store}",
        }[scheme]
        for command in (("maps", "info", url), ("maps", "render", url, "--out", store.parent / "p.png")):
            refused(cli(*command), "is a URL", "UVILAR_ALLOW_REMOTE_STORES=1")
        try:
            conn, _ = srv.accept()
            conn.close()
            connected = True
        except BlockingIOError:
            connected = False
        assert not connected, "a request was sent to the store's URL"
    finally:
        srv.close()
    assert not (store.parent / "p.png").exists()


@pytest.mark.parametrize("where", ["inside", "the store", "the extract"])
def test_render_out_onto_an_input_is_refused(copy: Path, tmp_path: Path, where: str) -> None:
    extract = tmp_path / "berlin.osm.png"
    extract.write_bytes(b"not a picture")
    out = {"inside": copy / "pic.png", "the store": copy / "coverage" / "c" / "x.png", "the extract": extract}[where]
    before = digest(copy)
    r = cli("maps", "render", copy, "--out", out)
    if where == "the extract":
        assert r.rc == 0  # a file outside the store is the user's to overwrite, as any --out
        return
    refused(r, "is inside the input", "outside the store")
    assert_untouched(before, copy)
    assert cli("maps", "build", BERLIN, "--out", copy, "--force", *W1).rc == 0  # still a store uvilar wrote


def _workers_of(pid: int) -> list[int]:
    found = []
    for child in _children(pid):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        except OSError:
            continue
        if b"spawn_main" in cmdline or b"resource_tracker" in cmdline:
            found.append(child)
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="finds the workers through /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT])
def test_build_workers_die_with_their_parent(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "s.zarr"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    build = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvilar.cli.main",
            "maps",
            "build",
            str(MONACO),
            "--out",
            str(out),
            "--workers",
            "2",
            "--quiet",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline, workers = time.monotonic() + 90, []
    while build.poll() is None and time.monotonic() < deadline:
        workers = _workers_of(build.pid)
        if sum(1 for w in workers if b"resource_tracker" not in Path(f"/proc/{w}/cmdline").read_bytes()) >= 2:
            break
        time.sleep(0.05)
    if build.poll() is not None:
        pytest.skip("the build finished before its workers were seen")
    assert workers, "no worker seen"
    build.send_signal(sig)
    build.wait(timeout=60)
    deadline = time.monotonic() + 15
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [w for w in workers if _alive(w)], "a worker or the resource tracker outlived the build"
    assert not looks_complete(out)


def test_taxonomy_file_larger_than_a_json_input_may_be(tmp_path: Path) -> None:
    tax = tmp_path / "tax.json"
    with open(tax, "wb") as f:
        f.truncate(65 << 20)  # sparse: 65 MiB of zeros
    r = cli("maps", "build", BERLIN, "--out", tmp_path / "s.zarr", "--taxonomy", tax, *W1)
    refused(r, "taxonomy file", "more than the 64 MiB")
    assert not (tmp_path / "s.zarr.partial").exists()
