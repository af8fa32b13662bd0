"""`uvilar track`: closed-loop sequential localization (argument parsing only; the work is in uvilar.tracking)."""

from __future__ import annotations

import argparse
import math

from uvilar.errors import UsageError

from .calibrate import calibration_arg
from .model import (
    data_location_args,
    device_arg,
    model_set_arg,
    model_source,
    model_source_args,
    parse_store_args,
    whole_number,
)


def _fixed_sigma(text: str) -> tuple[float, float, float]:
    try:
        x, y, yaw_deg = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--fixed-sigma {text!r}; write X_M,Y_M,YAW_DEG, e.g. 0.5,0.5,1.0") from None
    return x, y, math.radians(yaw_deg)


def _sigma_scale(text: str) -> tuple[float, float, float]:
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--sigma-scale {text!r}; write X,Y,YAW factors, e.g. 0.3,0.3,1.2") from None
    return x, y, yaw


def _rho(text: str) -> tuple[float, float, float]:
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--rho {text!r}; write X,Y,YAW lag-1 autocorrelations in [0, 1), e.g. 0.5,0.3,0.4") from None
    return x, y, yaw


def _gate(text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        raise UsageError(f"--gate {text!r}; give a probability between 0 and 1, e.g. 0.999, or none") from None
    if not 0 < p < 1:  # NaN too
        raise UsageError(f"--gate {text}; give a probability between 0 and 1, e.g. 0.999, or none")
    return p


def cmd_track(args: argparse.Namespace) -> int:
    from uvilar.metrics import format_tracking, tracking_summary
    from uvilar.tracking.run import TrackConfig, run_tracking

    device = device_arg(args.device)
    gate = None if args.gate.lower() in ("none", "off", "0") else _gate(args.gate)
    cfg = TrackConfig(
        mode=args.mode,
        loop=args.loop,
        fixed_sigma=_fixed_sigma(args.fixed_sigma),
        gate_p=gate,
        sigma_scale=_sigma_scale(args.sigma_scale),
        gnss=args.gnss,
        correlation=args.correlation,
        rho=None if args.rho is None else _rho(args.rho),
        lost_after=args.lost_after,
        relocalize=not args.no_relocalize,
        start=args.start,
        odometry_errors=args.odometry_states,
    )
    checkpoint, model, runtime = model_source(args)
    out = run_tracking(
        checkpoint,
        args.data,
        args.split,
        args.out,
        cfg,
        device=device,
        force=args.force,
        quiet=args.quiet,
        figures=args.figures,
        stores=parse_store_args(args.store),
        data_root=args.data_root,
        model_overrides=args.set,
        runtime=runtime,
        model_path=model,
        calibration=args.calibration,
        reloc_checkpoint=args.reloc_checkpoint,
        max_drives=args.drives,
        max_frames=args.frames,
    )
    from uvilar.engine.infer import read_predictions

    meta, all_rows = read_predictions(out)
    cal = meta.get("calibration")
    print(f"σ calibration: {cal['path']}" if cal else "σ calibration: none (the model's own σ)")
    rows = [r for r in all_rows if r.get("has_gt", True) and r.get("gt_pose_world") is not None]
    if rows:
        print(format_tracking(tracking_summary(rows)))
        print(f"tracking run: {out} (score it with `uvilar evaluate {out}`)")
    else:
        print(
            f"tracking run: {out}; no frame has ground truth, so there is nothing to score "
            "(the filtered poses and σ are in predictions.jsonl)"
        )
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    tr = sub.add_parser(
        "track",
        help="sequential localization along drives: the model + odometry in an EKF",
        description="Track each drive of a split frame by frame: the filter predicts with the "
        "frame's odometry, the map crop is cut around that prediction (closed loop), "
        "the model's pose and σ update the filter.",
    )
    model_source_args(tr)
    tr.add_argument("--data", required=True, help="sample set with odometry (uvilar datasets simulate|prepare)")
    tr.add_argument("--split", default="test")
    tr.add_argument("--out", required=True, help="tracking run directory (the prediction format + tracking.json)")
    tr.add_argument(
        "--mode",
        choices=("sigma", "fixed", "none", "odometry"),
        default="sigma",
        help="measurement covariance: the model's σ, a fixed one (--fixed-sigma); none: no filter "
        "(per-frame poses); odometry: dead reckoning from the first prior (the model unused)",
    )
    tr.add_argument(
        "--loop",
        choices=("closed", "open"),
        default="closed",
        help="closed: crop around the filter's prediction; open: around the set's recorded prior",
    )
    tr.add_argument("--fixed-sigma", default="0.5,0.5,1.0", help="X_M,Y_M,YAW_DEG of --mode fixed (crop frame)")
    tr.add_argument(
        "--sigma-scale",
        default="1,1,1",
        help="X,Y,YAW factors on the model's σ in --mode sigma (a calibration, e.g. from validation drives)",
    )
    tr.add_argument("--gate", default="0.999", help="χ²(3) gate probability, or none")
    calibration_arg(tr)
    tr.add_argument(
        "--gnss",
        choices=("every-frame", "first-frame"),
        default="every-frame",
        help="every-frame (default): each frame's GNSS prior is a second measurement, with the noise of the "
        "set's record (drift: a bias state); first-frame: it only starts the filter",
    )
    tr.add_argument(
        "--correlation",
        choices=("independent", "inflate", "intersect", "echo", "echo-intersect", "split-intersect"),
        default="intersect",
        help="how correlated errors of consecutive measurements are fused: intersect (default: covariance "
        "intersection, consistent whatever the correlation), independent (as if there were none), inflate "
        "(variance × (1+ρ)/(1−ρ), ρ from the calibration or --rho), "
        "echo (the calibration's gain of the model's output on the true offset from its crop; a DoF the model "
        "does not see carries nothing), echo-intersect (echo, then covariance intersection of what is seen), "
        "split-intersect (split covariance intersection: a share max(|ρ|, 1 − echo gain) of each variance fused "
        "as possibly correlated, the rest as independent, a DoF the model does not see dropped; needs the "
        "calibration, else it is intersect)",
    )
    tr.add_argument("--rho", metavar="X,Y,YAW", help="lag-1 autocorrelations for --correlation inflate|split-intersect")
    tr.add_argument(
        "--odometry-states",
        action="store_true",
        help="estimate the odometry's speed scale error and gyro bias per drive (two more filter states, priors "
        "from the set's odometry record) instead of treating them as white noise",
    )
    tr.add_argument(
        "--lost-after",
        type=whole_number(1),
        default=3,
        help="the filter is lost after this many gated measurements in a row (or when its position σ "
        "exceeds the set's search radius); default 3",
    )
    tr.add_argument(
        "--no-relocalize", action="store_true", help="keep tracking when lost (default: restart at the GNSS fix)"
    )
    tr.add_argument(
        "--reloc-checkpoint",
        metavar="CKPT",
        help="a model for relocalizing (trained for reloc-sized priors): its pose from a crop around the "
        "GNSS fix restarts a lost filter",
    )
    tr.add_argument(
        "--start",
        choices=("gnss", "reloc"),
        default="gnss",
        help="gnss (default): start at the first GNSS prior; reloc: a seeded ±30 m / ±30° offset from the "
        "truth (a benchmark of lost and found)",
    )
    tr.add_argument("--drives", type=whole_number(1), help="track only the first N drives (by name)")
    tr.add_argument("--frames", type=whole_number(1), help="track only the first N frames of each drive")
    tr.add_argument("--figures", type=whole_number(0), default=6, help="plot the first N drives into OUT/figures/")
    tr.add_argument("--device", default="cpu")
    data_location_args(tr)
    model_set_arg(tr)
    tr.add_argument("--force", action="store_true", help="replace an existing OUT")
    tr.add_argument("-q", "--quiet", action="store_true")
    tr.set_defaults(func=cmd_track)
