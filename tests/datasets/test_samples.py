"""Sample sets on disk: exact round trip, atomic replacement, versioning, relocation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from uvilar.datasets.frames import Camera, Frame, Skipped
from uvilar.datasets.samples import Sample, read_sample_set, write_sample_set
from uvilar.errors import UvilarError
from uvilar.maps.store import TileStore


def sample(i: int, root: Path, split: str = "train") -> Sample:
    cam = Camera(
        "cam0",
        str(root / "img" / f"{i}.png"),
        np.array([[500.0, 0, 320.1], [0, 501.0, 240.3], [0, 0, 1]]),
        np.eye(4),
        640,
        480,
        1.0 + i / 3,
    )
    pose = np.eye(4)
    pose[:3, 3] = (458600.0 + i / 7, 5429200.0 + np.pi * i, 0.1)
    frame = Frame(f"sim/{i}", "sim", (cam,), pose, 1.0 + i / 3, "seq", "karlsruhe", {"k": [1, 2]})
    return Sample(frame, np.array([458601.0 + i / 3, 5429201.0 - i / 11, 0.1 * i - 1.0]), split, "default")


def write(path: Path, store: TileStore, samples: list[Sample], **kw: object) -> Path:
    return write_sample_set(
        path,
        samples,
        stores={"default": store.path},
        noise={"name": "fine", "seed": 5, "params": {"max_translation_m": 2.0}},
        crop_size_m=120.0,
        search_radius_m=2.0,
        search_yaw_deg=2.0,
        skipped=[Skipped("sim/99", "outside_map", "far away")],
        **kw,
    )  # type: ignore[arg-type]


def test_round_trip_is_exact(tmp_path: Path, kitti_store: TileStore) -> None:
    samples = [sample(i, tmp_path, "train" if i % 3 else "val") for i in range(10)]
    ss = read_sample_set(write(tmp_path / "set", kitti_store, samples, options={"a": 1}))
    # all images are absolute, under one folder: that folder becomes the data root, the paths relative to it
    assert ss.data_root == tmp_path / "img"
    assert [str(ss.image_path(c)) for s in ss.samples for c in s.frame.cameras] == [
        c.image_path for s in samples for c in s.frame.cameras
    ]
    absolute = [
        {
            **s.to_dict(),
            "frame": {
                **s.to_dict()["frame"],
                "cameras": [{**c.to_dict(), "image_path": str(ss.image_path(c))} for c in s.frame.cameras],
            },
        }
        for s in ss.samples
    ]
    assert absolute == [s.to_dict() for s in samples]
    assert ss.samples[3].prior_pose.tolist() == samples[3].prior_pose.tolist()  # bit-identical floats
    assert ss.splits == {"train": 6, "val": 4} and len(ss.select("val")) == 4
    m = ss.manifest
    assert m["noise"] == {"name": "fine", "seed": 5, "params": {"max_translation_m": 2.0}}
    assert m["skipped"] == {"total": 1, "by_reason": {"outside_map": 1}}
    assert m["stores"]["default"]["crs"] == "EPSG:32632" and ss.stores["default"] == kitti_store.path.resolve()
    assert m["options"] == {"a": 1} and m["format_version"] == 2 and m["odometry"] is None
    assert ss.skipped == [Skipped("sim/99", "outside_map", "far away")]
    with pytest.raises(UvilarError, match=r"split\(s\) \['test'\] not in sample set"):
        ss.select("test")


def test_replacement_is_atomic_and_explicit(tmp_path: Path, kitti_store: TileStore) -> None:
    out = tmp_path / "set"
    write(out, kitti_store, [sample(0, tmp_path)])
    with pytest.raises(UvilarError, match="already exists; pass --overwrite"):
        write(out, kitti_store, [sample(1, tmp_path)])
    write(out, kitti_store, [sample(1, tmp_path), sample(2, tmp_path)], overwrite=True)
    assert [s.frame.frame_id for s in read_sample_set(out).samples] == ["sim/1", "sim/2"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]  # no temp or old folders left
    # a failed write leaves the previous set untouched
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        bad = sample(3, tmp_path)
        write(out, kitti_store, [Sample(bad.frame, np.array([np.nan, 0, 0]), "train", "default")], overwrite=True)
    assert len(read_sample_set(out).samples) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]


def test_bad_sets_and_inputs_are_refused(tmp_path: Path, kitti_store: TileStore) -> None:
    with pytest.raises(UvilarError, match=r"is not a sample set \(no manifest\.json\)"):
        read_sample_set(tmp_path)
    out = write(tmp_path / "set", kitti_store, [sample(0, tmp_path)])
    m = json.loads((out / "manifest.json").read_text())
    m["format_version"] = 99
    (out / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(UvilarError, match=r"format version 99, this uvilar reads versions \[1, 2, 3\]"):
        read_sample_set(out)
    with pytest.raises(UvilarError, match="store key\\(s\\) \\['other'\\]"):
        write_sample_set(
            tmp_path / "b",
            [Sample(sample(0, tmp_path).frame, np.zeros(3), "t", "other")],
            stores={"default": kitti_store.path},
            noise={"name": "x", "seed": 0, "params": {}},
            crop_size_m=1,
            search_radius_m=0,
            search_yaw_deg=0,
        )
    with pytest.raises(UvilarError, match="duplicate frame ids"):
        write(tmp_path / "c", kitti_store, [sample(0, tmp_path), sample(0, tmp_path)])
    with pytest.raises(UvilarError, match="no samples to write"):
        write(tmp_path / "d", kitti_store, [])


def test_images_relative_to_data_root_can_move(tmp_path: Path, kitti_store: TileStore) -> None:
    out = write(tmp_path / "set", kitti_store, [sample(0, tmp_path)], data_root=tmp_path)
    line = json.loads((out / "samples.jsonl").read_text().splitlines()[0])
    assert line["frame"]["cameras"][0]["image_path"] == "img/0.png"
    ss = read_sample_set(out)
    assert ss.image_path(ss.samples[0].frame.cameras[0]) == tmp_path.resolve() / "img" / "0.png"
    moved = read_sample_set(out, data_root="/elsewhere", stores={"default": "/stores/k.zarr"})
    assert moved.image_path(moved.samples[0].frame.cameras[0]) == Path("/elsewhere/img/0.png")
    assert moved.stores["default"] == Path("/stores/k.zarr")


def test_relative_overrides_are_relative_to_the_current_directory(
    tmp_path: Path, kitti_store: TileStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--store KEY=PATH`` / ``--data-root`` given now: against the cwd; recorded ones against the set."""
    out = write(tmp_path / "sets" / "a", kitti_store, [sample(0, tmp_path)], data_root=tmp_path)
    monkeypatch.chdir(tmp_path)
    moved = read_sample_set(out, data_root="moved", stores={"default": "stores/k.zarr"})
    assert moved.data_root == tmp_path / "moved" and moved.stores["default"] == tmp_path / "stores" / "k.zarr"
    m = json.loads((out / "manifest.json").read_text())
    m["data_root"], m["stores"]["default"]["path"] = "../..", "../../k.zarr"  # hand-edited: relative to the set
    (out / "manifest.json").write_text(json.dumps(m))
    ss = read_sample_set(out)
    assert ss.data_root == tmp_path.resolve() and ss.stores["default"] == (tmp_path / "k.zarr").resolve()


def test_odometry_round_trips_and_version_1_sets_read_without_it(tmp_path: Path, kitti_store: TileStore) -> None:
    base = [sample(i, tmp_path) for i in range(3)]
    odo = [None, np.array([8.1, 0.05, 0.01, 1.0 / 3]), np.array([7.9, -0.02, -0.003, 1.0 / 3])]
    samples = [Sample(s.frame, s.prior_pose, s.split, s.store, o) for s, o in zip(base, odo, strict=True)]
    record = {"name": "wheel_gyro", "seed": 5, "params": {"speed_sd_mps": 0.05}, "sources": {"poses": 1}}
    out = write(tmp_path / "set", kitti_store, samples, odometry=record)
    ss = read_sample_set(out)
    assert ss.has_odometry and ss.manifest["odometry"] == record
    assert ss.samples[0].odometry is None and ss.samples[1].odometry.tolist() == odo[1].tolist()
    # the same set as version 1 wrote it: no odometry anywhere → read, with none
    m = json.loads((out / "manifest.json").read_text())
    m["format_version"] = 1
    del m["odometry"]
    (out / "manifest.json").write_text(json.dumps(m))
    lines = [json.loads(x) for x in (out / "samples.jsonl").read_text().splitlines()]
    (out / "samples.jsonl").write_text(
        "".join(json.dumps({k: v for k, v in d.items() if k != "odometry"}) + "\n" for d in lines)
    )
    old = read_sample_set(out)
    assert not old.has_odometry and all(s.odometry is None for s in old.samples)
    assert [s.prior_pose.tolist() for s in old.samples] == [s.prior_pose.tolist() for s in samples]
    with pytest.raises(ValueError, match="dt_s > 0"):
        Sample(base[0].frame, base[0].prior_pose, "train", "default", np.array([1.0, 0.0, 0.0, 0.0]))
