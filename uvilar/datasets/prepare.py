"""Frames + tile stores + a noise model → a sample set on disk (``uvilar datasets prepare``).

The common tail of every adapter: drop frames with invalid poses, without a store for
their location, or whose ground truth lies outside their store's grid — each counted
with its reason — then draw priors (or take fixed ones, e.g. a KITTI split file's, or the
ones a GNSS log recorded) and write the set atomically with everything needed to reproduce it.

Frames without ground truth (``Frame.has_gt`` False: a user's drive with only a GNSS log)
need a fixed prior; it must lie inside the store. Their sequences get odometry only where
the adapter measured the rates (there is no motion to derive it from).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from uvilar.datasets.checks import camera_problem, check_number, image_problems
from uvilar.datasets.crs import reproject_se3
from uvilar.datasets.frames import AdapterFrames, Frame, Skipped, pose_problem
from uvilar.datasets.noise import crop_size_for, get_noise_model
from uvilar.datasets.odometry import (
    SPEED_KEY,
    YAW_RATE_KEY,
    OdometryNoise,
    odometry_record,
    sequence_odometry,
)
from uvilar.datasets.output import check_set_output, output_lock
from uvilar.datasets.samples import Sample, check_frames_contained, write_sample_set
from uvilar.errors import UsageError, UvilarError
from uvilar.maps.store import TileStore, is_url, open_store
from uvilar.system import usable_cpus

DEFAULT_STORE = "default"


@dataclass(frozen=True)
class FixedPriors:
    """Priors given per frame (not drawn): frame id → (x_m, y_m, yaw_rad), and their bounds.

    ``sigmas``: frame id → the recorded σ of its prior (sigma_m, sigma_yaw_rad; NaN where not
    recorded), kept per sample (:func:`uvilar.datasets.samples.search_region`); ``name`` is
    recorded as the noise model's (``fixed``: a split file's, ``recorded``: a GNSS log's).
    """

    priors: Mapping[str, NDArray[np.float64]]
    search_radius_m: float
    search_yaw_deg: float
    params: Mapping[str, Any] = field(default_factory=dict)  # recorded as the noise params
    sigmas: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    name: str = "fixed"


def open_stores(stores: Mapping[str, str | Path]) -> dict[str, TileStore]:
    if not stores:
        raise UvilarError("no tile store given; pass --store PATH (or --store LOCATION=PATH)")
    return {k: open_store(p) for k, p in stores.items()}


def shared_crs(stores: Mapping[str, str | Path], what: str) -> str:
    """The one CRS of ``stores`` (store key → path or URL), into which an adapter that reads
    world coordinates (KITTI's OXTS, a custom table's lat/lon) projects its frames. Stores in
    different CRSs are a UsageError naming them; ``what`` names the stores in it (``KITTI``)."""
    crs = {s.crs for s in open_stores(stores).values()}
    if len(crs) != 1:
        raise UsageError(f"{what} stores must share one CRS, got {sorted(crs)}")
    return crs.pop()


def store_key_for(frame: Frame, stores: Mapping[str, Any]) -> str | None:
    """The store of a frame: the one keyed by its location, else the single ``default``."""
    if frame.location in stores:
        return frame.location
    if DEFAULT_STORE in stores:
        return DEFAULT_STORE
    return None


def inside(store: TileStore, x_m: float, y_m: float) -> bool:
    """Whether (x_m, y_m) lies on ``store``: inside its grid and, for a corridor build (``maps build
    --around``), inside the blocks it built (:attr:`TileStore.coverage`)."""
    x0, y0, x1, y1 = store.grid.bounds_m
    if not (x0 <= x_m < x1 and y0 <= y_m < y1):
        return False
    return store.coverage is None or store.covers(x_m, y_m)


@dataclass(frozen=True, kw_only=True)
class PrepareOptions:
    """How :func:`prepare_sample_set` makes a set; the defaults are the CLI's.

    The priors and crops: ``noise`` / ``noise_params`` name the noise model that draws the priors
    (:mod:`uvilar.datasets.noise`), seeded by ``seed`` (which seeds ``odometry_noise`` too);
    ``fixed_priors`` replace its draws (required for frames without ground truth);
    ``crop_size_m`` None takes the noise model's default. The frames: ``split`` is the split of
    every frame whose adapter names none (:attr:`AdapterFrames.split_of`); ``to_store`` converts a
    frame into its store's CRS (:func:`nuscenes_to_store`). The record: ``source`` and
    ``source_options`` (the adapter's arguments) are written into the manifest as ``source`` and
    ``options``; ``data_root`` is where the image paths are written relative to. ``overwrite``,
    ``extra_inputs``: see :func:`prepare_sample_set`; ``quiet``: no progress bars.
    """

    noise: str = "fine"
    noise_params: Mapping[str, Any] = field(default_factory=dict)
    seed: int = 0
    crop_size_m: float | None = None
    fixed_priors: FixedPriors | None = None
    odometry_noise: OdometryNoise = field(default_factory=OdometryNoise)
    split: str = "all"
    to_store: Callable[[Frame, TileStore], Frame] | None = None
    source: Mapping[str, Any] | None = None
    source_options: Mapping[str, Any] | None = None
    data_root: str | Path | None = None
    extra_inputs: Sequence[str | Path] = ()
    overwrite: bool = False
    quiet: bool = False


def prepare_sample_set(
    out_dir: str | Path, read: AdapterFrames, stores: Mapping[str, str | Path], options: PrepareOptions | None = None
) -> tuple[Path, list[Skipped]]:
    """Filter the frames an adapter ``read``, draw priors and write the set into ``out_dir``; returns
    (path, all skipped frames: the adapter's and these).

    ``stores``: store key (a location, or ``default``) → path or URL. Every frame after the first
    of its sequence gets odometry (:mod:`uvilar.datasets.odometry`: measured rates in ``meta``
    where the adapter has them, else ground-truth motion with ``options.odometry_noise``).

    Before any work: ``out_dir`` is checked (:func:`uvilar.datasets.output.check_set_output`:
    ``options.overwrite`` replaces only a sample set, never one holding the stores,
    ``options.data_root``, an image or one of ``options.extra_inputs``, e.g. the table read), and
    so are the seed and crop size. Frames whose cameras are invalid or whose images do not decode
    are skipped (:mod:`uvilar.datasets.checks`).
    """
    opts = options or PrepareOptions()
    fixed = opts.fixed_priors
    inputs = [
        *stores.values(),
        *([] if opts.data_root is None else [opts.data_root]),
        *opts.extra_inputs,
        *(c.image_path for f in read.frames for c in f.cameras),
    ]
    out = check_set_output(
        out_dir,
        overwrite=opts.overwrite,
        inputs=[p for p in inputs if not is_url(p)],
        stores=[p for p in stores.values() if not is_url(p)],
    )
    check_number("--seed", opts.seed, minimum=0, inclusive=True)
    if opts.data_root is not None:  # before any image is read: a dataset's table names only its own files
        check_frames_contained(
            read.frames,
            Path(os.path.abspath(opts.data_root)),
            "the input",
            "name the folder that holds them (--root, --dataroot, --data-root)",
        )
    with output_lock(out):  # a second writer of the same --out fails now, not after the work
        opened = open_stores(stores)
        model = get_noise_model(opts.noise, dict(opts.noise_params))
        if fixed is not None:
            radius, yaw_deg = fixed.search_radius_m, fixed.search_yaw_deg
        else:
            radius, yaw_deg = model.search_radius_m, model.search_yaw_deg
        crop = crop_size_for(opts.noise, opts.crop_size_m, radius)
        all_skipped = list(read.skipped)
        kept = _decodable(_on_the_map(read.frames, opened, opts, all_skipped), all_skipped, opts.quiet)
        kept_frames = [f for f, _ in kept]
        sigmas: list[NDArray[np.float64] | None] = [None] * len(kept_frames)
        if fixed is not None:
            missing = [f.frame_id for f in kept_frames if f.frame_id not in fixed.priors]
            if missing:
                raise UvilarError(f"{len(missing)} frames have no fixed prior, e.g. {missing[0]}")
            priors = np.array([fixed.priors[f.frame_id] for f in kept_frames]).reshape(-1, 3)
            sigmas = [fixed.sigmas.get(f.frame_id) for f in kept_frames]
        else:
            priors = model.draw(kept_frames, opts.seed)
        odometry, odo_sources = _odometry(kept_frames, opts.odometry_noise, opts.seed)
        samples = [
            Sample(f, priors[i], read.split_of.get(f.frame_id, opts.split), key, odometry[i], sigmas[i])
            for i, (f, key) in enumerate(kept)
        ]
        noise_record: dict[str, Any]
        if fixed is not None:
            noise_record = {"name": fixed.name, "seed": None, "params": dict(fixed.params)}
        else:
            noise_record = {"name": model.name, "seed": int(opts.seed), "params": model.params()}
        path = write_sample_set(
            out,
            samples,
            stores={k: opened[k].path if opened[k].local else opened[k].uri for k in sorted({key for _, key in kept})},
            noise=noise_record,
            crop_size_m=crop,
            search_radius_m=radius,
            search_yaw_deg=yaw_deg,
            source=opts.source,
            options=opts.source_options,
            skipped=all_skipped,
            data_root=opts.data_root,
            overwrite=opts.overwrite,
            odometry=odometry_record(opts.odometry_noise, opts.seed, odo_sources),
            inputs=opts.extra_inputs,
        )
        return path, all_skipped


def _on_the_map(
    frames: Sequence[Frame], opened: Mapping[str, TileStore], opts: PrepareOptions, skipped: list[Skipped]
) -> list[tuple[Frame, str]]:
    """(frame in its store's CRS, store key) of the frames with a valid timestamp and pose whose
    ground truth (or, without one, fixed prior) lies on their store; the others are added to
    ``skipped`` (``invalid_timestamp``, ``invalid_pose``, ``no_store``, ``outside_map``)."""
    fixed = opts.fixed_priors
    kept: list[tuple[Frame, str]] = []
    for f in tqdm(frames, desc="frames", unit="frame", disable=opts.quiet):
        if not np.isfinite(f.timestamp_s):
            skipped.append(Skipped(f.frame_id, "invalid_timestamp", f"timestamp_s is not finite ({f.timestamp_s})"))
            continue
        if f.has_gt:
            problem = pose_problem(f.vehicle_to_world)
            if problem is not None:
                skipped.append(Skipped(f.frame_id, "invalid_pose", problem))
                continue
        elif fixed is None:
            raise UvilarError(
                f"frame {f.frame_id} has no ground truth and no recorded prior: a prior cannot be "
                "drawn without ground truth; give the table's prior_* columns (uvilar.datasets.custom)"
            )
        key = store_key_for(f, opened)
        if key is None:
            skipped.append(
                Skipped(f.frame_id, "no_store", f"no store for location {f.location!r}; stores: {sorted(opened)}")
            )
            continue
        if opts.to_store is not None and f.has_gt:
            f = opts.to_store(f, opened[key])
        # the ground truth must lie on the map; without one, the prior the model will search around
        where = f.pose if f.has_gt else (fixed.priors.get(f.frame_id) if fixed is not None else None)
        if where is None:  # neither: reported by the caller with the other frames that lack a prior
            kept.append((f, key))
            continue
        x, y, what = float(where[0]), float(where[1]), "pose" if f.has_gt else "prior"
        if not inside(opened[key], x, y):
            skipped.append(
                Skipped(
                    f.frame_id,
                    "outside_map",
                    f"{what} ({x:.1f}, {y:.1f}) is outside store {key!r} bounds "
                    f"{tuple(round(b, 1) for b in opened[key].grid.bounds_m)}",
                )
            )
            continue
        kept.append((f, key))
    return kept


def _decodable(kept: list[tuple[Frame, str]], skipped: list[Skipped], quiet: bool) -> list[tuple[Frame, str]]:
    """The frames whose cameras are valid and whose images decode; the others are added to
    ``skipped`` (``invalid_camera``, ``unreadable_image``), see :mod:`uvilar.datasets.checks`."""
    paths = sorted({c.image_path for f, _ in kept for c in f.cameras})
    problems = dict(zip(paths, image_problems(paths, workers=min(8, usable_cpus()), quiet=quiet), strict=True))
    out = []
    for f, key in kept:
        bad = next((p for c in f.cameras if (p := problems.get(c.image_path)) is not None), None)
        if bad is not None:
            skipped.append(Skipped(f.frame_id, "unreadable_image", bad))
            continue
        bad = next((p for c in f.cameras if (p := camera_problem(c)) is not None), None)
        if bad is not None:
            skipped.append(Skipped(f.frame_id, "invalid_camera", bad))
            continue
        out.append((f, key))
    return out


def _odometry(
    frames: Sequence[Frame], noise: OdometryNoise, seed: int
) -> tuple[list[NDArray[np.float64] | None], dict[str, int]]:
    """:func:`sequence_odometry` (not strict), except that a sequence with a frame without ground truth
    gets odometry only when every frame has finite measured rates (counted as source ``no_gt`` if not)."""
    by_seq: dict[str, list[int]] = {}
    for i, f in enumerate(frames):
        by_seq.setdefault(f.sequence, []).append(i)

    def measured(f: Frame) -> bool:
        try:
            return bool(np.isfinite(float(f.meta[SPEED_KEY])) and np.isfinite(float(f.meta[YAW_RATE_KEY])))
        except (KeyError, TypeError, ValueError):
            return False

    usable = {
        seq
        for seq, idx in by_seq.items()
        if all(frames[i].has_gt for i in idx) or all(measured(frames[i]) for i in idx)
    }
    keep = [i for i, f in enumerate(frames) if f.sequence in usable]
    odo, sources = sequence_odometry([frames[i] for i in keep], noise, seed, strict=False)
    out: list[NDArray[np.float64] | None] = [None] * len(frames)
    for i, o in zip(keep, odo, strict=True):
        out[i] = o
    without = sum(len(idx) > 1 for seq, idx in by_seq.items() if seq not in usable)
    if without:
        sources["no_gt"] = without
    return out, sources


def nuscenes_to_store(frame: Frame, store: TileStore) -> Frame:
    """Move a nuScenes frame from its location's map frame into ``store``'s CRS.

    Stores built from the nuScenes map expansion share the map frame (identity); other
    stores (e.g. OSM) are reached through the map frame's PROJ CRS when
    :mod:`uvilar.maps.nuscenes.crs` is available.
    """
    src = store.metadata.source
    if src.get("kind") == "nuscenes" and src.get("map_name", src.get("location", frame.location)) == frame.location:
        return frame
    try:
        from uvilar.maps.nuscenes.crs import map_crs
    except ImportError:
        raise UvilarError(
            f"store {store.path} is not a nuScenes map store of {frame.location!r} and this uvilar cannot "
            "convert nuScenes map frames to other CRSs; build the store from the nuScenes map expansion"
        ) from None
    pose = reproject_se3(frame.vehicle_to_world, map_crs(frame.location), store.crs)
    return Frame(
        frame.frame_id,
        frame.source,
        frame.cameras,
        pose,
        frame.timestamp_s,
        frame.sequence,
        frame.location,
        {**frame.meta, "reprojected_from": "nuscenes_map_frame"},
    )
