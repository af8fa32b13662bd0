"""`uvilar calibrate`: fit a model's σ calibration on validation frames (argument parsing only; the
work is in uvilar.calibration)."""

from __future__ import annotations

import argparse

from uvilar.errors import UsageError

from .model import data_location_args, device_arg, model_source, model_source_args, parse_store_args, whole_number


def calibration_arg(p: argparse.ArgumentParser) -> None:
    """``--calibration FILE|auto|none`` for the commands that run a model (infer, evaluate, track)."""
    p.add_argument(
        "--calibration",
        default="auto",
        metavar="FILE|auto|none",
        help="σ calibration from `uvilar calibrate`, applied to the model's σ (refused if fitted for another "
        "model); auto (default): CKPT.calibration.json beside the checkpoint when there is one; none: the raw σ",
    )


def cmd_calibrate(args: argparse.Namespace) -> int:
    from uvilar.calibration import calibrate_predictions, format_calibration, run_calibration

    if args.pred is not None:
        if args.checkpoint or args.model or args.runtime:
            raise UsageError("give either --pred PRED or --checkpoint / --model with --data, not both")
        path, cal = calibrate_predictions(args.pred, args.out, data=args.data)
        print(f"σ calibration on {cal.num_frames} frames of split {cal.split!r} (coverage within 1σ / 2σ):")
        print(format_calibration(cal))
        print(f"written: {path} (apply it with --calibration {path} in infer, evaluate and track)")
        return 0
    if args.data is None:
        raise UsageError("give --data SET (validation drives with ground truth), or --pred PRED")
    checkpoint, model, runtime = model_source(args)
    path, cal = run_calibration(
        checkpoint,
        args.data,
        args.split,
        args.out,
        device=device_arg(args.device),
        batch_size=args.batch_size,
        quiet=args.quiet,
        stores=parse_store_args(args.store),
        data_root=args.data_root,
        runtime=runtime,
        model_path=model,
    )
    print(f"σ calibration on {cal.num_frames} frames of split {args.split!r} (coverage within 1σ / 2σ):")
    print(format_calibration(cal))
    print(f"written: {path} (apply it with --calibration {path} in infer, evaluate and track)")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    ca = sub.add_parser(
        "calibrate",
        help="fit a model's σ calibration (per-DoF scale and floor) on validation frames",
        description="Predict the frames of a validation split, fit per DoF (x, y, yaw of the crop frame) a "
        "scale and an additive floor of σ so that 68 %% / 95 %% of the errors lie within 1σ / 2σ, and write "
        "them as a small JSON beside the checkpoint (CKPT.calibration.json) or to --out; the checkpoint is "
        "not changed. Also fitted: the lag-1 autocorrelation and the echo gain of the errors, which "
        "`uvilar track --correlation inflate|echo|split-intersect` uses.",
    )
    model_source_args(ca)
    ca.add_argument("--data", help="sample set with ground truth (validation drives)")
    ca.add_argument(
        "--pred",
        metavar="PRED",
        help="fit on an existing uncalibrated `uvilar infer` folder of the validation split instead of predicting "
        "(its recorded model; --data: where its set is now)",
    )
    ca.add_argument("--split", default="val", help="split to fit on (default val; never the test split)")
    ca.add_argument(
        "--out",
        metavar="FILE",
        help="calibration JSON to write (default CKPT.calibration.json beside the checkpoint; required for "
        "release:NAME, which is read-only package data)",
    )
    ca.add_argument("--batch-size", type=whole_number(1), default=4)
    ca.add_argument("--device", default="cpu")
    data_location_args(ca)
    ca.add_argument("-q", "--quiet", action="store_true")
    ca.set_defaults(func=cmd_calibrate)
