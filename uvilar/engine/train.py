"""Training loop over any model plugin: AdamW, warmup + schedule, clipping, AMP on CUDA,
atomic weights-only checkpoints, exact resume, per-epoch validation, DDP under torchrun.

Run directory layout::

    RUN/config.yaml            resolved run config (data-derived model fields filled in)
    RUN/checkpoints/last.pt    latest state (resume point); best.pt: lowest val lateral + longitudinal MAE;
                           epoch_NNN.pt after each epoch
    RUN/log.jsonl              one JSON line per epoch: losses, LR, validation metrics, timing
    RUN/metrics.png            training loss and validation errors per epoch
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import yaml
from torch.utils.data import DataLoader, Dataset, Sampler
from tqdm import tqdm

from uvilar.batch import Batch
from uvilar.engine.checkpoint import load_checkpoint, save_checkpoint
from uvilar.engine.config import RunConfig, TrainConfig
from uvilar.engine.infer import predict_dataset
from uvilar.errors import UvilarError
from uvilar.metrics import pose_errors, summarize
from uvilar.model.contract import LocalizationModel
from uvilar.model.registry import build_model, get_model_class


class EpochSampler(Sampler[int]):
    """A seeded permutation per epoch, sharded by rank, that can start mid-epoch (exact resume)."""

    def __init__(self, n: int, seed: int, rank: int = 0, world: int = 1) -> None:
        self.n, self.seed, self.rank, self.world = n, seed, rank, world
        self.epoch, self.start = 0, 0

    def indices(self) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
        perm = torch.randperm(self.n, generator=g).tolist()
        per_rank = len(perm) // self.world if self.world > 1 else len(perm)
        return perm[self.rank::self.world][:per_rank]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices()[self.start:])

    def __len__(self) -> int:
        return len(self.indices()) - self.start


def fill_from_data(model_name: str, model_config: dict[str, Any], sample: dict[str, Any]) -> dict[str, Any]:
    """Set the data-derived fields (map channels, map resolution) that the plugin config declares."""
    cfg = dict(model_config)
    fields = get_model_class(model_name).config_class.__dataclass_fields__
    data = {"in_channels": int(sample["map"].shape[0]), "map_resolution_m": float(sample["map_resolution_m"])}
    for key, value in data.items():
        if key in fields:
            if cfg.get(key) not in (None, value):
                raise UvilarError(f"model config {key} = {cfg[key]} but the data has {value}; remove it from the config")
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


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> DistInfo:
    """Join the torchrun process group from its env vars; a plain run (no WORLD_SIZE) is rank 0 of 1."""
    if "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))


def plot_log(log_path: Path, png_path: Path) -> None:
    """Loss and validation errors per epoch → PNG (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    if not rows:
        return
    ep = [r["epoch"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    axes[0].plot(ep, [r["train"]["total"] for r in rows], "o-")
    axes[0].set(xlabel="epoch", ylabel="train loss", title="training loss")
    for key, label in (("lateral_m_mae", "lateral MAE (m)"), ("longitudinal_m_mae", "longitudinal MAE (m)"),
                       ("orientation_deg_mae", "orientation MAE (°)")):
        vals = [r["val"].get(key, float("nan")) if r.get("val") else float("nan") for r in rows]
        axes[1].plot(ep, vals, "o-", label=label)
    axes[1].set(xlabel="epoch", title="validation")
    axes[1].legend()
    fig.tight_layout()
    tmp = png_path.with_name(png_path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, png_path)


def validate(model: LocalizationModel, dataset: Dataset[Any], collate_fn: Callable[[list[Any]], Batch],
             cfg: TrainConfig, device: torch.device) -> dict[str, Any]:
    rows = predict_dataset(model, dataset, collate_fn, batch_size=cfg.batch_size, device=device, quiet=True,
                           max_batches=cfg.val_max_batches)
    errs = pose_errors([r["pose_world"] for r in rows], [r["gt_pose_world"] for r in rows])
    return summarize(errs)


def train(
    run: RunConfig, train_set: Dataset[Any], out_dir: str | Path, collate_fn: Callable[[list[Any]], Batch],
    val_set: Dataset[Any] | None = None, device: str = "cpu", resume: bool = True, quiet: bool = False,
    stop_at_step: int | None = None,
) -> Path:
    """Train ``run.model_name`` on ``train_set``; returns the path of ``last.pt``.

    Rerunning with the same ``out_dir`` resumes from ``checkpoints/last.pt`` (same
    weights, optimizer, schedule, RNG and position in the epoch as when it stopped).
    ``stop_at_step`` pauses after that many steps in total (checkpointed in ``last.pt``) while the
    LR schedule keeps its horizon (``max_steps`` / ``epochs``): training in chunks with a growing
    ``stop_at_step`` ends with the weights of one uninterrupted run. (Raising ``max_steps`` between
    runs instead stretches the schedule: a cosine decay that reached 0 would restart.)
    """
    out = Path(out_dir)
    ckpt_dir = out / "checkpoints"
    last = ckpt_dir / "last.pt"
    info = init_distributed(device)
    dev = torch.device(f"cuda:{info.local_rank}" if device.startswith("cuda") and info.world > 1 else device)
    cfg = run.train
    state = load_checkpoint(last) if (resume and last.is_file()) else None
    if state is not None:
        model_config = state["model_config"]
        if state["model_name"] != run.model_name:
            raise UvilarError(f"{last} is a {state['model_name']!r} run, not {run.model_name!r}; use a new --out")
    else:
        if len(train_set) == 0:  # type: ignore[arg-type]
            raise UvilarError("the training split is empty; check --data and train.train_split")
        model_config = fill_from_data(run.model_name, run.model_config, train_set[0])
    torch.manual_seed(cfg.seed)
    model = build_model(run.model_name, model_config).to(dev)
    resolved = RunConfig(run.model_name, model.config.to_dict(), cfg, run.data)
    if info.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.yaml").write_text(yaml.safe_dump(resolved.to_dict(), sort_keys=False))
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.optimizer == "adamw":
        opt: torch.optim.Optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    elif cfg.optimizer == "adam":
        opt = torch.optim.Adam(params, lr=cfg.lr)
    else:
        opt = torch.optim.SGD(params, lr=cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)
    sampler = EpochSampler(len(train_set), cfg.seed, info.rank, info.world)  # type: ignore[arg-type]
    steps_per_epoch = math.ceil(len(sampler.indices()) / cfg.batch_size)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, make_lr_lambda(cfg, steps_per_epoch))
    use_amp = cfg.amp and dev.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    epoch, step, batch_in_epoch, best = 0, 0, 0, float("inf")
    if state is not None:
        model.load_state_dict(state["state_dict"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        scaler.load_state_dict(state["scaler"])
        epoch, step, batch_in_epoch, best = state["epoch"], state["step"], state["batch_in_epoch"], state["best"]
        torch.set_rng_state(state["torch_rng"])
    net: torch.nn.Module = model
    if info.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dev.index] if dev.type == "cuda" else None)

    def payload() -> dict[str, Any]:
        return {"model_name": run.model_name, "model_config": model.config.to_dict(), "train_config": cfg.to_dict(),
                "data_config": run.data.to_dict(),
                "state_dict": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "scaler": scaler.state_dict(), "epoch": epoch, "step": step, "batch_in_epoch": batch_in_epoch,
                "torch_rng": torch.get_rng_state(), "best": best,
                "class_names": list(getattr(train_set, "class_names", []) or [])}

    def save(path: Path) -> None:
        if info.main:
            save_checkpoint(path, payload())

    def more() -> bool:  # below max_steps and the pause point (reads the loop's `step`)
        return (cfg.max_steps is None or step < cfg.max_steps) and (stop_at_step is None or step < stop_at_step)

    log_path = out / "log.jsonl"
    try:
        while epoch < cfg.epochs and more():
            sampler.epoch, sampler.start = epoch, batch_in_epoch * cfg.batch_size
            set_epoch = getattr(train_set, "set_epoch", None)
            if callable(set_epoch):  # LocalizationDataset: per-epoch augmentation draws
                set_epoch(epoch)
            # its own generator: creating the iterator must not draw from the global RNG, or a
            # resumed run would see a different random sequence than an uninterrupted one
            loader = DataLoader(train_set, batch_size=cfg.batch_size, sampler=sampler, collate_fn=collate_fn,
                                num_workers=cfg.num_workers, drop_last=False,
                                generator=torch.Generator().manual_seed(cfg.seed + epoch))
            model.train()
            sums: dict[str, float] = {}
            count = 0
            t0 = time.perf_counter()
            bar = tqdm(loader, total=steps_per_epoch, initial=batch_in_epoch, desc=f"epoch {epoch + 1}/{cfg.epochs}",
                       unit="batch", disable=quiet or not info.main, dynamic_ncols=True)
            for batch in bar:
                batch = to_device(batch, dev)
                with torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=use_amp):
                    output = net(batch)
                    losses = model.loss(batch, output)
                if not torch.isfinite(losses["total"]):
                    raise UvilarError(
                        f"non-finite loss at step {step} ({ {k: float(v) for k, v in losses.items()} }); "
                        "lower train.lr or enable grad clipping"
                    )
                opt.zero_grad(set_to_none=True)
                scaler.scale(losses["total"]).backward()
                if cfg.grad_clip_norm > 0:
                    scaler.unscale_(opt)
                    torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip_norm)
                scaler.step(opt)
                scaler.update()
                sched.step()
                step += 1
                batch_in_epoch += 1
                count += 1
                for k, v in losses.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                bar.set_postfix(loss=f"{float(losses['total'].detach()):.3f}", lr=f"{sched.get_last_lr()[0]:.2e}")
                if step % cfg.checkpoint_every_steps == 0:
                    save(last)
                if not more():
                    break
            bar.close()
            if batch_in_epoch >= steps_per_epoch:  # epoch complete: validate, log, move on
                train_means = {k: v / max(count, 1) for k, v in sums.items()}
                val = validate(model, val_set, collate_fn, cfg, dev) if (val_set is not None and info.main) else None
                if info.world > 1:
                    dist.barrier()  # the other ranks wait for rank 0's validation
                epoch, batch_in_epoch = epoch + 1, 0
                if val is not None and info.main:
                    score = val["lateral_m_mae"] + val["longitudinal_m_mae"]
                    if score < best:
                        best = score
                        save(ckpt_dir / "best.pt")
                if info.main:
                    with log_path.open("a") as f:
                        f.write(json.dumps({"epoch": epoch, "step": step, "lr": sched.get_last_lr()[0],
                                            "time_s": time.perf_counter() - t0, "train": train_means,
                                            "val": val}) + "\n")
                    plot_log(log_path, out / "metrics.png")
                    save(ckpt_dir / f"epoch_{epoch:03d}.pt")
            save(last)
    except KeyboardInterrupt:
        save(last)  # the position reached so far; rerun the same command to resume
        raise
    finally:
        if info.world > 1 and dist.is_initialized():
            dist.barrier()
    return last
