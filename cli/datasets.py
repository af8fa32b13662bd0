"""`uvilar datasets prepare NAME` (dispatched through :mod:`uvilar.datasets.adapters`), `datasets adapters`,
`datasets info SET`."""

from __future__ import annotations

import argparse
import json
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


_TYPES: dict[str, Any] = {"path": Path, "str": str, "int": int, "float": float}


def _add_adapter(psub: Any, name: str, adapter: Any) -> None:
    """The subcommand ``prepare NAME``: the adapter's own options, then the common ones."""
    from uvilar.datasets.adapters import LoadFailure

    if isinstance(adapter, LoadFailure):  # listed, and running it says why it does not load
        p = psub.add_parser(name, help=f"(does not load: {adapter.error})")
        _common(p)  # the common flags parse; running it says why the adapter does not load
        p.set_defaults(func=run_prepare, adapter_name=name)
        return
    p = psub.add_parser(name, help=adapter.summary)
    for opt in adapter.options:
        kw: dict[str, Any] = {"dest": opt.key, "help": opt.help, "required": opt.required}
        if opt.type == "flag":
            kw["action"] = "store_true"
            kw.pop("required")
        else:
            kw["type"] = _TYPES[opt.type]
            kw["action"] = "append" if opt.repeatable else "store"
            kw["default"] = None if opt.repeatable else opt.default
            if opt.metavar:
                kw["metavar"] = opt.metavar
        p.add_argument(opt.flag, **kw)
    _common(p)
    p.set_defaults(func=run_prepare, adapter_name=name)


def register(sub: Any) -> None:
    from uvilar.datasets.adapters import available

    p = sub.add_parser("datasets", help="prepare and inspect localization sample sets")
    dsub = p.add_subparsers(dest="datasets_command", metavar="SUBCOMMAND")
    prep = dsub.add_parser("prepare", help="write a sample set from a dataset and tile store(s)")
    psub = prep.add_subparsers(dest="source", metavar="SOURCE")
    for name, adapter in available().items():
        _add_adapter(psub, name, adapter)

    a = dsub.add_parser("adapters", help="the installed dataset adapters (prepare NAME)")
    a.add_argument("--json", action="store_true", help="print them as JSON")
    a.set_defaults(func=run_adapters)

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


def run_prepare(args: argparse.Namespace) -> int:
    """``datasets prepare NAME``: the adapter's options from ``args``, then :func:`prepare_with`."""
    from uvilar.datasets.adapters import get, prepare_with
    from uvilar.datasets.prepare import PrepareOptions

    adapter = get(args.adapter_name)
    stores = _stores(args.store)
    values = {o.key: getattr(args, o.key) for o in adapter.options}
    path, all_skipped = prepare_with(adapter, args.out, stores, values, PrepareOptions(**_prepare_kwargs(args)))
    rc = _report(path, all_skipped)
    for line in adapter.report(path):
        print(line)
    return rc


def run_adapters(args: argparse.Namespace) -> int:
    """``datasets adapters``: name, summary, extra and options of each installed adapter; load failures shown."""
    from uvilar.datasets.adapters import LoadFailure, available

    rows: list[dict[str, Any]] = []
    for name, ad in available().items():
        if isinstance(ad, LoadFailure):
            rows.append({"name": name, "target": ad.target, "error": ad.error})
        else:
            rows.append(
                {"name": name, "summary": ad.summary, "extra": ad.extra, "options": [o.flag for o in ad.options]}
            )
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    if not rows:
        print("no dataset adapters installed; reinstall uvilar (pip install -e .)")
        return 0
    for r in rows:
        if "error" in r:
            print(f"{r['name']:10} does not load ({short(r['target'])}): {short(r['error'])}")
        else:
            extra = f" [needs uvilar[{r['extra']}]]" if r["extra"] else ""
            print(f"{r['name']:10} {r['summary']}{extra}")
            print(f"{'':10} options: {' '.join(r['options']) or '-'}")
    return 0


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
