"""The package's public API: `import uvilar` is light, every exported name resolves, and the
notebook path (load a released model, open a set as it was trained, predict) works end to end."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import uvilar


def test_import_uvilar_loads_no_heavy_library() -> None:
    code = (
        "import sys, uvilar; heavy = [m for m in ('torch', 'zarr', 'cv2', 'shapely', 'osmium') if m in sys.modules];"
        " print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_building_the_command_line_loads_no_zarr_or_torch() -> None:
    # the parser is built from every installed plugin (models, map sources, dataset adapters): a plugin module
    # that imports zarr or torch at load time would slow every `uvilar` command, `--help` included
    code = (
        "import sys; from uvilar.cli.main import build_parser; build_parser();"
        " print([m for m in ('torch', 'zarr', 'cv2', 'shapely', 'onnxruntime') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_every_exported_name_resolves_and_unknown_ones_do_not() -> None:
    for name in uvilar.__all__:
        assert getattr(uvilar, name) is not None, name
        assert name in dir(uvilar)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = uvilar.nope  # type: ignore[attr-defined]
    from importlib.metadata import version

    assert uvilar.__version__ == version("uvilar")  # one source: the distribution's metadata


def test_python_dash_m_uvilar_is_the_uvilar_command() -> None:
    out = subprocess.run([sys.executable, "-m", "uvilar", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"uvilar {uvilar.__version__}"


def test_load_a_released_model_open_a_set_and_predict(release_check_set: Path) -> None:
    model = uvilar.load_model("release:uvilar-demo")
    assert model.name == "uvilar" and "uvilar-demo" in repr(model)
    data = uvilar.open_dataset(release_check_set, "test", model)
    rows = uvilar.predict(model, data)
    assert len(rows) == len(data) == 16
    gt = np.array([r["gt_pose_world"] for r in rows])
    pose = np.array([r["pose_world"] for r in rows])
    prior = np.array([r["prior_pose"] for r in rows])
    assert np.isfinite(pose).all() and all(min(r["sigma"]) > 0 for r in rows)
    # the prediction is a localization, not the prior returned: it moves towards the truth on average
    assert np.abs(pose[:, :2] - gt[:, :2]).mean() < np.abs(prior[:, :2] - gt[:, :2]).mean()
