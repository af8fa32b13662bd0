"""`uvilar models list | train | infer | evaluate`: argument parsing only; the work is in uvilar.engine."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from uvilar.errors import UsageError, UvilarError


def device_arg(name: str) -> str:
    """``--device`` checked: cpu, cuda / cuda:N (a GPU this machine has) or mps."""
    import torch

    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise UsageError(f"--device {name!r} is not a device; use cpu or cuda (cuda:N for the N-th GPU)") from None
    if dev.type not in ("cpu", "cuda", "mps"):
        raise UsageError(
            f"--device {name}: uvilar runs on cpu, cuda (cuda:N) or mps, not {dev.type}; use --device cpu or cuda"
        )
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise UsageError(f"--device {name} but no CUDA device is available; use --device cpu")
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise UsageError(
                f"--device {name} but this machine has {count} CUDA device(s); use cuda:0 … cuda:{count - 1}"
            )
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise UsageError(f"--device {name} but MPS is not available here; use --device cpu")
    return name


def whole_number(minimum: int) -> Any:
    """An argparse ``type``: a whole number ≥ ``minimum`` (else argparse's one-line usage error)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number; give one ≥ {minimum}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{value} is too small; give a whole number ≥ {minimum}")
        return value

    parse.__name__ = f"whole number ≥ {minimum}"
    return parse


def cmd_models_list(args: argparse.Namespace) -> int:
    from uvilar.model.registry import available_models

    models = available_models()
    if not models:
        print("no models installed (reinstall uvilar: pip install -e .)")
        return 1
    width = max(len(n) for n in models)
    for name, target in models.items():
        print(f"{name.ljust(width)}  {target}")
    return 0


def parse_store_args(items: list[str] | None) -> dict[str, str] | None:
    """``--store [KEY=]PATH`` items → {key: path} (a bare PATH: the set's only store), or None."""
    if not items:
        return None
    from .datasets import _stores as parse_stores  # one parser for every --store

    return parse_stores(items)


def cmd_train(args: argparse.Namespace) -> int:
    from uvilar.engine.config import apply_overrides, load_run_config
    from uvilar.engine.data import open_dataset, open_validation
    from uvilar.engine.outputs import check_run_dir
    from uvilar.engine.train import train

    device = device_arg(args.device)
    check_run_dir(args.out)  # before the data is read: never train into an input or a foreign folder
    run = apply_overrides(load_run_config(args.config), args.set)
    overrides: dict[str, Any] = {}  # the shortcuts, after --set
    if args.epochs is not None:
        overrides["epochs"] = args.epochs
    if args.max_steps is not None:
        overrides["max_steps"] = args.max_steps
    if args.batch_size is not None:
        overrides["batch_size"] = args.batch_size
    if args.train_split is not None:
        overrides["train_split"] = args.train_split
    if args.val_split is not None:
        overrides["val_split"] = args.val_split
    if args.logger is not None:
        overrides["logger"] = args.logger
    if overrides:
        run = dataclasses.replace(run, train=dataclasses.replace(run.train, **overrides))
    stores = parse_store_args(args.store)
    train_set, collate = open_dataset(
        args.data, run.train.train_split, run.data, training=True, stores=stores, data_root=args.data_root
    )
    val_set = None
    if not args.no_val:
        val_set, why_not = open_validation(
            args.data, run.train.val_split, run.data, val_spec=args.val_data, stores=stores, data_root=args.data_root
        )
        if why_not is not None:
            print(
                f"uvilar: no validation split ({why_not}); training without validation (best.pt is the latest state)",
                file=sys.stderr,
            )
    last = train(
        run,
        train_set,
        args.out,
        collate,
        val_set=val_set,
        device=device,
        resume=not args.restart,
        quiet=args.quiet,
        stop_at_step=args.stop_at_step,
        init_from=args.init_from,
        allow_config_change=args.allow_config_change,
    )
    if not Path(last).is_file():  # never print a checkpoint that is not there
        raise UvilarError(f"training of {args.out} wrote no checkpoint; check --max-steps / --stop-at-step")
    print(f"checkpoint: {last}")
    return 0


def model_source(args: argparse.Namespace) -> tuple[str | None, str | None, str]:
    """``--checkpoint`` / ``--model`` / ``--runtime`` → (checkpoint, model, runtime), checked: the torch
    runtime runs a checkpoint, onnxruntime an exported model (``--model`` alone implies it)."""
    runtime = args.runtime or ("onnxruntime" if args.model else "torch")
    if runtime == "torch":
        if args.model:
            raise UsageError(
                "--model is an exported ONNX model: run it with --runtime onnxruntime (or give "
                "--checkpoint CKPT for the torch runtime)"
            )
        if not args.checkpoint:
            raise UsageError("give --checkpoint CKPT (or --runtime onnxruntime --model MODEL.onnx)")
    else:
        if args.checkpoint:
            raise UsageError(
                "--runtime onnxruntime runs an exported model: give --model MODEL.onnx instead of "
                "--checkpoint (`uvilar export --checkpoint CKPT --out MODEL.onnx` makes one)"
            )
        if not args.model:
            raise UsageError("--runtime onnxruntime needs --model MODEL.onnx (from `uvilar export`)")
    return args.checkpoint, args.model, runtime


def model_source_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    """``--checkpoint`` / ``--model`` / ``--runtime`` (see :func:`model_source`)."""
    p.add_argument(
        "--checkpoint",
        help="a .pt written by `uvilar train` (the torch runtime)"
        + ("" if required else "; with --data: predict, then score"),
    )
    p.add_argument("--model", metavar="MODEL.onnx", help="an exported model (`uvilar export`), run by onnxruntime")
    p.add_argument(
        "--runtime",
        choices=("torch", "onnxruntime"),
        help="torch (a --checkpoint; the default) or onnxruntime (a --model; needs pip install 'uvilar[onnx]')",
    )


def _infer(args: argparse.Namespace, out: str, figures: int) -> Path:
    """``uvilar infer``'s options → :func:`uvilar.engine.infer.run_infer`."""
    from uvilar.engine.infer import run_infer

    checkpoint, model, runtime = model_source(args)
    return run_infer(
        checkpoint,
        args.data,
        args.split,
        out,
        device=device_arg(args.device),
        batch_size=args.batch_size,
        force=args.force,
        quiet=args.quiet,
        figures=figures,
        images=args.images,
        images_seed=args.images_seed,
        stores=parse_store_args(args.store),
        data_root=args.data_root,
        overrides=args.set,
        runtime=runtime,
        model_path=model,
        calibration=args.calibration,
    )


def cmd_infer(args: argparse.Namespace) -> int:
    out = _infer(args, args.out, args.figures)
    print(f"predictions: {out}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from uvilar.engine.evaluate import evaluate_predictions, print_summary

    if args.pred is None:
        if not ((args.checkpoint or args.model) and args.data):
            raise UsageError("give PRED (a directory from `uvilar infer`) or --data with --checkpoint (or --model)")
        source = args.checkpoint or args.model
        out = args.out or str(Path(source).with_suffix("")) + f"-{args.split}-pred"
        pred = _infer(args, out, figures=0)
    else:
        if args.checkpoint or args.model or args.runtime:
            raise UsageError(
                "give either PRED (with --data SET if the set has moved) or --checkpoint / --model "
                "with --data, not both"
            )
        if args.store or args.data_root or args.set:
            raise UsageError(
                "--store, --data-root and --set apply when predicting (--checkpoint with --data), "
                "not to an existing PRED"
            )
        if args.images != "real":
            raise UsageError(
                "--images applies when predicting (--checkpoint with --data); "
                "PRED records the mode it was predicted with"
            )
        pred = Path(args.pred)
    # the ground truth is the set's: PRED's recorded set, or --data where the set is now
    # a PRED written by `uvilar infer` already carries its calibration (meta.json); FILE calibrates a raw one
    given = None if args.pred is None or args.calibration in ("auto", "none") else args.calibration
    summary = evaluate_predictions(pred, data=args.data if args.pred is not None else None, calibration=given)
    mode = json.loads((pred / "evaluation.json").read_text()).get("images", "real")
    if mode != "real":
        print(f"images: {mode} (image-blind control)")
    print_summary(summary)
    print(f"written: {pred / 'evaluation.json'}, {pred / 'evaluation.md'}, {pred / 'per_frame.csv'}")
    return 0


def _image_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--images",
        choices=("real", "zero", "shuffle"),
        default="real",
        help="image-blind controls: zero = every camera image the mean grey (0 after normalization), "
        "shuffle = each frame gets another frame's images (a seeded derangement over the split; "
        "its own intrinsics / extrinsics); default real",
    )
    p.add_argument("--images-seed", type=int, default=0, help="seed of the --images shuffle permutation")


def data_location_args(p: argparse.ArgumentParser) -> None:
    """``--store`` and ``--data-root``: where a sample set's tile stores and images are now."""
    p.add_argument(
        "--store",
        action="append",
        default=[],
        metavar="[KEY=]PATH",
        help="use this tile store for the set's store KEY (a bare PATH: the set's only store); "
        "repeatable. `uvilar datasets info SET` lists the keys",
    )
    p.add_argument(
        "--data-root",
        metavar="DIR",
        help="the folder the set's image paths are relative to (a set moved to another machine)",
    )


def model_set_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="model.config.KEY=VALUE",
        help="override a model config key of the checkpoint (YAML value), repeatable; keys that change "
        "parameter shapes are refused",
    )


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    models = sub.add_parser("models", help="installed model plugins")
    msub = models.add_subparsers(dest="models_command", metavar="COMMAND")
    ml = msub.add_parser("list", help="list the plugins of the uvilar.models entry-point group")
    ml.set_defaults(func=cmd_models_list)

    tr = sub.add_parser("train", help="train a model plugin on a sample set")
    tr.add_argument("--data", required=True, help="sample set directory, or synthetic:N[:CAMERAS]")
    tr.add_argument("--val-data", help="validation set (default: --data, split train.val_split)")
    tr.add_argument("--no-val", action="store_true", help="skip validation (best.pt is then the latest state)")
    tr.add_argument("--config", help="run YAML (model: {name, config}, train: {...}); see configs/")
    tr.add_argument("--out", required=True, help="run directory (rerun the same command to resume)")
    tr.add_argument("--device", default="cpu", help="cpu | cuda (default cpu)")
    tr.add_argument("--epochs", type=whole_number(1), help="override train.epochs")
    tr.add_argument("--max-steps", type=whole_number(1), help="override train.max_steps")
    tr.add_argument(
        "--stop-at-step",
        type=whole_number(1),
        help="pause after N steps in total (last.pt); the LR schedule still runs to max_steps / epochs, "
        "so rerunning with a larger N continues the same run (learning curves in chunks)",
    )
    tr.add_argument("--batch-size", type=whole_number(1), help="override train.batch_size")
    tr.add_argument("--train-split", help="override train.train_split (e.g. mini_train)")
    tr.add_argument("--val-split", help="override train.val_split (e.g. mini_val)")
    tr.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY.PATH=VALUE",
        help="override a config key: model.config.KEY, train.KEY or data.KEY (a YAML value typed by "
        "the config, e.g. train.lr=1.0e-4, data.image_size=[128,256]), repeatable; the shortcuts "
        "above apply after it",
    )
    tr.add_argument(
        "--logger",
        choices=("jsonl", "tensorboard"),
        help="override train.logger: tensorboard also writes RUN/tensorboard/ (pip install 'uvilar[tensorboard]')",
    )
    tr.add_argument(
        "--init-from",
        metavar="CKPT",
        help="fine-tune: start a new run from CKPT's weights (matching shapes; missing/unexpected keys "
        "are reported) with a new optimizer and schedule from step 0",
    )
    tr.add_argument("--restart", action="store_true", help="ignore RUN/checkpoints/last.pt and start afresh")
    tr.add_argument(
        "--allow-config-change",
        action="store_true",
        help="resume RUN although the resolved config differs from its saved one (the changed keys are "
        "listed); without it such a rerun is refused",
    )
    data_location_args(tr)
    tr.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=cmd_train)

    from .calibrate import calibration_arg  # here: cli.calibrate imports this module

    inf = sub.add_parser("infer", help="predict poses and uncertainties for every frame of a split")
    model_source_args(inf)
    inf.add_argument("--data", required=True, help="sample set directory, or synthetic:N[:CAMERAS]")
    inf.add_argument("--split", default="val")
    inf.add_argument("--out", required=True, help="prediction directory PRED (meta.json + predictions.jsonl)")
    inf.add_argument("--device", default="cpu", help="cpu | cuda")
    inf.add_argument("--batch-size", type=whole_number(1), default=4)
    inf.add_argument("--figures", type=whole_number(0), default=0, help="draw the first N frames into PRED/figures/")
    _image_args(inf)
    data_location_args(inf)
    model_set_arg(inf)
    calibration_arg(inf)
    inf.add_argument("--force", action="store_true", help="replace an existing PRED")
    inf.add_argument("-q", "--quiet", action="store_true")
    inf.set_defaults(func=cmd_infer)

    ev = sub.add_parser("evaluate", help="the paper's metrics for predictions (or a checkpoint on a split)")
    ev.add_argument("pred", nargs="?", help="prediction directory from `uvilar infer`")
    model_source_args(ev, required=False)
    ev.add_argument("--data")
    ev.add_argument("--split", default="val")
    ev.add_argument("--out", help="where to write predictions with --checkpoint / --model (default CKPT-SPLIT-pred)")
    ev.add_argument("--device", default="cpu")
    ev.add_argument("--batch-size", type=whole_number(1), default=4)
    _image_args(ev)
    data_location_args(ev)
    model_set_arg(ev)
    calibration_arg(ev)
    ev.add_argument("--force", action="store_true")
    ev.add_argument("-q", "--quiet", action="store_true")
    ev.set_defaults(func=cmd_evaluate)
