"""Training loop over any model plugin: AdamW, warmup + schedule, clipping, AMP on CUDA,
atomic weights-only checkpoints, exact resume, validation, fine-tuning, DDP under torchrun.

Run directory layout::

    RUN/config.yaml                 resolved run config (data-derived model fields filled in)
    RUN/checkpoints/last.pt         latest state (the resume point)
    RUN/checkpoints/best.pt         lowest validation lateral + longitudinal MAE (best_source "validation");
                                    until a validation has run, or without one, the latest state ("last")
    RUN/checkpoints/epoch_NNN.pt    after each epoch
    RUN/checkpoints/step_NNNNNN.pt  the train.keep_last_k latest periodic checkpoints (every checkpoint_every_steps)
    RUN/log.jsonl                   a row per step, validation and epoch (see uvilar.engine.runlog)
    RUN/tensorboard/                the same as TensorBoard events (train.logger: tensorboard)
    RUN/metrics.png                 training loss and validation errors per epoch

A run starts in one of three ways:

* **new** (no ``last.pt`` in RUN, or ``resume=False``: ``--restart``);
* **resume** (rerun the same command): ``last.pt`` continues exactly — weights, optimizer, schedule,
  CPU and CUDA RNG, position in the epoch. The resolved config must equal the saved one, or the
  run is refused naming the changed keys, unless ``allow_config_change``
  (``--allow-config-change``); the keys of :data:`RESUME_FREE_KEYS` do not change what is learnt
  and may differ between chunks;
* **init_from** a checkpoint (``--init-from``, fine-tuning): its weights only (shapes must match;
  missing and unexpected keys are reported), a new optimizer and schedule, step 0.

Ctrl-C saves ``last.pt`` at the last finished step: the optimizer update of a step is never cut
in half (SIGINT waits for it), and the buffers (BatchNorm statistics) and random state that an
unfinished step had already changed are put back first, so the resumed run is bit for bit the
uninterrupted one. A non-finite loss or gradient stops training before the update, naming the
step; no checkpoint of a non-finite state is ever written. RUN is locked while a run trains
(``RUN/.lock``): a second ``uvilar train`` into it fails at once. RUN must be new, empty or a run:
training never writes into a sample set, a store, predictions or a foreign folder.

Training items draw a fresh prior each epoch from their set's noise model (``data.fresh_priors``,
default true; :func:`fresh_priors_on`), seeded by (``train.seed``, epoch, item index): the loader's
keys are ``(epoch, index)`` pairs (:class:`EpochKeys`, :class:`EpochItems`), so every worker and
rank draws the same prior for an item, and a resumed run the prior an uninterrupted one drew.
Validation items keep the stored priors.

Under DDP (torchrun) each rank trains on its shard and validates its shard of the val split; the
per-frame errors are gathered, so every rank gets the metrics of a single-process validation.
BatchNorm is synchronised across ranks on CUDA (SyncBatchNorm). The process-group and random-state
plumbing is :mod:`uvilar.engine.distributed`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch
import yaml
from torch.utils.data import DataLoader, Dataset, Sampler, Subset
from tqdm import tqdm

from uvilar.batch import Batch
from uvilar.engine.checkpoint import (
    build_for_weights,
    check_class_names,
    class_names_of,
    load_checkpoint,
    load_weights,
    non_finite_tensors,
    save_checkpoint,
)
from uvilar.engine.config import DataConfig, RunConfig, TrainConfig, config_changes
from uvilar.engine.distributed import (
    DistInfo,
    barrier,
    broadcast_buffers,
    ddp_module,
    gather,
    init_distributed,
    merge_errors,
    rank_device,
    restore_rng,
    rng_state,
    sync_batchnorm,
    val_shard,
)
from uvilar.engine.infer import predict_dataset
from uvilar.engine.outputs import OutputLock, check_run_dir
from uvilar.engine.runlog import RunLog, check_logger
from uvilar.errors import UvilarError
from uvilar.io import write_text_atomic
from uvilar.metrics import pose_errors, summarize
from uvilar.model.contract import LocalizationModel
from uvilar.model.registry import build_model, get_model_class

# train keys that do not change what a run learns: a resumed run may change them
RESUME_FREE_KEYS = ("train.num_workers", "train.checkpoint_every_steps", "train.keep_last_k", "train.logger")

_log = logging.getLogger(__name__)


class EpochSampler(Sampler[int]):
    """A seeded permutation per epoch, sharded by rank, that can start mid-epoch (exact resume)."""

    def __init__(self, n: int, seed: int, rank: int = 0, world: int = 1) -> None:
        self.n, self.seed, self.rank, self.world = n, seed, rank, world
        self.epoch, self.start = 0, 0

    def indices(self) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
        perm = torch.randperm(self.n, generator=g).tolist()
        per_rank = len(perm) // self.world if self.world > 1 else len(perm)
        return perm[self.rank :: self.world][:per_rank]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices()[self.start :])

    def __len__(self) -> int:
        return len(self.indices()) - self.start


class EpochKeys(Sampler[tuple[int, int]]):
    """An :class:`EpochSampler`'s indices as ``(epoch, index)`` keys of :class:`EpochItems`."""

    def __init__(self, sampler: EpochSampler) -> None:
        self.sampler = sampler

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch = self.sampler.epoch
        return ((epoch, i) for i in self.sampler)

    def __len__(self) -> int:
        return len(self.sampler)


class EpochItems(Dataset[Any]):
    """The training set as the loader reads it: item ``(epoch, index)`` is ``base[index]`` after
    ``base.set_epoch(epoch)`` (where ``base`` has one). The epoch travels with every key, so each loader
    worker — fresh each epoch or persistent — and each DDP rank draws that epoch's augmentation and
    fresh priors, whatever state its copy of the dataset was pickled in."""

    def __init__(self, base: Dataset[Any]) -> None:
        self.base = base
        self.epoch: int | None = None

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def __getitem__(self, key: tuple[int, int]) -> Any:
        epoch, index = key
        if epoch != self.epoch:
            set_epoch = getattr(self.base, "set_epoch", None)
            if callable(set_epoch):
                set_epoch(epoch)
            self.epoch = epoch
        return self.base[index]


def fresh_priors_on(dataset: Dataset[Any], enabled: bool, seed: int, info: DistInfo | None = None) -> bool:
    """Turn per-epoch prior draws on (``enabled``: ``data.fresh_priors``) or off for a training set that
    supports them (:meth:`uvilar.datasets.loader.LocalizationDataset.set_fresh_priors`), seeded by
    ``seed`` (``train.seed``); rank 0 logs once what is in effect. Returns whether they are on (False
    for datasets without the method, e.g. synthetic:N, which draws its own priors)."""
    configure = getattr(dataset, "set_fresh_priors", None)
    if not callable(configure):
        return False
    note = str(configure(enabled, seed))
    on = bool(getattr(dataset, "fresh_priors", False))
    if info is None or info.main:
        if enabled and not on:
            _log.warning("%s (data.fresh_priors)", note)
        else:
            _log.info("%s", note)
    return on


def fill_from_data(model_name: str, model_config: dict[str, Any], sample: dict[str, Any]) -> dict[str, Any]:
    """Set the data-derived fields (map channels, map resolution) that the plugin config declares."""
    cfg = dict(model_config)
    fields = get_model_class(model_name).config_class.__dataclass_fields__
    data = {"in_channels": int(sample["map"].shape[0]), "map_resolution_m": float(sample["map_resolution_m"])}
    for key, value in data.items():
        if key in fields:
            if cfg.get(key) not in (None, value):
                raise UvilarError(
                    f"model config {key} = {cfg[key]} but the data has {value}; remove it from the config"
                )
            cfg[key] = value
    return cfg


def make_lr_lambda(cfg: TrainConfig, steps_per_epoch: int) -> Callable[[int], float]:
    total = cfg.max_steps or cfg.epochs * steps_per_epoch

    def f(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        if cfg.lr_schedule == "cosine":
            t = min(1.0, (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps))
            return 0.5 * (1 + math.cos(math.pi * t))
        if cfg.lr_schedule == "step":
            epoch = step // max(1, steps_per_epoch)
            return cfg.step_gamma ** sum(epoch >= e for e in cfg.step_epochs)
        return 1.0

    return f


def to_device(batch: Batch, device: torch.device) -> Batch:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def shard_errors(
    model: LocalizationModel,
    dataset: Dataset[Any],
    collate_fn: Callable[[list[Any]], Batch],
    indices: Sequence[int],
    batch_size: int,
    device: torch.device,
) -> dict[str, list[float]]:
    """Per-frame pose errors (:func:`uvilar.metrics.pose_errors`) of ``dataset[indices]``, with ``index``."""
    rows = predict_dataset(
        model, Subset(dataset, list(indices)), collate_fn, batch_size=batch_size, device=device, quiet=True
    )
    if any(r.get("gt_pose_world") is None for r in rows):
        raise UvilarError(
            "the validation split has frames without ground truth; pass --no-val, or --val-data "
            "with a split that has it"
        )
    errs = pose_errors([r["pose_world"] for r in rows], [r["gt_pose_world"] for r in rows])
    return {"index": [float(i) for i in indices], **{k: v.tolist() for k, v in errs.items()}}


def validate(
    model: LocalizationModel,
    dataset: Dataset[Any],
    collate_fn: Callable[[list[Any]], Batch],
    cfg: TrainConfig,
    device: torch.device,
    info: DistInfo | None = None,
) -> dict[str, Any]:
    """The paper's metrics on ``dataset`` (at most ``cfg.val_max_batches`` batches). Under DDP every
    rank predicts its :func:`val_shard` and gets the metrics of all frames."""
    info = info or DistInfo()
    indices = val_shard(len(dataset), cfg.batch_size, cfg.val_max_batches, info.rank, info.world)  # type: ignore[arg-type]
    parts = gather(shard_errors(model, dataset, collate_fn, indices, cfg.batch_size, device), info)
    return summarize(merge_errors(parts))


def _run_dict(
    model_name: str, model_config: dict[str, Any], train: dict[str, Any] | None, data: dict[str, Any] | None
) -> dict[str, Any]:
    """A run config as plain nested dicts with every default filled in (for comparing runs)."""

    def full(parse: Callable[[Any], Any], d: dict[str, Any] | None) -> dict[str, Any]:
        try:
            return cast(dict[str, Any], parse(d).to_dict())
        except (UvilarError, TypeError):  # a config this version cannot read: compare it as it is
            return dict(d or {})

    return {
        "model": {"name": model_name, "config": full(get_model_class(model_name).config_class.from_dict, model_config)},
        "train": full(TrainConfig.from_dict, train),
        "data": full(DataConfig.from_dict, data),
    }


def resume_changes(
    state: dict[str, Any], run: RunConfig, model_config: dict[str, Any], init_from: str | None
) -> list[str]:
    """``["train.lr: 0.001 → 0.0003", ...]``: where ``run`` differs from the checkpoint's run."""
    old_data = state.get("data_config")
    if isinstance(old_data, dict) and "fresh_priors" not in old_data:
        old_data = {**old_data, "fresh_priors": False}  # a run from before the key trained on the stored priors
    old = _run_dict(state["model_name"], state["model_config"], state.get("train_config"), old_data)
    new = _run_dict(run.model_name, model_config, run.train.to_dict(), run.data.to_dict())
    if init_from is not None:
        old["init_from"], new["init_from"] = state.get("init_from"), init_from
    return config_changes(old, new, RESUME_FREE_KEYS)


def prune_step_checkpoints(ckpt_dir: Path, keep: int, step: int) -> None:
    """Keep the ``keep`` latest ``step_NNNNNN.pt`` up to ``step``; later ones (an abandoned run) go too."""
    numbered = []
    for p in ckpt_dir.glob("step_*.pt"):
        try:
            numbered.append((int(p.stem.removeprefix("step_")), p))
        except ValueError:
            continue
    numbered.sort()
    upto = [p for n, p in numbered if n <= step]
    for p in [p for n, p in numbered if n > step] + upto[: max(0, len(upto) - keep)]:
        p.unlink(missing_ok=True)


class Terminated(KeyboardInterrupt):
    """SIGTERM during training (``kill``, a scheduler ending the job): handled as Ctrl-C is, so
    ``last.pt`` holds the last finished step and the same command resumes exactly."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM during the block raises :class:`Terminated` (a KeyboardInterrupt). Only in the main
    thread and where SIGTERM has its default action (an embedding program's handler is kept)."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    ):
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def sigint_deferred() -> Iterator[None]:
    """Ctrl-C (SIGINT), and SIGTERM under :func:`sigterm_as_interrupt`, during the block are raised
    when the block ends, so an optimizer update is never cut in half. Only in the main thread and
    where Python's own handlers are installed."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    term = signal.getsignal(signal.SIGTERM) is _raise_terminated
    if term:
        signal.signal(signal.SIGTERM, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if term:
            signal.signal(signal.SIGTERM, _raise_terminated)
    if signal.SIGTERM in caught:
        raise Terminated
    if caught:
        raise KeyboardInterrupt


class StepState:
    """What a step changes before its optimizer update: the module buffers (BatchNorm statistics)
    and the random generators. :meth:`take` records them after each finished step (a copy of the
    buffers only, cheap next to the weights); :meth:`restore` puts them back, so that Ctrl-C in
    the middle of a step saves the state of the last finished one (the weights and the optimizer
    change only in the uninterruptible update, :func:`sigint_deferred`)."""

    def __init__(self, model: torch.nn.Module, dev: torch.device, info: DistInfo) -> None:
        self.model, self.dev, self.info = model, dev, info
        self.buffers: list[torch.Tensor] = []
        self.rng: dict[str, Any] = {}

    def take(self) -> None:
        self.buffers = [b.detach().clone() for b in self.model.buffers()]
        self.rng = rng_state(self.dev, self.info, collective=False)

    def restore(self) -> None:
        with torch.no_grad():
            for b, saved in zip(self.model.buffers(), self.buffers, strict=True):
                b.copy_(saved)
        restore_rng(self.rng, self.dev, self.info)


def _optimizer(cfg: TrainConfig, params: list[torch.nn.Parameter]) -> torch.optim.Optimizer:
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr)
    return torch.optim.SGD(params, lr=cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)


def train(
    run: RunConfig,
    train_set: Dataset[Any],
    out_dir: str | Path,
    collate_fn: Callable[[list[Any]], Batch],
    val_set: Dataset[Any] | None = None,
    device: str = "cpu",
    resume: bool = True,
    quiet: bool = False,
    stop_at_step: int | None = None,
    init_from: str | Path | None = None,
    allow_config_change: bool = False,
) -> Path:
    """Train ``run.model_name`` on ``train_set``; returns the path of ``last.pt``.

    Rerunning with the same ``out_dir`` resumes from ``checkpoints/last.pt`` (same
    weights, optimizer, schedule, RNG and position in the epoch as when it stopped; see the
    module docstring for a changed config and for ``init_from``).
    ``stop_at_step`` pauses after that many steps in total (checkpointed in ``last.pt``) while the
    LR schedule keeps its horizon (``max_steps`` / ``epochs``): training in chunks with a growing
    ``stop_at_step`` ends with the weights of one uninterrupted run. (Raising ``max_steps`` between
    runs instead stretches the schedule: a cosine decay that reached 0 would restart.)
    """
    if stop_at_step is not None and stop_at_step < 1:
        raise UvilarError(f"--stop-at-step {stop_at_step}; give a whole number of steps ≥ 1")
    out = Path(out_dir)
    info = init_distributed(device)
    if not info.main:
        return _train(
            run,
            train_set,
            out,
            collate_fn,
            val_set,
            device,
            resume,
            quiet,
            stop_at_step,
            init_from,
            allow_config_change,
            info,
        )
    check_run_dir(out)  # never into an input (a set, a store, predictions) or a foreign folder
    existed = out.exists()
    try:
        with OutputLock(out, "training run", "wait for it to finish, or train into another --out"):
            return _train(
                run,
                train_set,
                out,
                collate_fn,
                val_set,
                device,
                resume,
                quiet,
                stop_at_step,
                init_from,
                allow_config_change,
                info,
            )
    except BaseException:
        if not existed and out.is_dir() and {p.name for p in out.iterdir()} <= {".lock"}:
            shutil.rmtree(out, ignore_errors=True)  # refused before anything was written: leave no folder
        raise


def _train(
    run: RunConfig,
    train_set: Dataset[Any],
    out: Path,
    collate_fn: Callable[[list[Any]], Batch],
    val_set: Dataset[Any] | None,
    device: str,
    resume: bool,
    quiet: bool,
    stop_at_step: int | None,
    init_from: str | Path | None,
    allow_config_change: bool,
    info: DistInfo,
) -> Path:
    dev = rank_device(device, info)
    check_logger(run.train.logger)  # before anything is written (every rank: none waits for one that failed)
    declared = _check_data(train_set, val_set)
    model_config = fill_from_data(run.model_name, run.model_config, train_set[0])
    start = _starting_point(run, out, model_config, declared, resume, init_from, allow_config_change, info)
    trainer = _Trainer(
        run, model_config, start, train_set, val_set, collate_fn, out, dev, info, declared or [], quiet, stop_at_step
    )
    return trainer.fit()


def _check_data(train_set: Dataset[Any], val_set: Dataset[Any] | None) -> list[str] | None:
    """Refuse data that cannot train: an empty or GT-free split, validation classes other than the
    training's. Returns the training data's map classes (None: a dataset that does not say)."""
    if len(train_set) == 0:  # type: ignore[arg-type]
        raise UvilarError("the training split is empty; check --data and train.train_split")
    from uvilar.datasets.loader import require_ground_truth

    require_ground_truth(train_set, "training")  # a GT-free set (a GNSS log) cannot train
    if val_set is not None:
        require_ground_truth(val_set, "validation")
    declared = class_names_of(train_set)  # None: a dataset that does not say (nothing to check)
    classes = declared or []
    val_classes = None if val_set is None else class_names_of(val_set)
    if classes and val_classes is not None and val_classes != classes:
        raise UvilarError(
            f"the validation data has map classes {val_classes} but the training data {classes}; "
            "validate on a set whose stores use the training taxonomy (--val-data)"
        )
    return declared


@dataclass(frozen=True)
class _Start:
    """How a run starts (module docstring): resumed from ``state`` (its ``last.pt``), fine-tuned from
    ``init`` (the checkpoint ``init_from`` names), or new (both None). ``init_path``: the --init-from
    checkpoint the run records (a resumed run keeps the one it started from)."""

    state: dict[str, Any] | None
    init: dict[str, Any] | None
    init_from: str | Path | None
    init_path: str | None


def _starting_point(
    run: RunConfig,
    out: Path,
    model_config: dict[str, Any],
    declared: list[str] | None,
    resume: bool,
    init_from: str | Path | None,
    allow_config_change: bool,
    info: DistInfo,
) -> _Start:
    """Read ``last.pt`` (to resume) or the --init-from checkpoint, refusing one that does not fit the
    run: another model, other map classes, a changed config (unless ``allow_config_change``),
    non-finite weights."""
    last = out / "checkpoints" / "last.pt"
    state = load_checkpoint(last) if (resume and last.is_file()) else None
    init: dict[str, Any] | None = None
    init_path = None if init_from is None else str(Path(init_from).resolve())
    if state is not None:
        if state["model_name"] != run.model_name:
            raise UvilarError(f"{last} is a {state['model_name']!r} run, not {run.model_name!r}; use a new --out")
        check_class_names(state.get("class_names"), declared, str(last), "the training data")
        changes = resume_changes(state, run, model_config, init_path)
        if changes and not allow_config_change:
            raise UvilarError(
                f"{out} was trained with another config (changed: {'; '.join(changes)}); rerun with "
                f"its config ({out / 'config.yaml'}), pass --allow-config-change to continue with "
                "the new one, --restart to start afresh, or choose another --out"
            )
        if changes and info.main:
            _log.warning("resuming %s with a changed config: %s", out, "; ".join(changes))
        init_path = state.get("init_from")
    elif init_path is not None:
        init = load_checkpoint(init_path)
        if init["model_name"] != run.model_name:
            raise UvilarError(
                f"--init-from {init_from} holds a {init['model_name']!r} model but the config trains "
                f"{run.model_name!r}; give a {run.model_name} checkpoint or set model.name: "
                f"{init['model_name']}"
            )
        check_class_names(init.get("class_names"), declared, str(init_from), "the training data")
        bad = non_finite_tensors(init["state_dict"])
        if bad:
            raise UvilarError(
                f"--init-from {init_from} holds non-finite weights (NaN or inf in {len(bad)} tensors, "
                f"e.g. {', '.join(bad[:3])}); fine-tune from an earlier checkpoint of that run"
            )
    return _Start(state, init, init_from, init_path)


class _Trainer:
    """One training process: the model, optimizer, schedule and counters of a run, and its steps.

    :meth:`fit` runs the epochs; an epoch (:meth:`_epoch`) runs steps (:meth:`_step`: forward, loss,
    backward, the uninterruptible update), then logs, validates and checkpoints on their schedule
    (:meth:`_after_step`, :meth:`_end_epoch`). Checkpoints are written by :meth:`_save`.
    """

    def __init__(
        self,
        run: RunConfig,
        model_config: dict[str, Any],
        start: _Start,
        train_set: Dataset[Any],
        val_set: Dataset[Any] | None,
        collate_fn: Callable[[list[Any]], Batch],
        out: Path,
        dev: torch.device,
        info: DistInfo,
        classes: list[str],
        quiet: bool,
        stop_at_step: int | None,
    ) -> None:
        self.run, self.cfg, self.out, self.dev, self.info, self.classes = run, run.train, out, dev, info, classes
        self.quiet, self.stop_at_step = quiet, stop_at_step
        self.train_set, self.val_set, self.collate_fn = train_set, val_set, collate_fn
        self.ckpt_dir = out / "checkpoints"
        self.last, self.best_path = self.ckpt_dir / "last.pt", self.ckpt_dir / "best.pt"
        self.init_path = start.init_path
        cfg = self.cfg
        self.model = model = self._build_model(
            model_config, from_weights=start.state is not None or start.init is not None
        )
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.opt = _optimizer(cfg, self.params)
        self.sampler = EpochSampler(len(train_set), cfg.seed, info.rank, info.world)  # type: ignore[arg-type]
        # training items draw their priors per (seed, epoch, index); validation keeps the stored ones
        fresh_priors_on(train_set, run.data.fresh_priors, cfg.seed, info)
        self.steps_per_epoch = math.ceil(len(self.sampler.indices()) / cfg.batch_size)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, make_lr_lambda(cfg, self.steps_per_epoch))
        self.use_amp = cfg.amp and dev.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.epoch, self.step, self.batch_in_epoch, self.best = 0, 0, 0, float("inf")
        self.init_report: dict[str, list[str]] = {}
        if start.state is not None:
            self._resume(start.state)
        elif start.init is not None:
            self._init_weights(start.init, start.init_from)
        self.net = ddp_module(model, dev, info)
        self.runlog = RunLog(out, self.step, self.epoch, cfg.logger, enabled=info.main)
        self.saved_step = self.step if start.state is not None else None  # the step last.pt holds
        self.val_at: tuple[int, dict[str, Any]] | None = None  # the latest validation (step, metrics)
        self.finished = StepState(model, dev, info)  # buffers and RNG of the last finished step (Ctrl-C mid-step)

    # --- setup -----------------------------------------------------------------------------------
    def _build_model(self, model_config: dict[str, Any], from_weights: bool) -> LocalizationModel:
        """The seeded model on the device, and ``RUN/config.yaml`` with its resolved config."""
        run, dev, info = self.run, self.dev, self.info
        torch.manual_seed(self.cfg.seed)
        # weights from a checkpoint replace the initial ones: files named by the config are not read
        model = (build_for_weights if from_weights else build_model)(run.model_name, model_config).to(dev)
        model = sync_batchnorm(model, dev, info)
        resolved = RunConfig(run.model_name, model.config.to_dict(), self.cfg, run.data)
        if info.main:
            self.out.mkdir(parents=True, exist_ok=True)
            write_text_atomic(self.out / "config.yaml", yaml.safe_dump(resolved.to_dict(), sort_keys=False))
        return model

    def _resume(self, state: dict[str, Any]) -> None:
        """Continue ``last.pt`` exactly: weights, optimizer, schedule, scaler, counters, RNG."""
        last = self.last
        load_weights(
            self.model,
            state["state_dict"],
            str(last),
            f"train this architecture from these weights with --init-from {last} and a new --out",
        )
        try:
            self.opt.load_state_dict(state["optimizer"])
            self.sched.load_state_dict(state["scheduler"])
            self.scaler.load_state_dict(state["scaler"])
        except (ValueError, KeyError, RuntimeError) as e:
            raise UvilarError(
                f"the optimizer state of {last} does not fit this config ({e}); fine-tune with "
                f"--init-from {last} and a new --out, or --restart"
            ) from e
        self.epoch, self.step = state["epoch"], state["step"]
        self.batch_in_epoch, self.best = state["batch_in_epoch"], state["best"]
        self.init_report = dict(state.get("init_report") or {})
        restore_rng(state, self.dev, self.info)

    def _init_weights(self, init: dict[str, Any], init_from: str | Path | None) -> None:
        """Fine-tuning: the checkpoint's weights where the shapes match, reporting the others."""
        missing, unexpected = load_weights(
            self.model,
            init["state_dict"],
            str(init_from),
            "fine-tune a model of the same shapes (dim, widths, bins, in_channels as in the checkpoint's config)",
            allow_missing=True,
            allow_unexpected=True,
        )
        self.init_report = {"missing": missing, "unexpected": unexpected}
        if self.info.main and (missing or unexpected):
            _log.warning(
                "--init-from %s: %d weights are not in the checkpoint (left as initialised%s), %d of its "
                "weights are unused%s",
                init_from,
                len(missing),
                f": {', '.join(missing[:4])}" if missing else "",
                len(unexpected),
                f": {', '.join(unexpected[:4])}" if unexpected else "",
            )

    # --- the loop --------------------------------------------------------------------------------
    def fit(self) -> Path:
        """Train until ``epochs`` / ``max_steps`` / ``stop_at_step``; returns ``last.pt``. Ctrl-C saves
        the last finished step (module docstring)."""
        self.finished.take()
        try:
            with sigterm_as_interrupt():  # SIGTERM saves last.pt as Ctrl-C does
                while self.epoch < self.cfg.epochs and self._more():
                    self._epoch()
                    self._save_last()
        except KeyboardInterrupt:
            # the state of the last finished step (not the buffers / RNG the unfinished one had changed);
            # rerun the same command to resume exactly
            self.finished.restore()
            self._save_last(collective=False)
            raise
        finally:
            self.runlog.close()
            barrier(self.info)
        return self.last

    def _more(self) -> bool:
        """Below max_steps and the pause point."""
        step, cfg = self.step, self.cfg
        return (cfg.max_steps is None or step < cfg.max_steps) and (
            self.stop_at_step is None or step < self.stop_at_step
        )

    def _epoch(self) -> None:
        """The rest of the current epoch (all of it, unless resumed mid-epoch), up to the pause point."""
        cfg, epoch = self.cfg, self.epoch
        self.sampler.epoch, self.sampler.start = epoch, self.batch_in_epoch * cfg.batch_size
        set_epoch = getattr(self.train_set, "set_epoch", None)
        if callable(set_epoch):  # LocalizationDataset: per-epoch augmentation and prior draws
            set_epoch(epoch)
        # its own generator: creating the iterator must not draw from the global RNG, or a
        # resumed run would see a different random sequence than an uninterrupted one. The keys
        # carry the epoch into the loader workers (EpochItems)
        loader = DataLoader(
            EpochItems(self.train_set),
            batch_size=cfg.batch_size,
            sampler=EpochKeys(self.sampler),
            collate_fn=self.collate_fn,
            num_workers=cfg.num_workers,
            drop_last=False,
            generator=torch.Generator().manual_seed(cfg.seed + epoch),
        )
        self.model.train()
        sums: dict[str, float] = {}
        count = 0
        t0 = t_prev = time.perf_counter()
        bar = tqdm(
            loader,
            total=self.steps_per_epoch,
            initial=self.batch_in_epoch,
            desc=f"epoch {epoch + 1}/{cfg.epochs}",
            unit="batch",
            disable=self.quiet or not self.info.main,
            dynamic_ncols=True,
        )
        for batch in bar:
            frames = len(batch["frame_id"]) if "frame_id" in batch else cfg.batch_size
            terms, lr = self._step(to_device(batch, self.dev))
            count += 1
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v
            now = time.perf_counter()
            self.runlog.step(
                self.step, epoch + 1, terms, lr, frames * self.info.world / max(now - t_prev, 1e-9), now - t_prev
            )
            bar.set_postfix(loss=f"{terms['total']:.3f}", lr=f"{self.sched.get_last_lr()[0]:.2e}")
            self._after_step()
            t_prev = time.perf_counter()  # validation and saving are not the next step's time
            if not self._more():
                break
        bar.close()
        if self.batch_in_epoch >= self.steps_per_epoch:  # epoch complete: validate, log, move on
            self._end_epoch({k: v / max(count, 1) for k, v in sums.items()}, time.perf_counter() - t0)

    def _step(self, batch: Batch) -> tuple[dict[str, float], float]:
        """One optimizer step on ``batch``; returns its loss terms and the learning rate it used.
        A non-finite loss or gradient stops training before the update."""
        cfg, opt, scaler, use_amp = self.cfg, self.opt, self.scaler, self.use_amp
        with torch.autocast(device_type=self.dev.type, dtype=torch.float16, enabled=use_amp):
            output = self.net(batch)
            losses = self.model.loss(batch, output)
        if not torch.isfinite(losses["total"]):
            shown = ", ".join(f"{k} {float(v.detach()):.4g}" for k, v in losses.items())
            raise UvilarError(
                f"non-finite loss in step {self.step + 1} ({shown}); training stopped and the step "
                f"was not saved ({self._held()}): lower train.lr or keep train.grad_clip_norm > 0, "
                "and rerun with --restart"
            )
        opt.zero_grad(set_to_none=True)
        scaler.scale(losses["total"]).backward()  # type: ignore[no-untyped-call]
        if cfg.grad_clip_norm > 0 or not use_amp:
            if cfg.grad_clip_norm > 0:
                scaler.unscale_(opt)
            norm = torch.nn.utils.clip_grad_norm_(
                self.params, cfg.grad_clip_norm if cfg.grad_clip_norm > 0 else math.inf
            )
            # under AMP the scaler skips a step with inf/NaN gradients (and lowers its scale)
            if not use_amp and not bool(torch.isfinite(norm)):
                raise UvilarError(
                    f"non-finite gradients in step {self.step + 1} (norm {float(norm)}); training "
                    f"stopped before the update ({self._held()}): lower train.lr or keep "
                    "train.grad_clip_norm > 0, and rerun with --restart"
                )
        lr = float(opt.param_groups[0]["lr"])
        with sigint_deferred():  # the update and its counters happen whole, or not at all
            scaler.step(opt)
            scaler.update()
            self.sched.step()
            self.step += 1
            self.batch_in_epoch += 1
            self.finished.take()
        return {k: float(v.detach()) for k, v in losses.items()}, lr

    def _after_step(self) -> None:
        """The periodic validation (every ``val_every_steps``) and checkpoint (``checkpoint_every_steps``)."""
        cfg, step = self.cfg, self.step
        if self.val_set is not None and cfg.val_every_steps > 0 and step % cfg.val_every_steps == 0:
            self.val_at = (step, self._validate())
            self.runlog.val(step, self.epoch + 1, self.val_at[1])
        if step % cfg.checkpoint_every_steps == 0:
            step_file = self.ckpt_dir / f"step_{step:06d}.pt"
            self._save((self.last, {}), *([(step_file, {})] if cfg.keep_last_k > 0 else []))
            if self.info.main and cfg.keep_last_k > 0:
                prune_step_checkpoints(self.ckpt_dir, cfg.keep_last_k, step)

    def _end_epoch(self, train_means: dict[str, float], seconds: float) -> None:
        """A finished epoch: validate (unless a validation just ran at this step), log, checkpoint."""
        val = None
        if self.val_set is not None and self.cfg.val_per_epoch:
            val = self.val_at[1] if self.val_at is not None and self.val_at[0] == self.step else self._validate()
        self.epoch, self.batch_in_epoch = self.epoch + 1, 0
        self.runlog.epoch(
            self.epoch,
            self.step,
            float(self.sched.get_last_lr()[0]),
            seconds,
            train_means,
            val,
            png=self.out / "metrics.png",
        )
        self._save((self.ckpt_dir / f"epoch_{self.epoch:03d}.pt", {}))

    # --- validation and checkpoints --------------------------------------------------------------
    def _validate(self) -> dict[str, Any]:
        """:func:`validate` on the val split; a new lowest lateral + longitudinal MAE writes ``best.pt``."""
        assert self.val_set is not None
        # each rank's BatchNorm statistics saw its own last batch: validate rank 0's (saved) model's
        broadcast_buffers(self.model, self.info)
        # a validation never draws from the training's random streams (a run resumed after it continues them)
        with torch.random.fork_rng(devices=[self.dev] if self.dev.type == "cuda" else []):
            val = validate(self.model, self.val_set, self.collate_fn, self.cfg, self.dev, self.info)
        score = val["lateral_m_mae"] + val["longitudinal_m_mae"]
        if score < self.best:
            self.best = score
            self._save((self.best_path, {"best_source": "validation"}))
        return val

    def _payload(self) -> dict[str, Any]:
        """A checkpoint's content, but for the random state (see :meth:`_save`)."""
        return {
            "model_name": self.run.model_name,
            "model_config": self.model.config.to_dict(),
            "train_config": self.cfg.to_dict(),
            "data_config": self.run.data.to_dict(),
            "state_dict": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "scaler": self.scaler.state_dict(),
            "epoch": self.epoch,
            "step": self.step,
            "batch_in_epoch": self.batch_in_epoch,
            "best": self.best,
            "class_names": self.classes,
            "init_from": self.init_path,
            "init_report": self.init_report,
        }

    def _save(self, *targets: tuple[Path, dict[str, Any]], collective: bool = True) -> None:
        """Write the state to each (path, extra keys) of ``targets`` (rank 0; never a non-finite state)."""
        rng = rng_state(self.dev, self.info, collective)  # every rank calls: a collective under DDP on CUDA
        if self.info.main:
            bad = non_finite_tensors(self.model.state_dict())
            if bad:  # never a checkpoint of a NaN state (a resume or an inference from it would be NaN)
                raise UvilarError(
                    f"the model state became non-finite at step {self.step} (NaN or inf in {len(bad)} "
                    f"tensors, e.g. {', '.join(bad[:3])}); nothing was saved ({self._held()}): lower "
                    "train.lr or keep train.grad_clip_norm > 0, and rerun with --restart"
                )
            if any(path == self.last for path, _ in targets):
                self.saved_step = self.step
            base = self._payload()
            for path, extra in targets:
                save_checkpoint(path, {**base, **rng, **extra})

    def _save_last(self, collective: bool = True) -> None:
        """``last.pt``, and ``best.pt`` too while no validation has chosen it (it is the latest state)."""
        targets: list[tuple[Path, dict[str, Any]]] = [(self.last, {})]
        if not math.isfinite(self.best):
            targets.append((self.best_path, {"best_source": "last"}))
        self._save(*targets, collective=collective)

    def _held(self) -> str:
        return (
            f"{self.last} holds step {self.saved_step}"
            if self.saved_step is not None
            else "no checkpoint was written yet"
        )
