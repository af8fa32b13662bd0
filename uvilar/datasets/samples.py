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

import io
import json
import os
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
from uvilar.io import open_input, parse_json, read_input_text, short
from uvilar.outputs import staged_dir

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
# the setting that lets a set's recorded URL stores be opened (see remote_stores_allowed)
ALLOW_REMOTE_ENV = "UVILAR_ALLOW_REMOTE_STORES"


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
                raise ValueError(
                    f"odometry must be finite (dx_m, dy_m, dyaw_rad, dt_s) with dt_s > 0, got {o.tolist()}"
                )
            object.__setattr__(self, "odometry", o)
        if self.prior_sigma is not None:
            sg = np.asarray(self.prior_sigma, dtype=np.float64)
            if sg.shape != (2,) or np.any(sg < 0) or np.any(np.isinf(sg)):
                raise ValueError(f"prior_sigma must be (sigma_m, sigma_yaw_rad), each ≥ 0 or NaN, got {sg.tolist()}")
            object.__setattr__(self, "prior_sigma", sg)

    def to_dict(self) -> dict[str, Any]:
        sigma = None if self.prior_sigma is None else [None if np.isnan(v) else float(v) for v in self.prior_sigma]
        return {
            "frame": self.frame.to_dict(),
            "prior_pose": self.prior_pose.tolist(),
            "prior_sigma": sigma,
            "split": self.split,
            "store": self.store,
            "odometry": None if self.odometry is None else self.odometry.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Sample:
        odo, sigma = d.get("odometry"), d.get("prior_sigma")
        return cls(
            Frame.from_dict(d["frame"]),
            np.asarray(d["prior_pose"], dtype=np.float64),
            str(d["split"]),
            str(d["store"]),
            None if odo is None else np.asarray(odo, dtype=np.float64),
            None if sigma is None else np.array([np.nan if v is None else v for v in sigma], dtype=np.float64),
        )


def search_region(prior_sigma: ArrayLike | None, radius_m: float, yaw_deg: float) -> tuple[float, float]:
    """A sample's search region (radius_m, yaw_deg) from its recorded prior σ (sigma_m, sigma_yaw_rad).

    3σ per DoF, at least 1 m / 1° (a log's σ of 0 would otherwise leave nothing to search) and at
    most the set's ``radius_m`` / ``yaw_deg``; the set's bound where σ is absent (None or NaN).
    """
    if prior_sigma is None:
        return float(radius_m), float(yaw_deg)
    sigma_m, sigma_rad = (float(v) for v in np.asarray(prior_sigma, dtype=np.float64))
    r = radius_m if np.isnan(sigma_m) else min(max(SIGMA_SEARCH_FACTOR * sigma_m, MIN_SEARCH_RADIUS_M), radius_m)
    y = (
        yaw_deg
        if np.isnan(sigma_rad)
        else min(max(SIGMA_SEARCH_FACTOR * float(np.rad2deg(sigma_rad)), MIN_SEARCH_YAW_DEG), yaw_deg)
    )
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

    @property
    def image_root(self) -> Path:
        """The folder every image of the set lies in: ``data_root``, or (none recorded) the set's folder."""
        return self.data_root if self.data_root is not None else Path(os.path.abspath(self.path))

    def image_path(self, camera: Camera) -> Path:
        """Where ``camera``'s image is: an absolute path as written, a relative one under :attr:`image_root`."""
        p = Path(camera.image_path)
        return p if p.is_absolute() else self.image_root / p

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
        Camera(
            c.name,
            _relative_image_path(c.image_path, data_root),
            c.intrinsics,
            c.cam_to_vehicle,
            c.width_px,
            c.height_px,
            c.timestamp_s,
        )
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
        return (
            f"no samples to write to {out}: no frame matched; check the input and its filters "
            "(--scene, --split, --drive, --split-file)"
        )
    s = skipped_summary(skipped)
    reasons = ", ".join(f"{k} {v}" for k, v in s["by_reason"].items())
    first = skipped[0]
    return (
        f"no samples to write to {out}: all {s['total']} frames were skipped ({reasons}; e.g. {short(first.frame_id)}: "
        f"{short(first.detail or first.reason)}); fix those frames' input and run again"
    )


def _store_record(path: str | Path) -> dict[str, Any]:
    """A store's manifest record; an fsspec URL (``s3://…``, ``file://…``) is kept as written."""
    from uvilar.maps.store import is_url, read_metadata

    where: str | Path = path if is_url(path) else Path(path).resolve()
    meta = read_metadata(where)
    return {
        "path": str(where),
        "crs": meta.crs,
        "resolution_m": meta.grid.resolution_m,
        "class_names": meta.class_names,
    }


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
        return _write_locked(
            out,
            samples,
            stores=stores,
            noise=noise,
            crop_size_m=crop_size_m,
            search_radius_m=search_radius_m,
            search_yaw_deg=search_yaw_deg,
            source=source,
            options=options,
            skipped=skipped,
            data_root=data_root,
            overwrite=overwrite,
            odometry=odometry,
            inputs=inputs,
        )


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
    out = check_set_output(
        out,
        overwrite=overwrite,
        inputs=[
            *(p for p in stores.values() if not _is_url(p)),
            *([] if data_root is None else [data_root]),
            *inputs,
            *(_image_on_disk(c.image_path, data_root) for s in samples for c in s.frame.cameras),
        ],
        stores=[p for p in stores.values() if not _is_url(p)],
    )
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
    root = effective_data_root(samples, data_root)
    if root is not None and too_broad_root(root):
        raise UvilarError(
            f"the images of {out} lie all over {root}; keep a dataset's images under one folder "
            "and give it as the data root (`datasets prepare custom --data-root DIR`)"
        )
    check_images_contained(
        samples,
        root or out,
        f"sample set {out}",
        "name the folder that holds them (`datasets prepare custom --data-root DIR`)",
    )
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
    # staged beside the set under a hidden name, fsynced and swapped in whole (uvilar.outputs.staged_dir)
    with staged_dir(out, staging=out.parent / f".{out.name}.tmp-{os.getpid()}") as tmp:
        with open(tmp / SAMPLES, "w") as f:
            for s in samples:
                rec = replace(s, frame=_with_relative_images(s.frame, root))
                f.write(json.dumps(rec.to_dict(), allow_nan=False) + "\n")
        with open(tmp / SKIPPED, "w") as f:
            for k in skipped:
                f.write(json.dumps(k.to_dict()) + "\n")
        # the manifest last: a folder without one is never taken for a set
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, allow_nan=False) + "\n")
    return out


def _read_records(path: Path, parse: Callable[[dict[str, Any]], T]) -> list[T]:
    """``parse`` of each line of a set's JSONL file; a UvilarError naming the file, the line and the
    fix when the file is missing or a line is damaged (a set is never read half-right)."""
    out = []
    try:
        raw = open_input(path, "jsonl", "sample-set file")
    except UvilarError as e:
        raise UvilarError(f"cannot read {path} ({e}); the set is incomplete or damaged: prepare it again") from None
    try:
        with io.TextIOWrapper(raw, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if line.strip():
                    try:
                        out.append(parse(parse_json(line, f"{path} line {n}")))
                    except (UvilarError, KeyError, TypeError, ValueError, AttributeError) as e:
                        why = short(f"{type(e).__name__}: {e}")
                        raise UvilarError(
                            f"{path} line {n} is not a valid record ({why}); the set is damaged: "
                            "prepare it again (`uvilar datasets prepare … --overwrite`)"
                        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise UvilarError(
            f"cannot read {path} ({short(e)}); the set is incomplete or damaged: prepare it again"
        ) from None
    return out


def read_manifest(set_dir: str | Path) -> dict[str, Any]:
    p = Path(set_dir)
    mf = p / MANIFEST
    if not mf.is_file():
        raise UvilarError(f"{p} is not a sample set (no {MANIFEST}); make one with `uvilar datasets prepare`")
    manifest: dict[str, Any] = parse_json(
        read_input_text(mf, "json", "sample-set manifest"), str(mf), "prepare the set again"
    )
    if not isinstance(manifest, dict):
        raise UvilarError(
            f"{mf} is not a sample-set manifest (a JSON {type(manifest).__name__}); prepare the set again"
        )
    if manifest.get("format") != FORMAT:
        raise UvilarError(f"{p} is not a uvilar sample set (format {short(manifest.get('format'))!r})")
    if manifest.get("format_version") not in READABLE_VERSIONS:
        raise UvilarError(
            f"{p} has sample-set format version {short(manifest.get('format_version'))}, this uvilar reads "
            f"versions {list(READABLE_VERSIONS)}; prepare it again with `uvilar datasets prepare`"
        )
    lacking = [k for k in REQUIRED_MANIFEST_KEYS if k not in manifest]
    if (
        lacking
        or not isinstance(manifest["stores"], dict)
        or not all(isinstance(v, dict) and "path" in v for v in manifest["stores"].values())
    ):
        raise UvilarError(f"{mf} lacks {', '.join(lacking) or 'store paths'}; the set is damaged: prepare it again")
    manifest.setdefault("odometry", None)  # version 1: no odometry
    manifest.setdefault("num_with_gt", manifest.get("num_samples"))  # versions 1, 2: every sample has ground truth
    return manifest


def remote_stores_allowed() -> bool:
    """Whether a store that a set's manifest records as a URL may be opened: only when the user says
    so (``UVILAR_ALLOW_REMOTE_STORES=1``); a shared set must not make uvilar send requests to a host."""
    return os.environ.get(ALLOW_REMOTE_ENV, "").strip().lower() in ("1", "true", "yes")


def contained(path: str | Path, root: Path) -> Path | None:
    """``path`` (absolute, or relative to ``root``) as an absolute path when it lies inside ``root``, else
    None. Lexical (``..`` collapsed, symbolic links not followed: images are often links into another tree)."""
    p = Path(os.path.normpath(Path(root) / path))
    r = Path(os.path.normpath(root))
    return p if p == r or p.is_relative_to(r) else None


# folders too broad to be a data root: a set recording one could name any file of the system
_SYSTEM_FOLDERS = (
    "/",
    "/bin",
    "/boot",
    "/dev",
    "/etc",
    "/lib",
    "/lib64",
    "/proc",
    "/root",
    "/run",
    "/sbin",
    "/sys",
    "/usr",
    "/var",
    "/home",
    "/tmp",
)


def too_broad_root(root: Path) -> bool:
    """Whether ``root`` is a file-system root, a system folder or the home folder itself (module docstring)."""
    r = Path(os.path.normpath(root))
    broad = {Path(f) for f in _SYSTEM_FOLDERS} | {Path(os.path.normpath(Path.home()))}
    return r == Path(r.anchor) or r in broad


def effective_data_root(samples: Sequence[Sample], data_root: str | Path | None) -> Path | None:
    """The data root a set is written with: ``data_root``; else, when every image path is absolute, the
    folder that holds them all (so that the set names no file outside a root); else None (relative
    paths are then relative to the set's folder)."""
    if data_root is not None:
        return Path(os.path.abspath(data_root))
    paths = [c.image_path for s in samples for c in s.frame.cameras]
    if not paths or not all(os.path.isabs(p) for p in paths):
        return None
    return Path(os.path.commonpath([os.path.dirname(os.path.normpath(p)) for p in paths]))


def check_images_contained(samples: Iterable[Sample], root: Path, where: str, fix: str) -> None:
    """A :class:`UvilarError` naming the first camera image of ``samples`` that is not inside ``root``
    (``../../etc/passwd``, an absolute path elsewhere) and ``fix`` (how to name another root)."""
    check_frames_contained((s.frame for s in samples), root, where, fix)


def check_frames_contained(frames: Iterable[Frame], root: Path, where: str, fix: str) -> None:
    """:func:`check_images_contained` of frames (an adapter's, before any image is read)."""
    for f in frames:
        for c in f.cameras:
            if contained(c.image_path, root) is None:
                raise UvilarError(
                    f"{where}: image {short(c.image_path)!r} of frame {short(f.frame_id)!r} lies "
                    f"outside the data root {short(root)}; uvilar reads no file outside it: put the "
                    f"images under it, or {fix}"
                )


def read_sample_set(
    set_dir: str | Path,
    stores: Mapping[str, str | Path] | None = None,
    data_root: str | Path | None = None,
    allow_remote: bool | None = None,
) -> SampleSet:
    """Read a sample set. ``stores`` / ``data_root`` override the recorded paths.

    Every image path must lie inside the data root (``data_root``, else the recorded one, else the
    set's folder); a store the manifest records as a URL is refused unless ``allow_remote`` (default:
    :func:`remote_stores_allowed`) or ``stores`` names its location. A :class:`UvilarError` otherwise.
    """
    p = Path(set_dir)
    manifest = read_manifest(p)
    samples = _read_records(p / SAMPLES, Sample.from_dict)
    skipped = _read_records(p / SKIPPED, Skipped.from_dict) if (p / SKIPPED).exists() else []
    if len(samples) != manifest["num_samples"]:
        raise UvilarError(
            f"{p} lists {manifest['num_samples']} samples but {SAMPLES} holds {len(samples)}; prepare it again"
        )
    from uvilar.maps.store import is_url

    remote_ok = remote_stores_allowed() if allow_remote is None else allow_remote
    resolved: dict[str, Path | str] = {}
    for key, rec in manifest["stores"].items():
        override = bool(stores and key in stores)
        given = stores[key] if stores and key in stores else rec["path"]
        if not isinstance(given, (str, Path)):
            raise UvilarError(
                f"{p / MANIFEST}: store {short(key)!r} has path {short(given)!r}, not a path; "
                "the set is damaged: prepare it again"
            )
        if is_url(given) or (not override and "://" in str(given)):
            if not override and not remote_ok:
                raise UvilarError(
                    f"store {short(key)!r} of sample set {p} is a URL ({short(given)}); uvilar opens "
                    f"remote stores only when asked: set {ALLOW_REMOTE_ENV}=1, or pass --store "
                    f"{short(key)}=PATH with a local copy"
                )
            resolved[key] = str(given)  # an fsspec URL: opened by zarr as it is
            continue
        # a path given now is relative to the current directory; one recorded in the set to the set
        resolved[key] = Path(os.path.abspath(given)) if override else _recorded(p, given)
    if data_root is not None:
        root: Path | None = Path(os.path.abspath(data_root))
    else:
        recorded = manifest.get("data_root")
        if recorded is not None and not isinstance(recorded, str):
            raise UvilarError(
                f"{p / MANIFEST}: data_root {short(recorded)!r} is not a path; the set is damaged: prepare it again"
            )
        root = None if recorded is None else _recorded(p, recorded)
    ss = SampleSet(p, manifest, samples, skipped, resolved, root, dict(manifest.get("splits", {})))
    if data_root is None and root is not None and too_broad_root(root):
        raise UvilarError(
            f"sample set {p} records the data root {short(root)}, a system folder, not a dataset's; "
            "pass --data-root DIR with the folder that holds its images"
        )
    check_images_contained(
        samples, ss.image_root, f"sample set {p}", "pass --data-root DIR with the folder that holds them"
    )
    return ss


def read_ground_truth(set_dir: str | Path, split: str | None = None) -> dict[str, NDArray[np.float64] | None]:
    """frame id → ground-truth pose (x_m, y_m, yaw_rad), None for a frame without it, of the samples of
    ``split`` (all when None) of the set at ``set_dir``: what evaluation scores against. Reads only the
    manifest and ``samples.jsonl`` (no image, no store)."""
    p = Path(set_dir)
    manifest = read_manifest(p)
    samples = _read_records(p / SAMPLES, Sample.from_dict)
    if len(samples) != manifest["num_samples"]:
        raise UvilarError(
            f"{p} lists {manifest['num_samples']} samples but {SAMPLES} holds {len(samples)}; prepare it again"
        )
    splits = sorted({s.split for s in samples})
    if split is not None and split not in splits:
        raise UvilarError(f"split {short(split)!r} not in sample set {p}; it has {splits}")
    return {
        s.frame.frame_id: s.frame.pose if s.frame.has_gt else None for s in samples if split is None or s.split == split
    }


def _recorded(set_dir: Path, path: str | Path) -> Path:
    """A path recorded in a set's manifest: absolute as written, or (hand-edited) relative to the set."""
    sp = Path(path)
    return sp if sp.is_absolute() else (set_dir / sp).resolve()


def poses_array(samples: Sequence[Sample], which: str) -> NDArray[np.float64]:
    """[N, 3] ground-truth (``which="gt"``) or prior (``"prior"``) poses of samples; ``"gt"`` raises a
    UvilarError for samples without ground truth."""
    rows: list[ArrayLike] = [s.frame.pose if which == "gt" else s.prior_pose for s in samples]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)
