"""`uvilar datasets simulate`: simulated drives with rendered images over a tile store."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from uvilar.system import usable_cpus


def register(dsub: Any) -> None:
    """Add ``simulate`` to the ``datasets`` subcommands."""
    s = dsub.add_parser("simulate", help="simulated drives with rendered camera images over a tile store")
    s.add_argument("--store", required=True, type=Path, help="tile store to drive through (OSM-built)")
    s.add_argument("--out", required=True, type=Path, help="sample set folder to write")
    s.add_argument("--drives", type=int, default=4, help="number of drives (default 4)")
    s.add_argument("--frames-per-drive", type=int, default=20, help="frames per drive (default 20)")
    s.add_argument("--fps", type=float, default=2.0, help="frames per second along a drive (default 2)")
    s.add_argument("--rig", default="kitti", help="camera rig: kitti (front camera) or nuscenes (six cameras)")
    s.add_argument(
        "--image-scale",
        type=float,
        default=None,
        help="render at this fraction of the sensor size (default 0.3 kitti, 0.16 nuscenes)",
    )
    s.add_argument("--noise", default="fine", help="prior noise model: fine, reloc, gaussian, drift (default fine)")
    s.add_argument(
        "--noise-param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a noise-model parameter, repeatable",
    )
    s.add_argument(
        "--odometry-param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="odometry noise (speed_scale_sd, speed_sd_mps, yaw_rate_bias_sd_rps, yaw_rate_sd_rps), repeatable",
    )
    s.add_argument("--seed", type=int, default=0, help="seed of routes, worlds, images and priors (default 0)")
    s.add_argument(
        "--split-fractions",
        default="train=0.8,val=0.1,test=0.1",
        help="fractions of drives per split, in order (default train=0.8,val=0.1,test=0.1)",
    )
    s.add_argument("--crop-size-m", type=float, default=None, help="map crop side (default 120 fine, 128 otherwise)")
    s.add_argument(
        "--osm", type=Path, default=None, help="OSM extract for road centrelines (default: the store's source)"
    )
    s.add_argument(
        "--calib-root",
        type=Path,
        default=None,
        metavar="DIR",
        help="read the rig from the original files DIR/kitti/2011_09_26/calib_*.txt or "
        "DIR/nuscenes/demo_sample.json (default: the calibration packaged with uvilar)",
    )
    s.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help=f"drives rendered in parallel processes (default: the {usable_cpus()} CPUs this process may use)",
    )
    s.add_argument("--overwrite", action="store_true", help="replace an existing set")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=run_simulate)


def run_simulate(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from uvilar.datasets.noise import parse_params
    from uvilar.datasets.samples import read_manifest
    from uvilar.errors import UsageError
    from uvilar.sim.simulate import SimulateConfig, parse_split_fractions, simulate

    if not (math.isfinite(args.fps) and args.fps > 0):
        raise UsageError(f"--fps must be a finite number > 0, got {args.fps}; pass e.g. --fps 2")
    base = SimulateConfig()
    cfg = SimulateConfig(
        drives=args.drives,
        frames_per_drive=args.frames_per_drive,
        rig=args.rig,
        seed=args.seed,
        noise=args.noise,
        noise_params=parse_params(args.noise_param),
        odometry_noise=parse_params(args.odometry_param),
        crop_size_m=args.crop_size_m,
        split_fractions=parse_split_fractions(args.split_fractions),
        image_scale=args.image_scale,
        drive=replace(base.drive, fps=args.fps),
    )
    path = simulate(
        args.store,
        args.out,
        cfg,
        calib_root=args.calib_root,
        osm_path=args.osm,
        overwrite=args.overwrite,
        quiet=args.quiet,
        workers=args.workers,
    )
    m = read_manifest(path)
    print(
        f"wrote {path}: {m['num_samples']} samples in {args.drives} drives; splits {m['splits']}; "
        f"noise {m['noise']['name']}; rig {args.rig}"
    )
    return 0
