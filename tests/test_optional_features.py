"""Optional features without their extra: a one-line error naming ``pip install 'uvilar[EXTRA]'``,
and the core (import, ``--help``, OSM builds, the demo's statistics) working without any extra.

A module is made absent with ``sys.modules[name] = None``, which makes ``import name`` raise
``ImportError`` as if it were not installed.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from uvilar.cli.main import main

from uvilar.errors import MissingDependencyError, UvilarError, require

REPO = Path(__file__).resolve().parents[1]
OPTIONAL = ("nuscenes", "dask", "distributed", "fsspec", "s3fs", "tensorboard", "scipy", "onnx", "onnxruntime")
ROAD = """
n1 v1 x7.4200 y43.7300
n2 v1 x7.4230 y43.7300
w1 v1 Thighway=residential Nn1,n2
"""


def _absent(monkeypatch: pytest.MonkeyPatch, *names: str) -> None:
    """Make ``names`` (and every submodule already imported) fail to import."""
    for key in list(sys.modules):
        if key.split(".", 1)[0] in names:
            monkeypatch.setitem(sys.modules, key, None)
    for name in names:
        monkeypatch.setitem(sys.modules, name, None)


def test_require_names_the_extra_and_the_cause(monkeypatch: pytest.MonkeyPatch) -> None:
    _absent(monkeypatch, "distributed")
    with pytest.raises(MissingDependencyError) as e:
        require("distributed", "dask", "--scheduler")
    assert str(e.value) == (
        "--scheduler needs distributed, which is not installed; install it with: pip install 'uvilar[dask]'"
    )
    assert isinstance(e.value, UvilarError)  # the CLI prints it on one line, exit status 1
    assert require("json", "none", "x").dumps([]) == "[]"


def test_require_reports_an_installed_module_that_does_not_import(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "brokenmod.py").write_text("import not_a_module_anywhere\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(
        MissingDependencyError,
        match=r"does not import \(No module named "
        r"'not_a_module_anywhere'\); install it with: pip install 'uvilar\[x\]'",
    ):
        require("brokenmod", "x", "a feature")


def test_nuscenes_map_build_without_the_devkit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from uvilar.maps.nuscenes import build_nuscenes
    from uvilar.maps.nuscenes.devkit import load_map

    _absent(monkeypatch, "nuscenes")
    fix = "pip install 'uvilar[nuscenes]'"
    with pytest.raises(UvilarError, match="needs nuscenes-devkit, which is not installed") as e:
        build_nuscenes(tmp_path, "boston-seaport", tmp_path / "out.zarr", quiet=True)
    assert fix in str(e.value)  # said before the (missing) expansion file
    (tmp_path / "maps" / "expansion").mkdir(parents=True)
    (tmp_path / "maps" / "expansion" / "boston-seaport.json").write_text("{}")
    with pytest.raises(UvilarError, match=r"nuScenes HD maps .* needs nuscenes-devkit"):
        load_map(tmp_path, "boston-seaport")
    assert (
        main(
            [
                "maps",
                "build",
                "--nuscenes",
                str(tmp_path),
                "--map",
                "boston-seaport",
                "--out",
                str(tmp_path / "s.zarr"),
                "-q",
            ]
        )
        == 1
    )
    assert fix in capsys.readouterr().err


def test_nuscenes_dataset_without_the_devkit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from uvilar.datasets.nuscenes import load_nuscenes, scene_splits

    _absent(monkeypatch, "nuscenes")
    (tmp_path / "v1.0-mini").mkdir()
    for call in (lambda: load_nuscenes(tmp_path, "v1.0-mini"), lambda: scene_splits("v1.0-mini")):
        with pytest.raises(UvilarError, match=r"nuScenes datasets .* needs nuscenes-devkit.*uvilar\[nuscenes\]"):
            call()
    assert (
        main(
            [
                "datasets",
                "prepare",
                "nuscenes",
                "--dataroot",
                str(tmp_path),
                "--out",
                str(tmp_path / "set"),
                "--store",
                str(tmp_path / "none.zarr"),
                "--quiet",
            ]
        )
        == 1
    )
    assert "pip install 'uvilar[nuscenes]'" in capsys.readouterr().err


def test_dask_scheduler_without_distributed(
    opl_file: Callable[[str], Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from uvilar.maps.build import build_store
    from uvilar.maps.osm import OsmSource

    _absent(monkeypatch, "dask", "distributed")
    with pytest.raises(UvilarError, match=r"--scheduler .* needs distributed.*pip install 'uvilar\[dask\]'"):
        build_store(OsmSource(opl_file(ROAD)), tmp_path / "s.zarr", scheduler="tcp://127.0.0.1:1", quiet=True)
    assert not (tmp_path / "s.zarr.partial").exists()  # refused before any work


def test_url_stores_without_fsspec_or_s3fs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from uvilar.maps.store import open_store

    _absent(monkeypatch, "s3fs")
    with pytest.raises(UvilarError, match=r"s3:// tile stores needs s3fs.*pip install 'uvilar\[remote\]'"):
        open_store("s3://bucket/city.zarr")
    with pytest.raises(UvilarError, match="fsspec knows no protocol 'nope'"):
        open_store("nope://bucket/city.zarr")
    _absent(monkeypatch, "fsspec")
    with pytest.raises(UvilarError, match=r"by URL needs fsspec.*pip install 'uvilar\[remote\]'"):
        open_store(f"file://{tmp_path}/city.zarr")


CORE_ONLY = f"""
import sys
for name in {OPTIONAL!r}:
    sys.modules[name] = None
import matplotlib
import uvilar, uvilar.maps.nuscenes, uvilar.datasets.nuscenes, uvilar.maps.build, uvilar.report
from uvilar.cli.main import main
try:
    main(["--help"])
except SystemExit as e:
    assert e.code == 0, e.code
from pathlib import Path
opl = Path(sys.argv[1]) / "road.opl"
opl.write_text({ROAD.strip()!r} + "\\n")
out = Path(sys.argv[1]) / "road.zarr"
assert main(["maps", "build", str(opl), "--out", str(out), "--workers", "1", "-q"]) == 0
assert main(["maps", "render", str(out), "--out", str(out.with_suffix(".png"))]) == 0
from uvilar.metrics import spearman
assert abs(spearman([1, 2, 3, 4, 5], [5, 6, 7, 8, 7]) - 0.8207826816681233) < 1e-12
print("core ok")
"""


def test_the_core_works_without_any_extra(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-c", CORE_ONLY, str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "core ok" in r.stdout and "usage: uvilar" in r.stdout
    assert (tmp_path / "road.png").stat().st_size > 1000
