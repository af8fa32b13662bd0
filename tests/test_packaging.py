"""What `pip install uvilar[...]` gets: core dependencies free of the optional features' pins,
the extras, the licence, and the package data a pip-installed uvilar needs outside this checkout."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]
CORE = {Requirement(r).name.lower(): Requirement(r) for r in PROJECT["dependencies"]}
EXTRAS = PROJECT["optional-dependencies"]


def test_the_core_does_not_install_the_optional_features() -> None:
    for name in ("nuscenes-devkit", "dask", "distributed", "fsspec", "s3fs", "tensorboard", "scipy"):
        assert name not in CORE, f"{name} is an extra, not a core dependency"
    # nuscenes-devkit's pins are its extra's business: the core alone admits numpy 2 and newer shapely
    assert CORE["numpy"].specifier.contains("2.1.0") and CORE["numpy"].specifier.contains("1.26.4")
    assert CORE["shapely"].specifier.contains("2.1.0") and CORE["shapely"].specifier.contains("2.0.7")


def test_each_optional_feature_has_an_extra() -> None:
    names = {e: {Requirement(r).name.lower() for r in reqs} for e, reqs in EXTRAS.items()}
    assert names["nuscenes"] == {"nuscenes-devkit"}
    assert [str(Requirement(r).specifier) for r in EXTRAS["nuscenes"]] == ["==1.2.0"]
    assert names["dask"] == {"dask"} and Requirement(EXTRAS["dask"][0]).extras == {"distributed"}
    assert names["remote"] == {"fsspec", "s3fs"}
    assert names["tensorboard"] == {"tensorboard"}
    assert names["av2"] == {"pyarrow"} and names["vector"] == {"pyogrio"} and names["lanelet2"] == {"lanelet2"}
    assert {"pytest", "ruff", "mypy"} <= names["test"]
    (everything,) = (Requirement(r) for r in EXTRAS["all"])
    assert everything.name == "uvilar" and everything.extras == {"nuscenes", "dask", "remote", "tensorboard", "av2"}
    # the test suite exercises every feature: setup.sh --test installs them all
    assert "[all,test]" in (REPO / "scripts" / "setup.sh").read_text()


def test_every_version_bound_says_why() -> None:
    text = (REPO / "pyproject.toml").read_text()
    block = re.search(r"^dependencies = \[\n(.*?)^\]", text, re.S | re.M)
    assert block is not None
    lines = block.group(1).splitlines()
    extras = re.search(r"^\[project\.optional-dependencies\]\n(.*?)^\[", text, re.S | re.M)
    assert extras is not None
    lines += extras.group(1).splitlines()
    previous = ""
    for line in lines:
        stripped = line.strip()
        if stripped.startswith('"') or re.match(r"^\w+ = \[", stripped):
            assert previous.startswith(("#", '"')), f"no comment above {stripped}"
        if stripped:
            previous = stripped


def test_the_licence_is_the_apache_license_and_the_readme_names_the_data_licences() -> None:
    text = (REPO / "LICENSE").read_text()
    assert "Apache License\n                           Version 2.0, January 2004" in text
    assert (
        "TERMS AND CONDITIONS FOR USE, REPRODUCTION, AND DISTRIBUTION" in text and "END OF TERMS AND CONDITIONS" in text
    )
    assert PROJECT["license"] == {"text": "Apache-2.0"}
    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## Data and licences") :]
    for phrase in ("Apache License 2.0", "© OpenStreetMap contributors", "ODbL", "CC BY-NC-SA 4.0", "CC BY-NC-SA 3.0"):
        assert phrase in section, phrase


def test_the_wheel_carries_the_package_data(tmp_path: Path) -> None:
    # built from a copy: an in-tree build would leave build/ in the checkout, and reuse it next time
    src = tmp_path / "src"
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / name, src / name)
    for package in ("uvilar", "cli"):
        shutil.copytree(REPO / package, src / package, ignore=shutil.ignore_patterns("__pycache__"))
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--wheel-dir",
            str(tmp_path),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if r.returncode != 0:
        pytest.fail(f"building the wheel failed: {r.stderr[-2000:]}")
    (wheel,) = tmp_path.glob("uvilar-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for path in (
        "uvilar/sim/calibration/kitti.json",
        "uvilar/sim/calibration/nuscenes.json",
        "uvilar/maps/taxonomies/osm-navigation.json",
        "uvilar/py.typed",
        "uvilar/weights/index.json",
        "uvilar/weights/uvilar-demo.pt",
        "uvilar/weights/uvilar-demo.md",
    ):
        assert path in names, path
    assert any(n.endswith(".dist-info/licenses/LICENSE") or n.endswith(".dist-info/LICENSE") for n in names)
    # the command line installs inside the package: no top-level `cli` to collide with another distribution's
    assert "uvilar/cli/main.py" in names and not any(n.startswith("cli/") for n in names)
    (entry_points,) = (n for n in names if n.endswith(".dist-info/entry_points.txt"))
    assert "uvilar = uvilar.cli.main:main" in zipfile.ZipFile(wheel).read(entry_points).decode()

    # installed into a fresh venv (its dependencies borrowed from this one), away from the checkout
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    site = next((venv / "lib").glob("python3.*/site-packages"))
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(venv / "bin" / "python"),
            "install",
            "--quiet",
            "--no-deps",
            "--disable-pip-version-check",
            str(wheel),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    ours = [p for p in sys.path if p.endswith("site-packages")]
    (site / "deps.pth").write_text("\n".join(ours) + "\n")  # plain paths: the checkout's editable finder stays out
    probe = "import importlib.util, uvilar, uvilar.cli.main; print(importlib.util.find_spec('cli'), uvilar.__file__)"
    r = subprocess.run(
        [str(venv / "bin" / "python"), "-c", probe], capture_output=True, text=True, cwd=tmp_path, timeout=120
    )
    assert r.returncode == 0, r.stderr[-2000:]
    spec, location = r.stdout.split()
    assert spec == "None" and location.startswith(str(site)), r.stdout
    r = subprocess.run(
        [str(venv / "bin" / "uvilar"), "--version"], capture_output=True, text=True, cwd=tmp_path, timeout=120
    )
    assert r.returncode == 0 and r.stdout.strip().startswith("uvilar "), r.stderr[-2000:]


def test_the_listed_packages_are_every_package_folder() -> None:
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "uvilar").rglob("__init__.py")}
    assert listed == found | {"uvilar.cli"}, "pyproject.toml's [tool.setuptools] packages must list every package"
    assert PYPROJECT["tool"]["setuptools"]["package-dir"]["uvilar.cli"] == "cli"
