"""Sample sets on disk: frames + prior draws + the stores they refer to, versioned and atomic.

Layout (format ``uvilar-sample-set`` version 3, written as version 2 when no sample lacks ground
truth or has a recorded prior σ, so that older readers still read it; plain JSON, no pickle)::

    SET/
      manifest.json    format, format_version, created, uvilar_version, source, options,
                       noise {name, seed, params}, crop_size_m, search_radius_m,
                       search_yaw_deg, data_root, stores {key: {path, crs, resolution_m,
                       class_names}}, splits {name: count}, num_samples, num_with_gt,
                       skipped {total, by_reason}, odometry {name, seed, params,
                       sources} or null (version 2)
      samples.jsonl    one sample per line: {"frame": Frame.to_dict(), "prior_pose":
                       [x_m, y_m, yaw_rad], "prior_sigma": [sigma_m, sigma_yaw_rad] | null,
                       "split": str, "store": key, "odometry":
                       [dx_m, dy_m, dyaw_rad, dt_s] | null} — the motion since the
                       previous frame of the sequence in that frame's vehicle frame
                       (:mod:`uvilar.datasets.odometry`; null for a sequence's first frame)
      skipped.jsonl    one skipped frame per line: {"frame_id", "reason", "detail"}

Ground truth (version 3): a frame without it (a user's drive with only a GNSS log, see
:mod:`uvilar.datasets.custom`) is written with ``"vehicle_to_world": null`` and ``"pose":
null``; ``num_with_gt`` counts the samples that have it (``num_samples`` in a fully
annotated set, 0 in a GT-free one). Such samples' priors are the recorded ones (noise
``recorded``); ``prior_sigma`` is the recorded one-sigma error of the prior (per horizontal
axis in metres, heading in radians; an entry is null where the log gave none). A sample's
search region is :func:`search_region`: 3σ of its recorded σ, at least 1 m / 1° and at most
the set's ``search_radius_m`` / ``search_yaw_deg`` (the noise preset's bounds), which also
fix the crop; without a recorded σ it is the set's.

Paths: a store ``path`` is absolute as written; relative image paths are relative to
``data_root`` (absolute, written by the preparer); relative store paths and data roots
(hand-edited or written by other tools) are relative to ``SET/``. Both can be overridden when
reading (a relative override is relative to the current directory), so a set moves between
machines with its data. Floats are written with ``repr``
precision, so a set reads back bit-identical. Writing goes to a hidden sibling folder
that is renamed into place at the end: a reader never sees a half-written set.
Version 1 sets (no odometry) are read as sets whose samples have none; version 1 and 2
sets as sets whose every sample has ground truth and no recorded σ.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uvilar import __version__
from uvilar.datasets.frames import Camera, Frame, Skipped
from uvilar.datasets.output import (
    FORMAT,
    MANIFEST,
    check_parent,
    check_set_output,
    output_lock,
)
from uvilar.errors import UvilarError
from uvilar.io import move_into_place

FORMAT_VERSION = 3  # written only where needed: see write_sample_set
READABLE_VERSIONS = (1, 2, 3)
# what every readable version's manifest holds (read_manifest refuses one without them)
REQUIRED_MANIFEST_KEYS = ("num_samples", "stores", "noise", "crop_size_m", "search_radius_m", "search_yaw_deg")
SAMPLES = "samples.jsonl"
T = TypeVar("T")
SKIPPED = "skipped.jsonl"
# a recorded prior σ → the sample's search region (see the module docstring)
SIGMA_SEARCH_FACTOR = 3.0
MIN_SEARCH_RADIUS_M = 1.0
MIN_SEARCH_YAW_DEG = 1.0


@dataclass(frozen=True, eq=False)
class Sample:
    """A frame, its prior pose (x_m, y_m, yaw_rad) in the store CRS, its split and store key, its
    odometry (dx_m, dy_m, dyaw_rad, dt_s) since the previous frame of its sequence (None: the
    first frame, or a set without odometry), and the recorded σ of its prior (sigma_m per
    horizontal axis, sigma_yaw_rad; NaN where not recorded; None: a drawn prior)."""

    frame: Frame
    prior_pose: NDArray[np.float64]
    split: str
    store: str
    odometry: NDArray[np.float64] | None = None
    prior_sigma: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        p = np.asarray(self.prior_pose, dtype=np.float64)
        if p.shape != (3,):
            raise ValueError(f"prior_pose must be (x_m, y_m, yaw_rad), got shape {p.shape}")
        object.__setattr__(self, "prior_pose", p)
        if self.odometry is not None:
            o = np.asarray(self.odometry, dtype=np.float64)
            if o.shape != (4,) or not np.all(np.isfinite(o)) or not o[3] > 0:
                raise ValueError(f"odometry must be finite (dx_m, dy_m, dyaw_rad, dt_s) with dt_s > 0, got {o.tolist()}")
            object.__setattr__(self, "odometry", o)
        if self.prior_sigma is not None:
            sg = np.asarray(self.prior_sigma, dtype=np.float64)
            if sg.shape != (2,) or np.any(sg < 0) or np.any(np.isinf(sg)):
                raise ValueError(f"prior_sigma must be (sigma_m, sigma_yaw_rad), each ≥ 0 or NaN, got {sg.tolist()}")
            object.__setattr__(self, "prior_sigma", sg)

    def to_dict(self) -> dict[str, Any]:
        sigma = None if self.prior_sigma is None else [None if np.isnan(v) else float(v) for v in self.prior_sigma]
        return {"frame": self.frame.to_dict(), "prior_pose": self.prior_pose.tolist(), "prior_sigma": sigma,
                "split": self.split, "store": self.store,
                "odometry": None if self.odometry is None else self.odometry.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Sample:
        odo, sigma = d.get("odometry"), d.get("prior_sigma")
        return cls(Frame.from_dict(d["frame"]), np.asarray(d["prior_pose"], dtype=np.float64),
                   str(d["split"]), str(d["store"]), None if odo is None else np.asarray(odo, dtype=np.float64),
                   None if sigma is None else np.array([np.nan if v is None else v for v in sigma], dtype=np.float64))


def search_region(prior_sigma: ArrayLike | None, radius_m: float, yaw_deg: float) -> tuple[float, float]:
    """A sample's search region (radius_m, yaw_deg) from its recorded prior σ (sigma_m, sigma_yaw_rad).

    3σ per DoF, at least 1 m / 1° (a log's σ of 0 would otherwise leave nothing to search) and at
    most the set's ``radius_m`` / ``yaw_deg``; the set's bound where σ is absent (None or NaN).
    """
    if prior_sigma is None:
        return float(radius_m), float(yaw_deg)
    sigma_m, sigma_rad = (float(v) for v in np.asarray(prior_sigma, dtype=np.float64))
    r = radius_m if np.isnan(sigma_m) else min(max(SIGMA_SEARCH_FACTOR * sigma_m, MIN_SEARCH_RADIUS_M), radius_m)
    y = yaw_deg if np.isnan(sigma_rad) else min(max(SIGMA_SEARCH_FACTOR * float(np.rad2deg(sigma_rad)),
                                                    MIN_SEARCH_YAW_DEG), yaw_deg)
    return float(r), float(y)


@dataclass(frozen=True)
class SampleSet:
    """A sample set read from disk. ``stores`` are resolved paths (or fsspec URL strings), ``data_root`` a path."""

    path: Path
    manifest: dict[str, Any]
    samples: list[Sample]
    skipped: list[Skipped]
    stores: dict[str, Path | str]
    data_root: Path | None
    splits: dict[str, int] = field(default_factory=dict)

    @property
    def crop_size_m(self) -> float:
        return float(self.manifest["crop_size_m"])

    @property
    def search_radius_m(self) -> float:
        return float(self.manifest["search_radius_m"])

    @property
    def search_yaw_deg(self) -> float:
        return float(self.manifest["search_yaw_deg"])

    @property
    def noise(self) -> dict[str, Any]:
        return dict(self.manifest["noise"])

    @property
    def num_with_gt(self) -> int:
        """How many samples have a ground-truth pose (all of a version 1 or 2 set)."""
        return int(self.manifest["num_with_gt"])

    @property
    def has_ground_truth(self) -> bool:
        """True when every sample has a ground-truth pose (what training and evaluation need)."""
        return self.num_with_gt == len(self.samples)

    @property
    def has_odometry(self) -> bool:
        """True when the set records odometry (format version 2 written with it)."""
        return self.manifest.get("odometry") is not None

    def image_path(self, camera: Camera) -> Path:
        p = Path(camera.image_path)
        if p.is_absolute() or self.data_root is None:
            return p
        return self.data_root / p

    def select(self, split: str | Sequence[str] | None) -> list[Sample]:
        """Samples of one split (or several); all when ``split`` is None."""
        if split is None:
            return list(self.samples)
        wanted = {split} if isinstance(split, str) else set(split)
        unknown = sorted(wanted - set(self.splits))
        if unknown:
            raise UvilarError(f"split(s) {unknown} not in sample set {self.path}; it has {sorted(self.splits)}")
        return [s for s in self.samples if s.split in wanted]


def skipped_summary(skipped: Iterable[Skipped]) -> dict[str, Any]:
    counts = Counter(s.reason for s in skipped)
    return {"total": sum(counts.values()), "by_reason": dict(sorted(counts.items()))}


def _relative_image_path(path: str, data_root: Path | None) -> str:
    if data_root is None:
        return path
    p = Path(path)
    if p.is_absolute():
        try:
            # abspath, not resolve: images are often symlinks into another tree
            return Path(os.path.abspath(p)).relative_to(data_root).as_posix()
        except ValueError:
            return path
    return path


def _with_relative_images(frame: Frame, data_root: Path | None) -> Frame:
    if data_root is None:
        return frame
    cams = tuple(
        Camera(c.name, _relative_image_path(c.image_path, data_root), c.intrinsics, c.cam_to_vehicle,
               c.width_px, c.height_px, c.timestamp_s)
        for c in frame.cameras
    )
    return replace(frame, cameras=cams)


def _is_url(path: str | Path) -> bool:
    from uvilar.maps.store import is_url

    return bool(is_url(path))


def _image_on_disk(path: str, data_root: str | Path | None) -> Path:
    p = Path(path)
    return p if p.is_absolute() or data_root is None else Path(data_root) / p


def _no_samples(out: Path, skipped: Sequence[Skipped]) -> str:
    """The one-line error of a set without samples: why the frames were skipped, and the fix."""
    if not skipped:
        return (f"no samples to write to {out}: no frame matched; check the input and its filters "
                "(--scene, --split, --drive, --split-file)")
    s = skipped_summary(skipped)
    reasons = ", ".join(f"{k} {v}" for k, v in s["by_reason"].items())
    first = skipped[0]
    return (f"no samples to write to {out}: all {s['total']} frames were skipped ({reasons}; e.g. {first.frame_id}: "
            f"{first.detail or first.reason}); fix those frames' input and run again")


def _store_record(path: str | Path) -> dict[str, Any]:
    """A store's manifest record; an fsspec URL (``s3://…``, ``file://…``) is kept as written."""
    from uvilar.maps.store import is_url, read_metadata

    where: str | Path = path if is_url(path) else Path(path).resolve()
    meta = read_metadata(where)
    return {"path": str(where), "crs": meta.crs, "resolution_m": meta.grid.resolution_m,
            "class_names": meta.class_names}


def write_sample_set(
    set_dir: str | Path,
    samples: Sequence[Sample],
    *,
    stores: Mapping[str, str | Path],
    noise: Mapping[str, Any],
    crop_size_m: float,
    search_radius_m: float,
    search_yaw_deg: float,
    source: Mapping[str, Any] | None = None,
    options: Mapping[str, Any] | None = None,
    skipped: Sequence[Skipped] = (),
    data_root: str | Path | None = None,
    overwrite: bool = False,
    odometry: Mapping[str, Any] | None = None,
    inputs: Sequence[str | Path] = (),
) -> Path:
    """Write a sample set atomically; returns its path.

    ``samples``: any frames + priors (datasets, the simulator); ``stores``: store key →
    tile-store path (every ``Sample.store`` must be a key); ``noise``: ``{"name", "seed",
    "params"}`` describing how the priors were drawn; ``data_root``: absolute image paths
    under it are written relative to it; ``odometry``: how the samples' odometry was made
    (:func:`uvilar.datasets.odometry.odometry_record`), None when they carry none. Existing sets
    are replaced only with ``overwrite``, and only when ``set_dir`` is a sample set that holds none
    of the stores, ``data_root``, the images or ``inputs`` (:func:`uvilar.datasets.output.check_set_output`).
    Relative image paths are taken as relative to ``data_root`` (absolute ones under it are written
    relative to it).
    """
    out = check_parent(set_dir, "--out")
    with output_lock(out):
        return _write_locked(out, samples, stores=stores, noise=noise, crop_size_m=crop_size_m,
                             search_radius_m=search_radius_m, search_yaw_deg=search_yaw_deg, source=source,
                             options=options, skipped=skipped, data_root=data_root, overwrite=overwrite,
                             odometry=odometry, inputs=inputs)


def _write_locked(
    out: Path,
    samples: Sequence[Sample],
    *,
    stores: Mapping[str, str | Path],
    noise: Mapping[str, Any],
    crop_size_m: float,
    search_radius_m: float,
    search_yaw_deg: float,
    source: Mapping[str, Any] | None,
    options: Mapping[str, Any] | None,
    skipped: Sequence[Skipped],
    data_root: str | Path | None,
    overwrite: bool,
    odometry: Mapping[str, Any] | None,
    inputs: Sequence[str | Path],
) -> Path:
    """:func:`write_sample_set` under its output lock."""
    out = check_set_output(out, overwrite=overwrite, inputs=[
        *(p for p in stores.values() if not _is_url(p)), *([] if data_root is None else [data_root]), *inputs,
        *(_image_on_disk(c.image_path, data_root) for s in samples for c in s.frame.cameras)],
        stores=[p for p in stores.values() if not _is_url(p)])
    if not samples:
        raise UvilarError(_no_samples(out, skipped))
    missing = sorted({s.store for s in samples} - set(stores))
    if missing:
        raise UvilarError(f"samples refer to store key(s) {missing} that are not in stores {sorted(stores)}")
    ids = Counter(s.frame.frame_id for s in samples)
    dupes = [k for k, n in ids.items() if n > 1]
    if dupes:
        raise UvilarError(f"duplicate frame ids in the sample set, e.g. {dupes[:3]}; frame ids must be unique")
    for key in ("name", "seed", "params"):
        if key not in noise:
            raise ValueError(f"noise record needs {key!r}, got {dict(noise)}")
    root = None if data_root is None else Path(os.path.abspath(data_root))
    splits = dict(sorted(Counter(s.split for s in samples).items()))
    # the lowest version that describes the set: uvilar versions that read only 1 and 2 still read
    # fully annotated sets, and refuse (rather than misread) ones with GT-free samples or recorded σ
    needs_3 = any(not s.frame.has_gt or s.prior_sigma is not None for s in samples)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION if needs_3 else 2,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "uvilar_version": __version__,
        "source": dict(source or {}),
        "options": dict(options or {}),
        "noise": {"name": str(noise["name"]), "seed": noise["seed"], "params": dict(noise["params"])},
        "crop_size_m": float(crop_size_m),
        "search_radius_m": float(search_radius_m),
        "search_yaw_deg": float(search_yaw_deg),
        "data_root": None if root is None else str(root),
        "stores": {k: _store_record(p) for k, p in sorted(stores.items())},
        "splits": splits,
        "num_samples": len(samples),
        "num_with_gt": sum(s.frame.has_gt for s in samples),
        "skipped": skipped_summary(skipped),
        "odometry": None if odometry is None else dict(odometry),
    }
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        with open(tmp / SAMPLES, "w") as f:
            for s in samples:
                rec = replace(s, frame=_with_relative_images(s.frame, root))
                f.write(json.dumps(rec.to_dict(), allow_nan=False) + "\n")
        with open(tmp / SKIPPED, "w") as f:
            for k in skipped:
                f.write(json.dumps(k.to_dict()) + "\n")
        # the manifest last: a folder without one is never taken for a set
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, allow_nan=False) + "\n")
        move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _read_records(path: Path, parse: Callable[[dict[str, Any]], T]) -> list[T]:
    """``parse`` of each line of a set's JSONL file; a UvilarError naming the file, the line and the
    fix when the file is missing or a line is damaged (a set is never read half-right)."""
    out = []
    try:
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if line.strip():
                    try:
                        out.append(parse(json.loads(line)))
                    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as e:
                        why = " ".join(f"{type(e).__name__}: {e}".split())[:200]
                        raise UvilarError(f"{path} line {n} is not a valid record ({why}); the set is damaged: "
                                          "prepare it again (`uvilar datasets prepare … --overwrite`)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UvilarError(f"cannot read {path} ({e}); the set is incomplete or damaged: prepare it again") from None
    return out


def read_manifest(set_dir: str | Path) -> dict[str, Any]:
    p = Path(set_dir)
    mf = p / MANIFEST
    if not mf.is_file():
        raise UvilarError(f"{p} is not a sample set (no {MANIFEST}); make one with `uvilar datasets prepare`")
    try:
        manifest: dict[str, Any] = json.loads(mf.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UvilarError(f"{mf} is not valid JSON ({e}); prepare the set again") from e
    if not isinstance(manifest, dict):
        raise UvilarError(f"{mf} is not a sample-set manifest (a JSON {type(manifest).__name__}); prepare the set again")
    if manifest.get("format") != FORMAT:
        raise UvilarError(f"{p} is not a uvilar sample set (format {manifest.get('format')!r})")
    if manifest.get("format_version") not in READABLE_VERSIONS:
        raise UvilarError(
            f"{p} has sample-set format version {manifest.get('format_version')}, this uvilar reads "
            f"versions {list(READABLE_VERSIONS)}; prepare it again with `uvilar datasets prepare`"
        )
    lacking = [k for k in REQUIRED_MANIFEST_KEYS if k not in manifest]
    if lacking or not isinstance(manifest["stores"], dict) or \
            not all(isinstance(v, dict) and "path" in v for v in manifest["stores"].values()):
        raise UvilarError(f"{mf} lacks {', '.join(lacking) or 'store paths'}; the set is damaged: prepare it again")
    manifest.setdefault("odometry", None)  # version 1: no odometry
    manifest.setdefault("num_with_gt", manifest.get("num_samples"))  # versions 1, 2: every sample has ground truth
    return manifest


def read_sample_set(
    set_dir: str | Path,
    stores: Mapping[str, str | Path] | None = None,
    data_root: str | Path | None = None,
) -> SampleSet:
    """Read a sample set. ``stores`` / ``data_root`` override the recorded paths."""
    p = Path(set_dir)
    manifest = read_manifest(p)
    samples = _read_records(p / SAMPLES, Sample.from_dict)
    skipped = _read_records(p / SKIPPED, Skipped.from_dict) if (p / SKIPPED).exists() else []
    if len(samples) != manifest["num_samples"]:
        raise UvilarError(f"{p} lists {manifest['num_samples']} samples but {SAMPLES} holds {len(samples)}; prepare it again")
    from uvilar.maps.store import is_url

    resolved: dict[str, Path | str] = {}
    for key, rec in manifest["stores"].items():
        override = bool(stores and key in stores)
        given = stores[key] if stores and key in stores else rec["path"]
        if is_url(given):  # an fsspec URL: opened by zarr as it is
            resolved[key] = str(given)
            continue
        # a path given now is relative to the current directory; one recorded in the set to the set
        resolved[key] = Path(os.path.abspath(given)) if override else _recorded(p, given)
    if data_root is not None:
        root: Path | None = Path(os.path.abspath(data_root))
    else:
        root = None if manifest.get("data_root") is None else _recorded(p, manifest["data_root"])
    return SampleSet(p, manifest, samples, skipped, resolved, root, dict(manifest.get("splits", {})))


def _recorded(set_dir: Path, path: str | Path) -> Path:
    """A path recorded in a set's manifest: absolute as written, or (hand-edited) relative to the set."""
    sp = Path(path)
    return sp if sp.is_absolute() else (set_dir / sp).resolve()


def poses_array(samples: Sequence[Sample], which: str) -> NDArray[np.float64]:
    """[N, 3] ground-truth (``which="gt"``) or prior (``"prior"``) poses of samples; ``"gt"`` raises a
    UvilarError for samples without ground truth."""
    rows: list[ArrayLike] = [s.frame.pose if which == "gt" else s.prior_pose for s in samples]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)
