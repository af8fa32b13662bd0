"""Process-group and random-state plumbing of training: one process, or DDP ranks under torchrun.

A plain run is rank 0 of 1 (:class:`DistInfo` defaults) and every helper here is then a no-op
or its single-process equivalent, so the training loop is written once for both.

* the process group — :func:`init_distributed` (from torchrun's env vars), :func:`rank_device`
  (each rank's own GPU), :func:`sync_batchnorm` and :func:`ddp_module` (the model as the ranks
  train it), :func:`broadcast_buffers`, :func:`barrier`;
* collectives — :func:`gather` (every rank's object, in rank order);
* sharded validation — :func:`val_shard` (a rank's frames) and :func:`merge_errors` (the ranks'
  per-frame errors as one process would have them);
* random state for an exact resume — :func:`rng_state` / :func:`restore_rng`: the record a
  checkpoint holds (keys ``torch_rng``, ``cuda_rng``, ``cuda_rng_ranks``; the format is part of
  the checkpoint format, see :mod:`uvilar.engine.checkpoint`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeVar, cast

import numpy as np
import torch
import torch.distributed as dist
from numpy.typing import NDArray

_log = logging.getLogger(__name__)

ModuleT = TypeVar("ModuleT", bound=torch.nn.Module)


@dataclass
class DistInfo:
    """This process's place in the run: ``rank`` of ``world`` processes, ``local_rank`` on its machine."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the process that writes (checkpoints, logs, the run config) and reports."""
        return self.rank == 0


def init_distributed(device: str) -> DistInfo:
    """Join the torchrun process group from its env vars; a plain run (no WORLD_SIZE) is rank 0 of 1."""
    if "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))


def rank_device(device: str, info: DistInfo) -> torch.device:
    """``device``, or under DDP on CUDA this rank's own GPU (made the current one)."""
    dev = torch.device(f"cuda:{info.local_rank}" if device.startswith("cuda") and info.world > 1 else device)
    if dev.type == "cuda" and info.world > 1:
        torch.cuda.set_device(dev)  # NCCL collectives (all_gather_object) run on the current device
    return dev


def sync_batchnorm(model: ModuleT, dev: torch.device, info: DistInfo) -> ModuleT:
    """``model`` with its BatchNorm layers synchronised across the ranks (DDP on CUDA), else as it is."""
    if info.world > 1 and dev.type == "cuda":
        return cast(ModuleT, torch.nn.SyncBatchNorm.convert_sync_batchnorm(model))  # type: ignore[no-untyped-call]
    return model


def ddp_module(model: torch.nn.Module, dev: torch.device, info: DistInfo) -> torch.nn.Module:
    """The module the steps call: ``model`` wrapped in DistributedDataParallel under DDP, else itself."""
    if info.world > 1:
        return torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    return model


def broadcast_buffers(model: torch.nn.Module, info: DistInfo) -> None:
    """Give every rank rank 0's buffers (BatchNorm statistics); a collective under DDP."""
    if info.world > 1:
        for buffer in model.buffers():
            dist.broadcast(buffer, 0)


def barrier(info: DistInfo) -> None:
    """Wait for every rank (under DDP, while the process group is up)."""
    if info.world > 1 and dist.is_initialized():
        dist.barrier()


def gather(obj: Any, info: DistInfo) -> list[Any]:
    """``obj`` of every rank, in rank order (a collective under DDP)."""
    if info.world == 1:
        return [obj]
    out: list[Any] = [None] * info.world
    dist.all_gather_object(out, obj)
    return out


def rng_state(dev: torch.device, info: DistInfo, collective: bool = True) -> dict[str, Any]:
    """The random generators' states for an exact resume: CPU, and CUDA when it is used — every
    device's state in a single process, each rank's own device under DDP (gathered: every rank
    must call; ``collective=False``, for a save only rank 0 reaches, records no CUDA state)."""
    state: dict[str, Any] = {"torch_rng": torch.get_rng_state(), "cuda_rng": [], "cuda_rng_ranks": 0}
    if dev.type == "cuda" and torch.cuda.is_available():
        if info.world == 1:
            state["cuda_rng"] = list(torch.cuda.get_rng_state_all())
        elif collective:
            state["cuda_rng"] = gather(torch.cuda.get_rng_state(dev), info)
            state["cuda_rng_ranks"] = info.world
    return state


def restore_rng(state: dict[str, Any], dev: torch.device, info: DistInfo) -> None:
    """Set the generators from :func:`rng_state`'s record; a CUDA record on a CPU run is ignored."""
    torch.set_rng_state(state["torch_rng"])
    cuda = list(state.get("cuda_rng") or [])
    if not cuda or dev.type != "cuda" or not torch.cuda.is_available():
        return
    ranks = int(state.get("cuda_rng_ranks") or 0)
    if ranks == 0 and info.world == 1:
        for index, s in enumerate(cuda[: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(s, index)
    elif ranks == info.world:
        torch.cuda.set_rng_state(cuda[info.rank], dev)
    elif info.main:
        _log.warning(
            "the checkpoint's CUDA random state is from %d process(es), this run has %d: "
            "CUDA random streams start afresh",
            max(ranks, 1),
            info.world,
        )


def val_shard(n: int, batch_size: int, max_batches: int | None = None, rank: int = 0, world: int = 1) -> list[int]:
    """The validation frames of ``rank`` of ``world``: every ``world``-th of the first
    ``max_batches × batch_size`` (all with None); the shards partition one process's frames."""
    total = n if max_batches is None else min(n, max_batches * batch_size)
    return list(range(rank, total, world))


def merge_errors(parts: Sequence[dict[str, list[float]]]) -> dict[str, NDArray[np.float64]]:
    """The shards' errors (each with its frames' ``index``) as one set, in frame order (as one
    process would have them)."""
    order = np.argsort(np.concatenate([np.asarray(p["index"]) for p in parts]), kind="stable")
    return {
        k: np.concatenate([np.asarray(p[k], dtype=np.float64) for p in parts])[order] for k in parts[0] if k != "index"
    }
