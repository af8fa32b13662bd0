"""Argoverse 2 sensor logs → frames → sample sets, on the committed real-format logs (tests/data/av2/).

The poses and calibration are read back independently with pyarrow; the end-to-end runs go from the
map archives to an AV2 store (city frame) and from a generated OSM extract to an OSM store (through
the city's published origin), then prepare, train one step and evaluate, as the README's walkthroughs
do for nuScenes and KITTI.
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
import yaml
from pyproj import Proj
from uvilar.cli.main import main

from uvilar.datasets.adapters import prepare_with
from uvilar.datasets.av2 import ADAPTER, RING_CAMERAS, av2_frames
from uvilar.datasets.prepare import PrepareOptions
from uvilar.datasets.samples import read_sample_set
from uvilar.errors import UvilarError
from uvilar.maps.av2 import CITY_ORIGINS, SOURCE
from uvilar.maps.build import build_store
from uvilar.maps.store import open_store

REPO = Path(__file__).resolve().parents[2]
ROOT = REPO / "tests" / "data" / "av2"
TRAIN_LOG = "0a5e3f12-9b4c-3d8e-a1f2-5c6d7e8f9a01"

pytestmark = pytest.mark.usefixtures("one_torch_thread")

try:
    import pyarrow as pa
    import pyarrow.feather as feather
except ImportError:  # the av2 extra is not installed: only the test of its one-line error runs
    pa = feather = None
# the feather tables need pyarrow (pip install 'uvilar[av2]'; scripts/setup.sh --test installs it)
needs_pyarrow = pytest.mark.skipif(pa is None, reason="pyarrow is not installed (pip install 'uvilar[av2]')")


def _yaw(r: np.ndarray) -> float:
    return math.atan2(r[1, 0], r[0, 0])


@needs_pyarrow
def test_frames_are_the_pose_tables_rows_at_the_reference_images() -> None:
    read = av2_frames(ROOT)
    assert len(read.frames) == 12 and not read.skipped
    assert set(read.split_of.values()) == {"train", "val"}
    table = feather.read_table(ROOT / "train" / TRAIN_LOG / "city_SE3_egovehicle.feather").to_pydict()
    rows = {t: i for i, t in enumerate(table["timestamp_ns"])}
    for f in (f for f in read.frames if f.sequence == TRAIN_LOG):
        t = f.meta["timestamp_ns"]
        assert Path(f.cameras[0].image_path).name == f"{t}.jpg"
        i = rows[t]
        assert np.allclose(f.vehicle_to_world[:3, 3], [table["tx_m"][i], table["ty_m"][i], table["tz_m"][i]])
        assert f.location == "PIT" and f.frame_id == f"av2/{TRAIN_LOG}/{t}"
        assert math.degrees(f.pose[2]) == pytest.approx(17.0, abs=1.0)  # the generated road's heading
        assert f.timestamp_s == pytest.approx(t * 1e-9)


@needs_pyarrow
def test_ring_cameras_by_option_with_their_calibration() -> None:
    read = av2_frames(ROOT, cameras="ring", logs=[TRAIN_LOG])
    f = read.frames[0]
    assert [c.name for c in f.cameras] == list(RING_CAMERAS)
    intr = feather.read_table(ROOT / "train" / TRAIN_LOG / "calibration" / "intrinsics.feather").to_pydict()
    for c in f.cameras:
        i = intr["sensor_name"].index(c.name)
        assert c.intrinsics[0, 0] == intr["fx_px"][i] and c.intrinsics[1, 2] == intr["cy_px"][i]
        assert (c.width_px, c.height_px) == (intr["width_px"][i], intr["height_px"][i])
    # the optical axes point where the mounts say: front-left 45°, side-right −90° of the heading
    axes = {c.name: math.degrees(math.atan2(c.cam_to_vehicle[1, 2], c.cam_to_vehicle[0, 2])) for c in f.cameras}
    assert axes["ring_front_center"] == pytest.approx(0.0, abs=0.5)
    assert axes["ring_front_left"] == pytest.approx(45.0, abs=1.5)
    assert axes["ring_side_right"] == pytest.approx(-90.0, abs=1.5)
    with pytest.raises(UvilarError, match="unknown Argoverse 2 camera"):
        av2_frames(ROOT, cameras="CAM_FRONT")
    with pytest.raises(UvilarError, match=r"AV2 log\(s\) \['nope'\] not found"):
        av2_frames(ROOT, logs=["nope"])


@needs_pyarrow
def test_a_reference_image_between_pose_rows_gets_an_interpolated_pose(tmp_path: Path) -> None:
    log = tmp_path / "av2" / "train" / TRAIN_LOG
    shutil.copytree(ROOT / "train" / TRAIN_LOG, log)
    table = feather.read_table(log / "city_SE3_egovehicle.feather")
    truth = av2_frames(tmp_path / "av2").frames[2]
    t = truth.meta["timestamp_ns"]
    keep = pa.array([v != t for v in table.column("timestamp_ns").to_pylist()])
    feather.write_feather(table.filter(keep), str(log / "city_SE3_egovehicle.feather"))
    got = next(f for f in av2_frames(tmp_path / "av2").frames if f.meta["timestamp_ns"] == t)
    assert np.abs(got.vehicle_to_world - truth.vehicle_to_world).max() < 0.02  # 10 m/s, rows ≤ 10 ms apart


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory: pytest.TempPathFactory, tiny_run_config: Callable[..., dict[str, Any]]) -> Path:
    path = tmp_path_factory.mktemp("config") / "tiny.yaml"
    run = tiny_run_config(data={"map_resolution_m": 1.0}, pose_range_m=4.0, pose_range_deg=4.0)
    path.write_text(yaml.safe_dump(run))
    return path


def _train_and_evaluate(tmp_path: Path, sset: Path, config: Path, train_split: str, test_split: str) -> dict[str, Any]:
    run = tmp_path / "run"
    args = ["train", "--data", str(sset), "--config", str(config), "--train-split", train_split, "--no-val"]
    assert main([*args, "--out", str(run), "--max-steps", "1", "-q"]) == 0
    pred = tmp_path / "pred"
    ckpt = run / "checkpoints" / "best.pt"
    assert (
        main(
            [
                "evaluate",
                "--checkpoint",
                str(ckpt),
                "--data",
                str(sset),
                "--split",
                test_split,
                "--out",
                str(pred),
                "-q",
            ]
        )
        == 0
    )
    return dict(json.loads((pred / "evaluation.json").read_text())["summary"])


@needs_pyarrow
@pytest.mark.slow
def test_av2_map_store_to_fine_set_train_and_evaluate(tmp_path: Path, tiny_config: Path) -> None:
    store = build_store(
        SOURCE.open(ROOT, taxonomy=None, crs=None, bbox_lonlat=None, options={}), tmp_path / "pit.zarr", quiet=True
    ).path
    sset, skipped = prepare_with(
        ADAPTER,
        tmp_path / "fine",
        {"PIT": store},
        {"dataroot": ROOT, "cameras": "ring_front_center,ring_front_left"},
        PrepareOptions(noise="fine", seed=0, crop_size_m=64.0, quiet=True),
    )
    assert not skipped
    ss = read_sample_set(sset)
    assert ss.splits == {"train": 6, "val": 6}
    s = ss.samples[0]
    assert s.frame.vehicle_to_world[0, 3] == pytest.approx(
        av2_frames(ROOT).frames[0].vehicle_to_world[0, 3]
    )  # the city frame
    assert np.hypot(*(s.prior_pose[:2] - s.frame.pose[:2])) <= 2 * math.sqrt(2) + 1e-9
    summary = _train_and_evaluate(tmp_path, sset, tiny_config, "train", "val")
    assert summary["num_frames"] == 6 and np.isfinite(summary["lateral_m_mae"])


@needs_pyarrow
@pytest.mark.slow
def test_osm_store_through_the_city_origin_to_reloc_set(
    tmp_path: Path, tiny_config: Path, load_generator: Callable[[str], ModuleType]
) -> None:
    lat0, lon0 = CITY_ORIGINS["PIT"]
    utm = Proj(proj="utm", zone=17, ellps="WGS84", datum="WGS84", units="m")
    e0, n0 = utm(lon0, lat0)
    frames = av2_frames(ROOT).frames
    route = [utm(f.vehicle_to_world[0, 3] + e0, f.vehicle_to_world[1, 3] + n0, inverse=True) for f in frames]
    extract = load_generator("osm_city").generate(tmp_path / "pit.osm", route[0], half_size_m=300.0, route_lonlat=route)
    store = tmp_path / "pit-osm.zarr"
    assert (
        main(["maps", "build", str(extract), "--crs", "EPSG:32617", "--resolution", "0.5", "--out", str(store), "-q"])
        == 0
    )
    sset, _ = prepare_with(
        ADAPTER,
        tmp_path / "reloc",
        {"default": store},
        {"dataroot": ROOT},
        PrepareOptions(noise="reloc", seed=0, quiet=True),
    )
    ss = read_sample_set(sset)
    assert len(ss.samples) == 12
    for s in ss.samples:
        lon, lat = utm(*s.frame.vehicle_to_world[:2, 3], inverse=True)
        city = next(f for f in frames if f.frame_id == s.frame.frame_id)
        want_lon, want_lat = utm(city.vehicle_to_world[0, 3] + e0, city.vehicle_to_world[1, 3] + n0, inverse=True)
        assert abs(lon - want_lon) < 1e-7 and abs(lat - want_lat) < 1e-7  # ~1 cm
        assert s.frame.meta["reprojected_from"] == "av2_city_frame"
    reloc_config = tmp_path / "reloc.yaml"
    run = yaml.safe_load(tiny_config.read_text())
    run["model"]["config"].update(pose_range_m=32.0, pose_range_deg=32.0, assoc_cell_m=2.0)
    reloc_config.write_text(yaml.safe_dump(run))
    summary = _train_and_evaluate(tmp_path, sset, reloc_config, "train", "val")
    assert summary["num_frames"] == 6


def test_without_pyarrow_the_adapter_names_the_extra(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import sys

    for key in list(sys.modules):
        if key.split(".", 1)[0] == "pyarrow":
            monkeypatch.setitem(sys.modules, key, None)
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    with pytest.raises(
        UvilarError, match=r"needs pyarrow, which is not installed; install it with: pip install 'uvilar\[av2\]'"
    ):
        prepare_with(
            ADAPTER, tmp_path / "set", {"PIT": tmp_path / "none.zarr"}, {"dataroot": ROOT}, PrepareOptions(quiet=True)
        )
    assert not (tmp_path / "set").exists()


@needs_pyarrow
@pytest.mark.slow
def test_the_cli_prepares_an_av2_set(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    store = tmp_path / "pit.zarr"
    assert main(["maps", "build", "--source", "av2", str(ROOT), "--out", str(store), "--quiet"]) == 0
    sset = tmp_path / "set"
    args = ["datasets", "prepare", "av2", "--dataroot", str(ROOT), "--cameras", "ring_front_center", "--step", "2"]
    assert main([*args, "--store", f"PIT={store}", "--noise", "fine", "--out", str(sset), "--quiet"]) == 0
    ss = read_sample_set(sset)
    assert ss.splits == {"train": 3, "val": 3}
    capsys.readouterr()
    assert main(["datasets", "adapters"]) == 0
    assert "av2" in capsys.readouterr().out


@needs_pyarrow
def test_frames_head_where_the_car_drives_and_see_their_lane_on_the_map(tmp_path: Path) -> None:
    """Each frame's yaw is the direction the log moves in next, and the AV2 store cropped at the frame
    (heading up) shows the drive's lane around it: the dashed white divider 1.8 m to the left, the
    solid white edge 1.8 m to the right and the double yellow centre 5.4 m to the left (the generated
    right lane, 3.6 m wide). A quaternion or axis mix-up moves or turns these."""
    frames = av2_frames(ROOT).frames
    for a, b in itertools.pairwise(frames):
        if a.sequence == b.sequence:
            d = b.vehicle_to_world[:2, 3] - a.vehicle_to_world[:2, 3]
            assert abs(math.remainder(math.atan2(d[1], d[0]) - a.pose[2], math.tau)) < math.radians(0.5)
    store = open_store(
        build_store(
            SOURCE.open(ROOT, taxonomy=None, crs=None, bbox_lonlat=None, options={}), tmp_path / "pit.zarr", quiet=True
        ).path
    )
    res = store.resolution_m
    for f in frames[::3]:
        crop = store.crop(*f.pose, 16.0)
        row = crop.shape[1] // 2  # across the pose
        offset_m = {  # column centres relative to the pose, + to the right of the heading
            name: (np.nonzero(crop[store.class_index(name), row] >= 128)[0] + 0.5 - crop.shape[2] / 2) * res
            for name in ("lane_divider_dashed", "lane_divider_solid")
        }
        assert np.abs(offset_m["lane_divider_dashed"] + 1.8).max() <= 0.3
        assert sorted({round(float(v) / 1.8) for v in offset_m["lane_divider_solid"]}) == [-3, 1]


@needs_pyarrow
@pytest.mark.parametrize(("column", "value"), [("fx_px", float("nan")), ("width_px", 0), ("cy_px", float("inf"))])
def test_a_camera_with_a_broken_intrinsics_row_is_uncalibrated(tmp_path: Path, column: str, value: float) -> None:
    """A non-finite or non-positive focal length, principal point or image size is no calibration: asking
    for that camera is the one-line 'no valid calibration' error, never NaN intrinsics or a traceback."""
    log = tmp_path / "av2" / "train" / TRAIN_LOG
    shutil.copytree(ROOT / "train" / TRAIN_LOG, log)
    path = log / "calibration" / "intrinsics.feather"
    table = feather.read_table(path)
    values = table.column(column).to_pylist()
    values[table.column("sensor_name").to_pylist().index("ring_front_center")] = value
    broken = table.set_column(
        table.column_names.index(column), column, pa.array(values, table.schema.field(column).type)
    )
    feather.write_feather(broken, str(path))
    with pytest.raises(UvilarError, match=r"no valid calibration for camera\(s\) \['ring_front_center'\]"):
        av2_frames(tmp_path / "av2")
    assert len(av2_frames(tmp_path / "av2", cameras="ring_front_left").frames) == 6  # the others still read
