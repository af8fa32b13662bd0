"""``uvilar datasets simulate``: simulated drives with rendered images → a sample set.

Per drive ``d`` (every random draw comes from ``default_rng([seed, d])``, so a drive is
the same whatever the number of drives): plan a route on the store's road graph
(:mod:`uvilar.sim.roads`), build the drive's world — the map with elements missing,
displaced and extra (:mod:`uvilar.sim.world`) — place parked and moving vehicles and
pedestrians, and render every camera of the rig (:mod:`uvilar.sim.camera`). Priors are
drawn by the same noise models as real datasets and the set is written by the same
writer (:func:`~uvilar.datasets.samples.write_sample_set`), so ``train``, ``infer`` and
``evaluate`` run on it unchanged. Images go to ``SET/images/<drive>/``; the set folder
appears only when complete.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from uvilar.config import parse_config
from uvilar.datasets.checks import check_number
from uvilar.datasets.frames import Camera, Frame
from uvilar.datasets.noise import crop_size_for, get_noise_model
from uvilar.datasets.odometry import OdometryNoise, odometry_record, sequence_odometry
from uvilar.datasets.output import check_set_output, output_lock
from uvilar.datasets.samples import Sample, write_sample_set
from uvilar.errors import UvilarError
from uvilar.geometry import pose_to_se3
from uvilar.io import move_into_place, sync_tree, write_image
from uvilar.maps.grid import Grid
from uvilar.maps.store import TileStore, is_url, open_store
from uvilar.sim.camera import Box, Photometric, render
from uvilar.sim.rigs import CameraSpec, get_rig
from uvilar.sim.roads import (
    Drive,
    DriveConfig,
    RoadGraph,
    centrelines_from_store,
    drive_along,
    plan_route,
    road_graph,
    road_half_width_probe,
)
from uvilar.sim.world import World, WorldConfig, build_world
from uvilar.system import usable_cpus

STORE_KEY = "default"


@dataclass(frozen=True)
class SimulateConfig:
    """Everything that determines a simulated set (recorded in its manifest)."""

    drives: int = 4
    frames_per_drive: int = 20
    rig: str = "kitti"
    seed: int = 0
    noise: str = "fine"
    noise_params: dict[str, float] = field(default_factory=dict)
    odometry_noise: dict[str, float] = field(default_factory=dict)  # OdometryNoise fields (wheel speed, gyro)
    crop_size_m: float | None = None
    split_fractions: dict[str, float] = field(default_factory=lambda: {"train": 0.8, "val": 0.1, "test": 0.1})
    image_scale: float | None = None
    jpeg_quality: int = 92
    vehicles_per_frame: float = 1.5  # moving traffic around the car (mean per frame)
    parked_per_100m: float = 4.0
    pedestrians_per_frame: float = 2.0
    drive: DriveConfig = field(default_factory=DriveConfig)
    world: WorldConfig = field(default_factory=WorldConfig)

    def __post_init__(self) -> None:
        if self.drives < 1 or self.frames_per_drive < 1:
            raise UvilarError(
                f"--drives and --frames-per-drive must be ≥ 1, got {self.drives}, {self.frames_per_drive}"
            )
        total = sum(self.split_fractions.values())
        if (
            not self.split_fractions
            or not all(np.isfinite(v) and v >= 0 for v in self.split_fractions.values())
            or not total > 0
        ):
            raise UvilarError(
                f"--split-fractions must be finite, non-negative numbers with a positive sum, got "
                f"{self.split_fractions}; write e.g. train=0.8,val=0.1,test=0.1"
            )
        OdometryNoise.from_dict(self.odometry_noise)  # bad sensor-noise parameters fail before any rendering
        check_number("--seed", self.seed, minimum=0, inclusive=True)
        if self.image_scale is not None:
            check_number("--image-scale", self.image_scale)
        noise = get_noise_model(self.noise, dict(self.noise_params))
        crop_size_for(self.noise, self.crop_size_m, noise.search_radius_m)  # 0, NaN, too small: refused now

    @property
    def crop_m(self) -> float:
        """The map crop side of the set: ``crop_size_m``, or the noise preset's."""
        return crop_size_for(
            self.noise, self.crop_size_m, get_noise_model(self.noise, dict(self.noise_params)).search_radius_m
        )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> SimulateConfig:
        """From a plain dict (e.g. a manifest's record); ``drive`` / ``world`` may be mappings."""
        return parse_config(cls, d, "simulate", "option")


def parse_split_fractions(text: str) -> dict[str, float]:
    """``train=0.8,val=0.1,test=0.1`` → dict (fractions of drives)."""
    out: dict[str, float] = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise UvilarError(f"bad --split-fractions item {item!r}; write e.g. train=0.8,val=0.1,test=0.1")
    return out


def split_of_drives(n: int, fractions: dict[str, float]) -> list[str]:
    """Splits for drives 0..n-1: counts by largest remainder, each non-zero split gets ≥ 1 drive
    when there are enough drives; in the order given (so ``test`` drives come last)."""
    names = list(fractions)
    total = sum(fractions.values())
    raw = np.array([fractions[k] / total * n for k in names])
    counts = np.floor(raw).astype(int)
    for k in np.argsort(-(raw - counts))[: n - counts.sum()]:
        counts[k] += 1
    for k in range(len(names)):  # a requested split never ends up empty while another has spare drives
        if fractions[names[k]] > 0 and counts[k] == 0 and counts.max() > 1:
            counts[int(counts.argmax())] -= 1
            counts[k] = 1
    return [name for name, c in zip(names, counts, strict=True) for _ in range(c)]


def _colour(rng: np.random.Generator, lo: float, hi: float) -> tuple[int, int, int]:
    r, g, b = (int(v) for v in rng.uniform(lo, hi, 3))
    return r, g, b


def _clutter(pose: NDArray[np.float64], rng: np.random.Generator, cfg: SimulateConfig) -> list[Box]:
    """Moving vehicles ahead / oncoming and pedestrians beside the road, in the frame of ``pose``."""
    boxes: list[Box] = []
    c, s = np.cos(pose[2]), np.sin(pose[2])

    def place(fwd: float, left: float, yaw: float, size: tuple[float, float, float], rgb: tuple[int, int, int]) -> None:
        boxes.append(Box(pose[0] + c * fwd - s * left, pose[1] + s * fwd + c * left, pose[2] + yaw, *size, rgb))

    for _ in range(rng.poisson(cfg.vehicles_per_frame)):
        oncoming = rng.random() < 0.5
        colour = _colour(rng, 20, 230)
        place(
            rng.uniform(8.0, 45.0),
            rng.uniform(2.5, 4.0) if oncoming else rng.uniform(-0.3, 0.3),
            np.pi if oncoming else 0.0,
            (4.4, 1.8, 1.5),
            colour,
        )
    for _ in range(rng.poisson(cfg.pedestrians_per_frame)):
        side = rng.choice([-1.0, 1.0])
        colour = _colour(rng, 20, 200)
        place(rng.uniform(4.0, 30.0), side * rng.uniform(4.5, 8.0), 0.0, (0.5, 0.5, 1.75), colour)
    return boxes


def _parked(path: NDArray[np.float64], rng: np.random.Generator, cfg: SimulateConfig) -> list[Box]:
    """Parked cars along the kerb on the right of the driven path (float64[Q, 2])."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    length = float(seg.sum())
    n = rng.poisson(cfg.parked_per_100m * length / 100.0)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    boxes = []
    for at in rng.uniform(0, length, n):
        k = min(int(np.searchsorted(s, at)), len(path) - 2)
        d = path[k + 1] - path[k]
        yaw = float(np.arctan2(d[1], d[0]))
        right = np.array([np.sin(yaw), -np.cos(yaw)])
        x, y = path[k] + right * rng.uniform(2.3, 3.0)
        colour = _colour(rng, 20, 230)
        boxes.append(Box(float(x), float(y), yaw, 4.4, 1.8, 1.5, colour))
    return boxes


def _wb(rng: np.random.Generator) -> tuple[float, float, float]:
    r, g, b = (float(v) for v in rng.uniform(0.93, 1.07, 3))
    return r, g, b


def _photometric(rng: np.random.Generator, base_gain: float) -> Photometric:
    return Photometric(
        gain=base_gain * float(np.exp(rng.normal(0, 0.1))),
        white_balance=_wb(rng),
        gamma=float(rng.uniform(0.85, 1.15)),
        blur_sigma_px=float(rng.uniform(0.0, 0.9)),
        motion_blur_px=int(rng.choice([0, 0, 0, 3, 5])),
        noise_sigma=float(rng.uniform(1.5, 6.0)),
        vignette=float(rng.uniform(0.0, 0.35)),
    )


def render_frame(
    world: World,
    pose: NDArray[np.float64],
    rig: tuple[CameraSpec, ...],
    boxes: list[Box],
    rng: np.random.Generator,
    base_gain: float = 1.0,
) -> list[NDArray[np.uint8]]:
    """Images uint8[H, W, 3] RGB of every camera of ``rig`` at ``pose`` (x_m, y_m, yaw_rad)."""
    v2w = pose_to_se3(pose)
    return [
        render(
            world,
            v2w @ cam.cam_to_vehicle,
            cam.intrinsics,
            cam.width_px,
            cam.height_px,
            boxes,
            _photometric(rng, base_gain),
            rng,
        )
        for cam in rig
    ]


def _inner_bounds(store: TileStore, margin_m: float) -> tuple[float, float, float, float]:
    x0, y0, x1, y1 = store.grid.bounds_m
    return (x0 + margin_m, y0 + margin_m, x1 - margin_m, y1 - margin_m)


def built_up_weights(store: TileStore, graph: RoadGraph, radius_m: float = 60.0) -> NDArray[np.float64]:
    """Per edge: 0.02 + the building density within ``radius_m`` of its midpoint (from the
    store's 8×-reduced overview), so drives start where there is a city to see."""
    from uvilar.maps.store import OVERVIEW_FACTOR

    if "building" not in store.class_names:
        return np.ones(len(graph.edges))
    try:
        ov = np.asarray(store.overview()[store.class_index("building")], np.float32) / 255.0
    except UvilarError:
        raise
    except Exception as e:  # zarr's codecs raise their own types (a crc32c mismatch, a truncated shard)
        raise UvilarError(
            f"cannot read the overview of store {store.uri} ({type(e).__name__}: {' '.join(str(e).split())}); "
            "the store is "
            "damaged: rebuild it with `uvilar maps build --force`"
        ) from None
    res = store.resolution_m * OVERVIEW_FACTOR
    k = max(1, int(2 * radius_m / res))
    density = cv2.blur(ov, (k, k))
    mid = np.array([e[len(e) // 2] for e in graph.edges])
    overview = Grid(store.grid.origin_x_m, store.grid.origin_y_m, res, ov.shape[1], ov.shape[0])
    col, row = overview.cell_index(mid[:, 0], mid[:, 1])
    return 0.02 + density[np.clip(row, 0, ov.shape[0] - 1), np.clip(col, 0, ov.shape[1] - 1)]


def plan_drive(
    store: TileStore,
    graph: RoadGraph,
    weights: NDArray[np.float64] | None,
    cfg: SimulateConfig,
    rng: np.random.Generator,
) -> Drive:
    """A drive's route and poses (the first draws of the drive's ``rng``): lateral offsets
    across the carriageway as wide as the store's ``road`` raster shows it."""
    need_m = cfg.frames_per_drive / cfg.drive.fps * cfg.drive.cruise_speed_mps[1] * 1.2 + 40.0
    route = plan_route(graph, rng, need_m, _inner_bounds(store, cfg.world.margin_m + 10.0), weights)
    return drive_along(route, rng, cfg.drive, cfg.frames_per_drive, road_half_width_probe(store))


def _simulate_drive(job: tuple[Any, ...]) -> list[Frame]:
    """Route, world, clutter and images of drive ``d`` → its frames (images under ``staging``)."""
    d, store_path, graph, weights, cfg, calib_root, staging, final = job
    store = open_store(store_path)
    rig = get_rig(cfg.rig, calib_root, cfg.image_scale)
    rng = np.random.default_rng([cfg.seed, d])
    drive = plan_drive(store, graph, weights, cfg, rng)
    world = build_world(store, drive.poses, rng, cfg.world)
    parked = _parked(drive.path, rng, cfg)
    base_gain = float(rng.uniform(0.75, 1.25))
    name = f"drive_{d:04d}"
    (staging / "images" / name).mkdir(parents=True, exist_ok=True)
    frames = []
    for k, pose in enumerate(drive.poses):
        images = render_frame(world, pose, rig, parked + _clutter(pose, rng, cfg), rng, base_gain)
        cams = []
        for cam, img in zip(rig, images, strict=True):
            rel = f"images/{name}/{k:05d}_{cam.name}.jpg"
            write_image(
                staging / rel,
                cv2.cvtColor(img, cv2.COLOR_RGB2BGR),  # any path's bytes: not via OpenCV
                params=[cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality],
            )
            cams.append(
                Camera(
                    cam.name,
                    str(final / rel),
                    cam.intrinsics,
                    cam.cam_to_vehicle,
                    cam.width_px,
                    cam.height_px,
                    float(drive.timestamps_s[k]),
                )
            )
        frames.append(
            Frame(
                f"sim/{name}/{k:05d}",
                "sim",
                tuple(cams),
                pose_to_se3(pose),
                float(drive.timestamps_s[k]),
                name,
                STORE_KEY,
                {"drive": d, "speed_mps": float(drive.speeds_mps[k]), "world_changes": world.changes},
            )
        )
    return frames


def simulate(
    store_path: str | Path,
    out: str | Path,
    cfg: SimulateConfig,
    *,
    calib_root: str | Path | None = None,
    osm_path: str | Path | None = None,
    overwrite: bool = False,
    quiet: bool = False,
    graph: RoadGraph | None = None,
    workers: int | None = 1,
) -> Path:
    """Simulate ``cfg.drives`` drives over the store and write the sample set ``out``; returns its path.

    ``calib_root``: read the rig from the original calibration files in this folder instead of
    the packaged numbers (:mod:`uvilar.sim.rigs`). ``workers``: drives rendered in parallel
    processes (never more than there are drives); 1 (the default) renders in this process, None
    uses every CPU this process may use (:func:`uvilar.system.usable_cpus`, the CLI's default).
    The set is the same for any count.
    """
    workers = usable_cpus() if workers is None else workers
    if workers < 1:
        raise UvilarError(f"--workers must be ≥ 1, got {workers}")
    store_path = Path(os.path.abspath(store_path)) if not is_url(store_path) else store_path
    osm_path = None if osm_path is None else Path(os.path.abspath(osm_path))
    calib_root = None if calib_root is None else Path(os.path.abspath(calib_root))
    out = check_set_output(
        out,
        overwrite=overwrite,
        inputs=[p for p in (store_path, osm_path, calib_root) if p is not None and not is_url(p)],
        stores=[] if is_url(store_path) else [store_path],
    )
    with output_lock(out):  # a second writer of the same --out fails now
        store = open_store(store_path)
        rig = get_rig(cfg.rig, calib_root, cfg.image_scale)
        noise = get_noise_model(cfg.noise, dict(cfg.noise_params))
        if graph is None:
            graph = road_graph(centrelines_from_store(store_path, osm_path), _inner_bounds(store, 20.0))
        weights = built_up_weights(store, graph)
        splits = split_of_drives(cfg.drives, cfg.split_fractions)
        staging = out.parent / f".{out.name}.images-{os.getpid()}"
        tmp_set = out.parent / f".{out.name}.set-{os.getpid()}"
        if staging.exists():
            shutil.rmtree(staging)
        try:
            (staging / "images").mkdir(parents=True)
        except OSError as e:
            raise UvilarError(f"cannot write beside --out {out} ({e.strerror}: {staging}); choose another --out") from e
        split_of = {
            f"sim/drive_{d:04d}/{k:05d}": splits[d] for d in range(cfg.drives) for k in range(cfg.frames_per_drive)
        }
        jobs = [(d, store_path, graph, weights, cfg, calib_root, staging, out.absolute()) for d in range(cfg.drives)]
        frames: list[Frame] = []
        bar = tqdm(total=cfg.drives * cfg.frames_per_drive, unit="frame", disable=quiet, desc="simulate")
        try:
            if workers > 1 and cfg.drives > 1:
                from concurrent.futures.process import BrokenProcessPool

                from uvilar.workers import process_pool

                # drives are independent and seeded by index: the pool changes speed, never content;
                # a worker that dies (killed, out of memory) breaks the pool instead of hanging it
                died = (
                    f"a simulate worker process died (killed, or out of memory) while rendering "
                    f"{out}; nothing was written: rerun, with fewer --workers if memory is "
                    "short"
                )
                try:
                    with process_pool(min(workers, cfg.drives), died) as pool:
                        for drive_frames in pool.map(_simulate_drive, jobs):
                            frames.extend(drive_frames)
                            bar.update(len(drive_frames))
                except BrokenProcessPool:
                    raise UvilarError(died) from None
            else:
                for job in jobs:
                    drive_frames = _simulate_drive(job)
                    frames.extend(drive_frames)
                    bar.update(len(drive_frames))
            bar.close()
            priors = noise.draw(frames, cfg.seed)
            # wheel speed and yaw rate of the true motion, with the seeded sensor errors, integrated per interval
            odo_noise = OdometryNoise.from_dict(cfg.odometry_noise)
            odometry, odo_sources = sequence_odometry(frames, odo_noise, cfg.seed)
            samples = [
                Sample(f, p, split_of[f.frame_id], STORE_KEY, o)
                for f, p, o in zip(frames, priors, odometry, strict=True)
            ]
            crop = cfg.crop_m
            options = asdict(cfg)
            options.update(
                store=str(Path(store_path).resolve()),
                calib_root=None if calib_root is None else str(Path(calib_root).resolve()),
                cameras=[c.name for c in rig],
            )
            write_sample_set(
                tmp_set,
                samples,
                stores={STORE_KEY: store_path},
                noise={"name": noise.name, "seed": cfg.seed, "params": noise.params()},
                crop_size_m=crop,
                search_radius_m=noise.search_radius_m,
                search_yaw_deg=noise.search_yaw_deg,
                source={"kind": "sim", "rig": cfg.rig, "store": str(Path(store_path).resolve())},
                options=options,
                data_root=out.absolute(),
                overwrite=True,
                odometry=odometry_record(odo_noise, cfg.seed, odo_sources),
            )
            (staging / "images").rename(tmp_set / "images")
            sync_tree(tmp_set)  # the moved images' folder entries too, before the set takes its name
            move_into_place(tmp_set, out)
        finally:
            bar.close()
            shutil.rmtree(staging, ignore_errors=True)
            if tmp_set.exists():
                shutil.rmtree(tmp_set, ignore_errors=True)
        return out
