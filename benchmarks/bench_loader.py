"""Loader throughput: samples/s with 0, 1, 2 workers for `fine` and `reloc` crops, and the
map-crop part alone (crops/s in one process; the target is ≥ 200 crops/s per worker).

It writes its own store with ``write_store`` (a seeded city-like raster: 6 classes,
1024 m × 1024 m at 0.25 m/px, so 120 m / 128 m crops are 480 / 512 px) and a sample set
whose frames drive through it with the real nuScenes images from ``../shared/data``
(``--cameras 1`` = CAM_FRONT, ``6`` = all six). Reports medians over ``--repeats``.

    .venv/bin/python benchmarks/bench_loader.py [--cameras 1] [--repeats 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from torch.utils.data import DataLoader

from uvilar.datasets.frames import Camera, Frame, rotation_rpy
from uvilar.datasets.loader import LocalizationDataset, collate, crop_valid
from uvilar.datasets.noise import CROP_SIZE_M, get_noise_model
from uvilar.datasets.samples import Sample, write_sample_set
from uvilar.maps.grid import Grid
from uvilar.maps.store import StoreMetadata, open_store, write_store
from uvilar.maps.taxonomy import ClassInfo

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
SIDE_M, RES_M, NUM_CLASSES = 1024.0, 0.25, 6


def city_store(path: Path, seed: int = 0) -> Path:
    """A seeded raster with road-like lines, blocks and points per class."""
    rng = np.random.default_rng(seed)
    n = int(SIDE_M / RES_M)
    cov = np.zeros((NUM_CLASSES, n, n), np.uint8)
    for c in range(NUM_CLASSES):
        layer = cov[c]
        for _ in range(150):
            p = rng.integers(0, n, size=4)
            if c % 3 == 0:
                cv2.line(layer, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), 255, int(rng.integers(8, 40)))
            elif c % 3 == 1:
                cv2.rectangle(layer, (int(p[0]), int(p[1])), (int(p[0]) + 120, int(p[1]) + 80), 255, -1)
            else:
                cv2.circle(layer, (int(p[0]), int(p[1])), 6, 255, -1)
    meta = StoreMetadata(
        crs="EPSG:32632",
        grid=Grid(0.0, SIDE_M, RES_M, n, n),
        classes=tuple(ClassInfo(f"c{i}", "area") for i in range(NUM_CLASSES)),
        source={"kind": "benchmark"},
        builder_version="bench",
        build_time="",
        options={},
    )
    write_store(path, cov, meta)
    return path


def drive_frames(num: int, cameras: int, seed: int = 1) -> list[Frame]:
    demo = json.loads((SHARED / "nuscenes" / "demo_sample.json").read_text())
    names = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"][:cameras]
    cams = tuple(
        Camera(
            n,
            str((SHARED / "nuscenes" / demo["cameras"][n]["file"]).resolve()),
            np.array(demo["cameras"][n]["intrinsics"]),
            np.array(demo["cameras"][n]["cam2ego"]),
            1600,
            900,
        )
        for n in names
    )
    rng = np.random.default_rng(seed)
    x, y, yaw = 200.0, 200.0, 0.7
    frames = []
    for i in range(num):  # a wandering drive at 5 m per frame
        yaw += rng.normal(0, 0.1)
        x, y = np.clip(x + 5 * np.cos(yaw), 100, SIDE_M - 100), np.clip(y + 5 * np.sin(yaw), 100, SIDE_M - 100)
        pose = np.eye(4)
        pose[:3, :3] = rotation_rpy(0, 0, yaw)
        pose[:3, 3] = (x, y, 0)
        frames.append(Frame(f"bench/{i}", "bench", cams, pose, 0.5 * i, "drive", "default"))
    return frames


def make_set(root: Path, store: Path, frames: list[Frame], noise: str) -> Path:
    model = get_noise_model(noise)
    priors = model.draw(frames, 0)
    samples = [Sample(f, p, "all", "default") for f, p in zip(frames, priors, strict=True)]
    return write_sample_set(
        root / f"set_{noise}",
        samples,
        stores={"default": store},
        noise={"name": noise, "seed": 0, "params": model.params()},
        crop_size_m=CROP_SIZE_M[noise],
        search_radius_m=model.search_radius_m,
        search_yaw_deg=model.search_yaw_deg,
        overwrite=True,
    )


def samples_per_s(
    set_dir: Path, workers: int, num: int, image_size: tuple[int, int], map_resolution_m: float | None
) -> float:
    ds = LocalizationDataset(set_dir, image_size=image_size, map_resolution_m=map_resolution_m)
    loader = DataLoader(
        ds, batch_size=4, num_workers=workers, collate_fn=collate, persistent_workers=False, sampler=range(num)
    )
    t = time.perf_counter()
    n = sum(len(b["frame_id"]) for b in loader)  # includes worker start-up, as a real epoch does
    return n / (time.perf_counter() - t)


def crops_per_s(store_path: Path, frames: list[Frame], noise: str, res: float) -> tuple[float, float]:
    """(warm-cache crops/s along the drive, cold crops/s at random poses) in one process,
    crop + validity mask as the loader computes them."""
    store = open_store(store_path, cache_mb=256)
    priors = get_noise_model(noise).draw(frames, 0)
    size = CROP_SIZE_M[noise]
    for p in priors[:20]:
        store.crop(*p, size, resolution_m=res)
    t = time.perf_counter()
    for p in priors:
        store.crop(*p, size, resolution_m=res)
        crop_valid(store, *p, size, res)
    warm = len(priors) / (time.perf_counter() - t)
    rng = np.random.default_rng(5)
    cold = 0.0
    poses = np.c_[rng.uniform(100, SIDE_M - 100, (60, 2)), rng.uniform(-np.pi, np.pi, 60)]
    fresh = open_store(store_path, cache_mb=8)  # small cache: mostly decoding chunks
    t = time.perf_counter()
    for p in poses:
        fresh.crop(*p, size, resolution_m=res)
    cold = len(poses) / (time.perf_counter() - t)
    return warm, cold


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cameras", type=int, default=1, choices=(1, 6))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--samples", type=int, default=64, help="samples per loader run")
    ap.add_argument("--map-resolution-m", type=float, default=None, help="loader crop resolution (default: store's)")
    ap.add_argument("--image-size", type=int, nargs=2, default=(224, 400), metavar=("H", "W"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    results: dict[str, object] = {
        "cameras": args.cameras,
        "image_size": list(args.image_size),
        "map_resolution_m": args.map_resolution_m,
        "store": f"{NUM_CLASSES} classes, {SIDE_M:.0f} m at {RES_M} m/px",
    }
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        store = city_store(root / "city.zarr")
        frames = drive_frames(max(args.samples, 200), args.cameras)
        for noise in ("fine", "reloc"):
            set_dir = make_set(root, store, frames, noise)
            for res in (RES_M, 0.5):
                runs_c = [crops_per_s(store, frames, noise, res) for _ in range(args.repeats)]
                warm, cold = statistics.median(w for w, _ in runs_c), statistics.median(c for _, c in runs_c)
                results[f"{noise}_crops_per_s_warm_{res}m"], results[f"{noise}_crops_per_s_cold_{res}m"] = warm, cold
                print(
                    f"{noise:5} crop+valid alone at {res} m/px: {warm:.0f} crops/s warm cache, "
                    f"{cold:.0f} crops/s cold cache",
                    flush=True,
                )
            for workers in (0, 1, 2):
                runs = [
                    samples_per_s(set_dir, workers, args.samples, tuple(args.image_size), args.map_resolution_m)
                    for _ in range(args.repeats)
                ]
                results[f"{noise}_samples_per_s_workers{workers}"] = statistics.median(runs)
                print(
                    f"{noise:5} workers={workers}: {statistics.median(runs):7.1f} samples/s "
                    f"(runs {', '.join(f'{r:.1f}' for r in runs)})",
                    flush=True,
                )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
