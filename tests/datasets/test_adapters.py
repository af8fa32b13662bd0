"""Dataset-adapter plugins: the registry, the built-ins registered through it, and an outside adapter
installed as a distribution (a ``.dist-info`` with its own ``entry_points.txt`` on the path) whose
subcommand ``uvilar datasets prepare NAME`` writes a sample set."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from uvilar.datasets import adapters
from uvilar.datasets.prepare import PrepareOptions
from uvilar.datasets.samples import read_sample_set
from uvilar.errors import UsageError
from uvilar.maps.store import TileStore

from .conftest import UTM32

REPO = Path(__file__).resolve().parents[2]

PLUGIN = '''
"""An outside adapter: a poses CSV (x_m, y_m, yaw_deg, image) with one pinhole for every frame."""
from pathlib import Path

from uvilar.datasets.adapters import AdapterOption, AdapterRead
from uvilar.datasets.custom import custom_frames
from uvilar.io import read_input_text, write_text_atomic


class PosesAdapter:
    name = "poses"
    summary = "a poses CSV and one camera (a test plugin)"
    extra = None
    options = (
        AdapterOption("--poses", "the CSV: x_m,y_m,yaw_deg,image", "path", required=True),
        AdapterOption("--focal-px", "focal length in pixels", "float", default=50.0),
        AdapterOption("--tag", "a label, repeatable", repeatable=True),
    )

    def inputs(self, values):
        return [values["poses"]]

    def read(self, request):
        v = request.values
        rows = [r.split(",") for r in read_input_text(v["poses"], "table", "poses file").splitlines()[1:] if r]
        f = v["focal_px"]
        table = v["poses"].with_name(".poses-table.csv")
        write_text_atomic(table, "image_path,fx,fy,cx,cy,x_m,y_m,yaw_deg\\n" + "".join(
            f"{img},{f},{f},30,20,{x},{y},{yaw}\\n" for x, y, yaw, img in rows))
        frames = custom_frames(table, request.store_crs("poses"), data_root=v["poses"].parent)
        return AdapterRead(
            frames=frames,
            source={"kind": "poses", "tags": v["tag"]},
            source_options={"poses": str(v["poses"]), "focal_px": f},
            data_root=v["poses"].parent,
            extra_inputs=[v["poses"]],
            split="drive",
        )

    def report(self, path):
        return [f"poses adapter wrote {path.name}"]


ADAPTER = PosesAdapter()
'''


def install(site: Path, name: str, source: str, entry: str) -> None:
    """A distribution as pip leaves it: the module and ``NAME-0.1.dist-info`` with ``entry_points.txt``."""
    site.mkdir(parents=True, exist_ok=True)
    (site / f"{name}.py").write_text(source)
    info = site / f"{name}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[uvilar.dataset_adapters]\n{entry}\n")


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


@pytest.fixture()
def drive(tmp_path: Path, store_factory: Callable[..., TileStore]) -> tuple[Path, TileStore]:
    data = tmp_path / "data"
    data.mkdir()
    cv2.imwrite(str(data / "a.png"), np.zeros((40, 60, 3), np.uint8))
    (data / "poses.csv").write_text(
        "x_m,y_m,yaw_deg,image\n458600,5429200,10,a.png\n458610,5429200,12,a.png\n0,0,0,a.png\n"
    )
    return data, store_factory(UTM32, (458500.0, 5429100.0, 458700.0, 5429300.0), 0.5)


def test_the_builtins_are_registered() -> None:
    found = adapters.available()
    assert {"nuscenes", "kitti", "custom"} <= set(found)
    for name in ("nuscenes", "kitti", "custom"):
        ad = found[name]
        assert not isinstance(ad, adapters.LoadFailure) and adapters.adapter_problem(ad) is None
    kitti = adapters.get("kitti")
    assert [o.flag for o in kitti.options][:3] == ["--root", "--drive", "--split-file"]


def test_unknown_adapter_and_option_are_one_line() -> None:
    with pytest.raises(UsageError, match=r"unknown dataset adapter 'av3'; installed: .*custom.*kitti"):
        adapters.get("av3")
    with pytest.raises(UsageError, match=r"has no option 'tabel'; its options: data_root, split_name, table"):
        adapters.resolve_values(adapters.get("custom"), {"tabel": "x.csv"})
    with pytest.raises(UsageError, match="needs --table"):
        adapters.resolve_values(adapters.get("custom"), {})


def test_prepare_with_a_builtin_by_name(drive: tuple[Path, TileStore], tmp_path: Path) -> None:
    data, store = drive
    (data / "t.csv").write_text("image_path,fx,fy,cx,cy,x_m,y_m,yaw_deg\na.png,50,50,30,20,458600,5429200,10\n")
    path, skipped = adapters.prepare_with(
        "custom", tmp_path / "set", {"default": store.path}, {"table": data / "t.csv"}, PrepareOptions(quiet=True)
    )
    ss = read_sample_set(path)
    assert len(ss.samples) == 1 and skipped == [] and ss.manifest["source"]["kind"] == "custom"


def test_an_outside_adapter_prepares_a_set(drive: tuple[Path, TileStore], tmp_path: Path) -> None:
    data, store = drive
    site = tmp_path / "site"
    install(site, "uvilar_poses", PLUGIN, "poses = uvilar_poses:ADAPTER")
    install(site, "broken_adapter", "import not_a_module_anywhere\n", "broken = broken_adapter:ADAPTER")
    listing = run(site, "datasets", "adapters", "--json", cwd=tmp_path)
    assert listing.returncode == 0, listing.stderr
    rows = {r["name"]: r for r in json.loads(listing.stdout)}
    assert rows["poses"]["options"] == ["--poses", "--focal-px", "--tag"]
    assert "not_a_module_anywhere" in rows["broken"]["error"] and {"custom", "kitti", "nuscenes"} <= set(rows)

    out = tmp_path / "set"
    args = ["datasets", "prepare", "poses", "--poses", data / "poses.csv", "--focal-px", "60", "--tag", "a"]
    r = run(site, *args, "--tag", "b", "--store", store.path, "--out", out, "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (
        "wrote" in r.stdout and "skipped 1 frames: outside_map 1" in r.stdout and "poses adapter wrote set" in r.stdout
    )
    ss = read_sample_set(out)
    assert ss.manifest["source"] == {"kind": "poses", "tags": ["a", "b"]}
    assert ss.manifest["options"]["focal_px"] == 60.0 and {s.split for s in ss.samples} == {"drive"}
    assert ss.samples[0].frame.cameras[0].intrinsics[0, 0] == 60.0

    # the common flags and the adapter's own are checked by argparse: a missing required one is usage
    r = run(site, "datasets", "prepare", "poses", "--store", store.path, "--out", tmp_path / "x", cwd=tmp_path)
    assert r.returncode == 2 and "--poses" in r.stderr and not (tmp_path / "x").exists()
    # an --out onto the adapter's input is refused before anything is read
    r = run(site, *args, "--store", store.path, "--out", data, "--overwrite", cwd=tmp_path)
    assert r.returncode == 1 and r.stderr.count("\n") == 1
    r = run(site, "datasets", "prepare", "broken", "--store", store.path, "--out", tmp_path / "y", cwd=tmp_path)
    assert r.returncode == 1 and "does not load" in r.stderr and "not_a_module_anywhere" in r.stderr
