"""The simulator's rigs: packaged calibration equal to the original files, usable from anywhere;
the simulator's worker default."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from uvilar.cli.main import main

from uvilar.datasets.samples import read_sample_set
from uvilar.errors import UvilarError
from uvilar.sim.rigs import RIGS, get_rig, packaged_cameras, read_cameras

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


@pytest.mark.parametrize("rig", RIGS)
def test_packaged_calibration_equals_the_original_files(rig: str) -> None:
    if not SHARED.is_dir():
        pytest.skip(f"no original calibration files at {SHARED}")
    packaged, original = packaged_cameras(rig), read_cameras(rig, SHARED)
    assert [c.name for c in packaged] == [c.name for c in original]
    for p, o in zip(packaged, original, strict=True):
        assert (p.width_px, p.height_px) == (o.width_px, o.height_px)
        np.testing.assert_allclose(p.intrinsics, o.intrinsics, rtol=0, atol=1e-12)
        np.testing.assert_allclose(p.cam_to_vehicle, o.cam_to_vehicle, rtol=0, atol=1e-12)


def test_the_maintainer_script_rewrites_the_packaged_files_byte_for_byte(tmp_path: Path) -> None:
    if not SHARED.is_dir():
        pytest.skip(f"no original calibration files at {SHARED}")
    script = Path(__file__).resolve().parents[2] / "scripts" / "regenerate_calibration.py"
    done = subprocess.run(
        [sys.executable, str(script), str(SHARED), "--out", str(tmp_path)], capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr
    packaged = Path(__file__).resolve().parents[2] / "uvilar" / "sim" / "calibration"
    for rig in RIGS:
        assert (tmp_path / f"{rig}.json").read_bytes() == (packaged / f"{rig}.json").read_bytes()
    bad = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert bad.returncode == 1 and bad.stderr.startswith("regenerate_calibration: error: ")
    assert not (tmp_path / "o" / "kitti.json").exists()


def test_packaged_rigs_at_their_default_scale() -> None:
    (kitti,) = get_rig("kitti")
    assert (kitti.name, kitti.width_px, kitti.height_px) == ("image_02", 373, 112)
    assert kitti.cam_to_vehicle[2, 3] == pytest.approx(1.65, abs=0.02)  # camera 1.65 m above the road
    six = get_rig("nuscenes")
    assert [c.name for c in six][:2] == ["CAM_FRONT", "CAM_FRONT_LEFT"] and len(six) == 6
    assert all((c.width_px, c.height_px) == (256, 144) for c in six)
    with pytest.raises(UvilarError, match="unknown rig 'fisheye'; choose one of kitti, nuscenes"):
        get_rig("fisheye")
    with pytest.raises(UvilarError, match=r"KITTI calibration .* not found; pass --calib-root"):
        get_rig("kitti", "/nonexistent")


def test_simulate_runs_from_a_folder_outside_the_repository(
    berlin_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # ../shared/data does not exist from here
    assert not (elsewhere / ".." / "shared" / "data").exists()
    assert (
        main(
            [
                "datasets",
                "simulate",
                "--store",
                str(berlin_store),
                "--out",
                "set",
                "--drives",
                "1",
                "--frames-per-drive",
                "1",
                "--image-scale",
                "0.05",
                "--split-fractions",
                "test=1",
                "--workers",
                "1",
                "--quiet",
            ]
        )
        == 0
    ), capsys.readouterr().err
    ss = read_sample_set(elsewhere / "set")
    cam = ss.samples[0].frame.cameras[0]
    (packaged,) = get_rig("kitti", image_scale=0.05)
    assert (cam.name, cam.width_px, cam.height_px) == ("image_02", packaged.width_px, packaged.height_px)
    np.testing.assert_allclose(cam.intrinsics, packaged.intrinsics)
    assert ss.manifest["options"]["calib_root"] is None


class _FakePool:
    """``concurrent.futures.ProcessPoolExecutor`` stand-in that records its size and maps in-process."""

    sizes: ClassVar[list[int]] = []

    def __init__(
        self,
        n: int,
        mp_context: Any = None,
        initializer: Callable[..., None] | None = None,
        initargs: tuple[Any, ...] = (),
    ) -> None:
        _FakePool.sizes.append(n)
        assert initializer is not None  # the workers end with their parent (die_with_parent)

    def __enter__(self) -> _FakePool:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        return None

    def map(self, func: Callable[[Any], Any], jobs: Iterable[Any]) -> Iterator[Any]:
        return map(func, jobs)


def test_simulate_uses_every_usable_cpu(berlin_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import uvilar.workers

    monkeypatch.setattr(uvilar.workers, "ProcessPoolExecutor", _FakePool)
    _FakePool.sizes = []
    _affinity(monkeypatch, range(3))
    args = [
        "datasets",
        "simulate",
        "--store",
        str(berlin_store),
        "--frames-per-drive",
        "1",
        "--image-scale",
        "0.05",
        "--split-fractions",
        "train=1",
        "--quiet",
    ]
    assert main([*args, "--out", str(tmp_path / "four"), "--drives", "4"]) == 0
    assert _FakePool.sizes == [3]  # the CLI's default: the 3 CPUs of the affinity mask
    assert main([*args, "--out", str(tmp_path / "two"), "--drives", "2"]) == 0
    assert _FakePool.sizes == [3, 2]  # never more processes than drives


def _affinity(monkeypatch: pytest.MonkeyPatch, cpus: Iterable[int]) -> None:
    mask = set(cpus)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: mask, raising=False)
