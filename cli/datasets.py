"""`uvilar datasets prepare {nuscenes,kitti,custom}` and `uvilar datasets info SET`."""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from uvilar.errors import UsageError, UvilarError
from uvilar.io import short


def _stores(items: Sequence[str]) -> dict[str, str]:
    """``--store PATH`` (the default store) / ``--store KEY=PATH`` (per location) → dict."""
    from uvilar.datasets.prepare import DEFAULT_STORE

    out: dict[str, str] = {}
    for item in items:
        key, sep, path = item.partition("=")
        if not sep or Path(item).exists():
            key, path = DEFAULT_STORE, item
        if key in out:
            raise UsageError(f"--store {key!r} given twice")
        out[key] = path
    if not out:
        raise UsageError("pass at least one --store PATH (or --store LOCATION=PATH)")
    return out


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, help="sample set folder to write")
    p.add_argument(
        "--store",
        action="append",
        default=[],
        metavar="[KEY=]PATH",
        help="tile store; KEY=PATH per location (nuScenes location, KITTI date), repeatable",
    )
    p.add_argument("--noise", default="fine", help="noise model: fine, reloc, gaussian, drift (default fine)")
    p.add_argument(
        "--noise-param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a noise-model parameter, repeatable",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument(
        "--odometry-param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="odometry noise where it is derived from ground-truth poses (speed_scale_sd, "
        "speed_sd_mps, yaw_rate_bias_sd_rps, yaw_rate_sd_rps), repeatable",
    )
    p.add_argument(
        "--crop-size-m", type=float, default=None, help="map crop side (default 120 for fine, 128 otherwise)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing set")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def register(sub: Any) -> None:
    p = sub.add_parser("datasets", help="prepare and inspect localization sample sets")
    dsub = p.add_subparsers(dest="datasets_command", metavar="SUBCOMMAND")
    prep = dsub.add_parser("prepare", help="write a sample set from a dataset and tile store(s)")
    psub = prep.add_subparsers(dest="source", metavar="SOURCE")

    n = psub.add_parser("nuscenes", help="nuScenes keyframes (real devkit tables)")
    n.add_argument("--dataroot", required=True, type=Path)
    n.add_argument("--version", default="v1.0-mini")
    n.add_argument("--cameras", default="CAM_FRONT", help="comma-separated channels or 'all'")
    n.add_argument("--split", action="append", default=None, help="official split(s) to keep, repeatable")
    n.add_argument("--scene", action="append", default=None, help="scene name(s) to keep, repeatable")
    _common(n)
    n.set_defaults(func=run_nuscenes)

    k = psub.add_parser("kitti", help="KITTI raw drives (OXTS + camera 2)")
    k.add_argument("--root", required=True, type=Path, help="folder holding the <date>/ folders")
    k.add_argument("--drive", action="append", default=None, help="drive folder name(s), repeatable")
    k.add_argument(
        "--split-file",
        type=Path,
        default=None,
        help="OrienterNet / Shi et al. split file; its shifts become the priors",
    )
    k.add_argument("--split-name", default=None, help="split name recorded (default: split file stem or 'all')")
    k.add_argument("--max-shift-m", type=float, default=20.0, help="split-file shift scale (default 20)")
    k.add_argument("--max-yaw-deg", type=float, default=10.0, help="split-file theta scale (default 10)")
    k.add_argument("--step", type=int, default=1, help="keep every n-th frame (default 1)")
    _common(k)
    k.set_defaults(func=run_kitti)

    c = psub.add_parser("custom", help="your own data: a CSV/JSON table (see uvilar.datasets.custom)")
    c.add_argument("--table", required=True, type=Path)
    c.add_argument("--split-name", default="all")
    c.add_argument(
        "--data-root",
        type=Path,
        default=None,
        metavar="DIR",
        help="the folder every image of the table lies in (default: the table's folder); images outside it are refused",
    )
    _common(c)
    c.set_defaults(func=run_custom)

    i = dsub.add_parser("info", help="counts, splits, noise model and a trajectory plot of a set")
    i.add_argument("set", type=Path)
    i.add_argument("--plot", type=Path, default=None, help="write the trajectory plot here (PNG)")
    i.add_argument("--json", action="store_true", help="print the manifest summary as JSON")
    i.add_argument(
        "--data-root",
        type=Path,
        default=None,
        metavar="DIR",
        help="the folder the set's image paths are relative to (a set moved to another machine); "
        "images outside it are refused",
    )
    i.set_defaults(func=run_info)
    from .simulate import register as register_simulate

    register_simulate(dsub)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
    prep.set_defaults(func=lambda a: (prep.print_help(), 2)[1])


def _prepare_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    from uvilar.datasets.noise import parse_params
    from uvilar.datasets.odometry import OdometryNoise

    return {
        "noise": args.noise,
        "noise_params": parse_params(args.noise_param),
        "seed": args.seed,
        "crop_size_m": args.crop_size_m,
        "overwrite": args.overwrite,
        "quiet": args.quiet,
        "odometry_noise": OdometryNoise.from_dict(parse_params(args.odometry_param)),
    }


def _report(path: Path, skipped: Sequence[Any]) -> int:
    from uvilar.datasets.samples import read_manifest, skipped_summary

    m = read_manifest(path)
    s = skipped_summary(skipped)
    print(
        f"wrote {path}: {m['num_samples']} samples from {m['num_samples'] + s['total']} frames; "
        f"splits {m['splits']}; noise {m['noise']['name']}"
    )
    if s["total"]:
        print(
            f"skipped {s['total']} frames: "
            + ", ".join(f"{k} {v}" for k, v in s["by_reason"].items())
            + f" (details in {path / 'skipped.jsonl'})"
        )
    return 0


def _check_out(args: argparse.Namespace, stores: dict[str, str], *inputs: Path | None) -> None:
    """Refuse a bad --out before reading anything (prepare_sample_set checks it again with the images)."""
    from uvilar.datasets.output import check_set_output
    from uvilar.maps.store import is_url

    local = [p for p in stores.values() if not is_url(p)]
    check_set_output(args.out, overwrite=args.overwrite, inputs=[*local, *(p for p in inputs if p)], stores=local)


def _absolute(path: Path | None) -> Path | None:
    """A path given on the command line, resolved once against the current directory."""
    return None if path is None else Path(os.path.abspath(path))


def run_nuscenes(args: argparse.Namespace) -> int:
    from uvilar.datasets.nuscenes import nuscenes_frames
    from uvilar.datasets.prepare import PrepareOptions, nuscenes_to_store, prepare_sample_set

    stores = _stores(args.store)
    args.dataroot = _absolute(args.dataroot)
    _check_out(args, stores, args.dataroot)
    read = nuscenes_frames(args.dataroot, args.version, cameras=args.cameras, splits=args.split, scenes=args.scene)
    options = {
        "dataroot": str(args.dataroot),
        "version": args.version,
        "cameras": args.cameras,
        "splits": args.split,
        "scenes": args.scene,
        "reference_sensor": "LIDAR_TOP",
    }
    path, all_skipped = prepare_sample_set(
        args.out,
        read,
        stores,
        PrepareOptions(
            to_store=nuscenes_to_store,
            source={"kind": "nuscenes", "version": args.version},
            source_options=options,
            data_root=args.dataroot,
            **_prepare_kwargs(args),
        ),
    )
    return _report(path, all_skipped)


def run_kitti(args: argparse.Namespace) -> int:
    from uvilar.datasets.kitti import kitti_frames, split_file_crop_size_m, split_file_priors
    from uvilar.datasets.prepare import PrepareOptions, prepare_sample_set, shared_crs

    stores = _stores(args.store)
    args.root, args.split_file = _absolute(args.root), _absolute(args.split_file)
    _check_out(args, stores, args.root, args.split_file)
    read = kitti_frames(
        args.root,
        shared_crs(stores, "KITTI"),
        drives=args.drive,
        split_file=args.split_file,
        max_shift_m=args.max_shift_m,
        max_yaw_deg=args.max_yaw_deg,
        step=args.step,
    )
    split_name = args.split_name or (args.split_file.stem if args.split_file else "all")
    fixed = None
    if read.priors is not None:
        fixed = split_file_priors(read.priors, args.split_file, args.max_shift_m, args.max_yaw_deg)
    options = {
        "root": str(args.root),
        "drives": args.drive,
        "split_file": None if args.split_file is None else str(args.split_file),
        "step": args.step,
        "camera": "image_02",
    }
    kwargs = _prepare_kwargs(args)
    if fixed is not None and kwargs["crop_size_m"] is None:
        kwargs["crop_size_m"] = split_file_crop_size_m(fixed)
    path, all_skipped = prepare_sample_set(
        args.out,
        read,
        stores,
        PrepareOptions(
            split=split_name,
            fixed_priors=fixed,
            source={"kind": "kitti"},
            source_options=options,
            data_root=args.root,
            extra_inputs=[args.split_file] if args.split_file else [],
            **kwargs,
        ),
    )
    return _report(path, all_skipped)


def run_custom(args: argparse.Namespace) -> int:
    from uvilar.datasets.custom import custom_frames, recorded_priors
    from uvilar.datasets.noise import parse_params
    from uvilar.datasets.prepare import PrepareOptions, prepare_sample_set, shared_crs

    stores = _stores(args.store)
    args.table = _absolute(args.table)
    root = _absolute(args.data_root) or args.table.parent
    if not root.is_dir():
        raise UvilarError(f"--data-root {args.data_root} is not a folder; pass the folder the table's images lie in")
    _check_out(args, stores, root, args.table)
    table = custom_frames(args.table, shared_crs(stores, "custom-data"), data_root=root)
    # a GNSS log: its priors, bounded by the --noise preset's search region
    fixed = recorded_priors(table, args.table, args.noise, parse_params(args.noise_param))
    path, all_skipped = prepare_sample_set(
        args.out,
        table,
        stores,
        PrepareOptions(
            split=args.split_name,
            fixed_priors=fixed,
            source={"kind": "custom", "table": str(args.table)},
            source_options={"table": str(args.table)},
            data_root=root,
            extra_inputs=[args.table],
            **_prepare_kwargs(args),
        ),
    )
    rc = _report(path, all_skipped)
    if fixed is not None:
        _report_recorded(path)
    return rc


def _report_recorded(path: Path) -> None:
    """How the recorded priors' σ set the search regions, and how many frames have ground truth."""
    from uvilar.datasets.custom import recorded_prior_summary

    s = recorded_prior_summary(path)
    r, y = s.search_radius_m, s.search_yaw_deg
    print(
        f"priors: recorded (GNSS log) for all {s.num_samples} samples, {s.with_sigma} with a σ; search region "
        f"{s.sigma_search_factor:g}σ within ±{r:g} m / ±{y:g}° (the {s.bounds_from!r} "
        "preset)"
        + (
            f"; {s.cut_to_bounds} frames' 3σ is wider and was cut to it (a wider preset: --noise reloc)"
            if s.cut_to_bounds
            else ""
        )
    )
    if s.num_with_gt != s.num_samples:
        print(
            f"ground truth: {s.num_with_gt} of {s.num_samples} samples (`uvilar infer` predicts all; "
            "`uvilar evaluate` scores only those with ground truth; training needs it for every sample)"
        )


def run_info(args: argparse.Namespace) -> int:
    from uvilar.datasets.plot import plot_sample_set
    from uvilar.datasets.samples import ALLOW_REMOTE_ENV, read_sample_set, remote_stores_allowed

    if args.plot is not None:  # before the work: a plot path that cannot be written
        from uvilar.datasets.output import check_parent

        if check_parent(args.plot, "--plot").is_dir():
            raise UvilarError(f"--plot {args.plot} is a folder; pass the path of a PNG file to write")
    if args.data_root is not None and not Path(args.data_root).is_dir():
        raise UvilarError(f"--data-root {args.data_root} is not a folder; pass the folder the set's images lie in")
    ss = read_sample_set(args.set, data_root=args.data_root, allow_remote=True)  # info opens no remote store
    if args.plot is not None:  # never onto the set, its images or its stores
        from uvilar.datasets.output import check_file_output

        check_file_output(
            args.plot,
            "--plot",
            [
                ("the sample set", ss.path),
                ("the set's data root", ss.image_root),
                *((f"store {k!r}", v) for k, v in ss.stores.items() if isinstance(v, Path)),
            ],
        )
    m = ss.manifest
    summary = {
        "path": str(ss.path),
        "source": m["source"],
        "num_samples": m["num_samples"],
        "num_with_gt": ss.num_with_gt,
        "splits": m["splits"],
        "noise": m["noise"],
        "crop_size_m": m["crop_size_m"],
        "search_radius_m": m["search_radius_m"],
        "search_yaw_deg": m["search_yaw_deg"],
        "stores": {k: v["path"] for k, v in m["stores"].items()},
        "store_locations": {k: "local" if isinstance(v, Path) else "remote" for k, v in ss.stores.items()},
        "cameras_per_frame": sorted({len(s.frame.cameras) for s in ss.samples}),
        "sequences": len({s.frame.sequence for s in ss.samples}),
        "skipped": m["skipped"],
        "created": m["created"],
    }
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"sample set {ss.path} (format v{m['format_version']}, created {m['created']})")
        print(f"  source      {m['source']}")
        print(f"  samples     {m['num_samples']} in {summary['sequences']} sequences; splits {m['splits']}")
        print(f"  cameras     {summary['cameras_per_frame']} per frame")
        if not ss.has_ground_truth:
            print(f"  ground truth {ss.num_with_gt} of {m['num_samples']} samples (the others: inference only)")
        print(f"  noise       {m['noise']['name']} seed {m['noise']['seed']} {m['noise']['params']}")
        print(f"  crop        {m['crop_size_m']} m; search ±{m['search_radius_m']:.3g} m, ±{m['search_yaw_deg']:.3g}°")
        for k, v in m["stores"].items():
            where = summary["store_locations"].get(k, "local")
            if where == "remote" and not remote_stores_allowed():
                where = f"remote (not opened: set {ALLOW_REMOTE_ENV}=1 to use it)"
            print(
                f"  store {k!r:10} {where} {short(ss.stores.get(k, v['path']), 300)} "
                f"({short(v.get('resolution_m'))} m/px, {len(v.get('class_names') or ())} classes)"
            )
        sk = m["skipped"]
        print(
            f"  skipped     {sk['total']}"
            + (": " + ", ".join(f"{r} {c}" for r, c in sk["by_reason"].items()) if sk["total"] else "")
        )
    if args.plot is not None:
        out = plot_sample_set(ss, args.plot)
        print(f"plot written to {out}")
    return 0
