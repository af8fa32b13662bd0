"""`uvilar export`: a checkpoint to ONNX, optionally INT8 (argument parsing only; the work is in uvilar.deploy)."""

from __future__ import annotations

import argparse

from uvilar.errors import UsageError

from .model import data_location_args, parse_store_args, whole_number


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number; give metres > 0, e.g. 64") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text} is not > 0; give metres > 0, e.g. 64")
    return value


def cmd_export(args: argparse.Namespace) -> int:
    from uvilar.deploy.export import export_checkpoint

    if args.quantize is not None and args.calibration is None:
        raise UsageError(
            "--quantize int8 needs --calibration SET (frames of a sample set to calibrate the activation ranges on)"
        )
    if args.quantize is None and args.calibration is not None:
        raise UsageError("--calibration applies with --quantize int8")
    stores = parse_store_args(args.store)
    path, report = export_checkpoint(
        args.checkpoint,
        args.out,
        data=args.data,
        split=args.split,
        num_cameras=args.cameras,
        crop_m=args.crop_m,
        stores=stores,
        data_root=args.data_root,
        bev_cells=args.bev_cells,
    )
    meta = report["metadata"]
    print(
        f"exported: {path} ({meta['model_name']}, {meta['num_cameras']} camera(s), images "
        f"{meta['image_size'][0]}×{meta['image_size'][1]}, crop {meta['crop_px']} px at {meta['map_resolution_m']} m)"
    )
    cells = meta["bev_cells"]
    if cells["mode"] == "cameras":
        print(
            f"matching: the {cells['kept']} of {cells['of']} BEV cells the cameras of {cells['frames']} frame(s) see "
            f"(+{cells['margin_cells']} cell margin); frames whose cameras see others are refused"
        )
    diffs = ", ".join(f"{k} {v:.2e}" for k, v in report["parity"].items())
    print(f"onnxruntime vs PyTorch on the example frames, max |Δ|: {diffs}")
    if args.quantize == "int8":
        from uvilar.deploy.quantize import quantize_checkpoint_export

        qpath, qreport = quantize_checkpoint_export(
            path,
            args.calibration,
            split=args.calibration_split,
            frames=args.calibration_frames,
            stores=stores,
            data_root=args.data_root,
            scope=args.quantize_scope,
            method=args.calibration_method,
        )
        print(
            f"quantized: {qpath} (INT8 {', '.join(qreport['scope'])}; {qreport['quantized_nodes']} nodes, "
            f"calibrated on {qreport['frames']} frames of {args.calibration})"
        )
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    ex = sub.add_parser(
        "export",
        help="export a checkpoint's model to ONNX (onnxruntime, TensorRT), optionally INT8",
        description="Trace the model's inference (forward + predict; no losses, no training-only "
        "parts) into an ONNX graph: inputs the batch tensors, outputs pose_in_crop, "
        "sigma and uncertainty; dynamic batch, fixed cameras and sizes, recorded in "
        "the file's metadata. Needs pip install 'uvilar[onnx]'.",
    )
    ex.add_argument("--checkpoint", required=True, help="a .pt written by `uvilar train`")
    ex.add_argument("--out", required=True, help="the ONNX file to write (with --quantize also OUT's .int8.onnx)")
    ex.add_argument(
        "--data",
        help="a sample set (or synthetic:N[:CAMERAS]) whose frames fix the cameras and the "
        "crop size and are the tracing example (recommended)",
    )
    ex.add_argument("--split", default="val", help="split of --data for the example frames (default val)")
    ex.add_argument(
        "--cameras",
        type=whole_number(1),
        help="without --data: the number of cameras (default the data config's max_cameras, else 1)",
    )
    ex.add_argument("--crop-m", type=_positive, help="without --data: the map crop side in metres (default 64)")
    ex.add_argument(
        "--bev-cells",
        choices=("cameras", "all"),
        default="cameras",
        help="BEV cells the graph matches: those the cameras of --data's frames (else of the example) see "
        "(default; faster, and a frame whose cameras see others is refused) or all (rigs that change per frame)",
    )
    ex.add_argument("--quantize", choices=("int8",), help="also write a statically quantized INT8 model")
    ex.add_argument("--calibration", metavar="SET", help="sample set whose frames calibrate --quantize int8")
    ex.add_argument("--calibration-split", default="train", help="split of --calibration (default train)")
    ex.add_argument(
        "--calibration-frames",
        type=whole_number(1),
        default=32,
        help="frames of --calibration to calibrate on (default 32)",
    )
    ex.add_argument(
        "--calibration-method",
        choices=("minmax", "percentile", "entropy"),
        default="minmax",
        help="how activation ranges are read from the calibration frames: their min/max (default), the "
        "99.999th percentile, or the range of least KL divergence (entropy)",
    )
    ex.add_argument(
        "--quantize-scope",
        default="backbone,view,map_encoder",
        help="comma-separated model parts quantized to INT8 (default backbone,view,map_encoder: the "
        "image encoder, the view transform and the map encoder); the matching stays float32",
    )
    data_location_args(ex)
    ex.set_defaults(func=cmd_export)
