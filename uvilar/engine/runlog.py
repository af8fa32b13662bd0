"""A training run's log: ``RUN/log.jsonl`` (always) and TensorBoard events (``train.logger: tensorboard``).

``log.jsonl`` holds one JSON object per line, told apart by ``kind``:

* ``step`` — after every optimizer step: ``step``, ``epoch`` (1-based, the epoch being
  trained), ``train`` (every loss term of the batch, rank 0's under DDP), ``lr`` (the rate the
  step used), ``samples_per_s`` (all ranks), ``time_s`` (the step's wall time, loading included);
* ``val`` — a ``train.val_every_steps`` validation: ``step``, ``epoch``, ``val`` (the metrics);
* ``epoch`` — after each epoch: ``epoch`` (epochs done), ``step``, ``lr``, ``time_s``, ``train``
  (the epoch's mean losses), ``val`` (the epoch's validation or null). Rows written before
  ``kind`` existed are epoch rows.

A resumed run first drops the rows written after the state it resumes from, so that the log
reads as one uninterrupted run (no step twice); TensorBoard purges them the same way.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from uvilar.errors import require
from uvilar.io import write_text_atomic


def read_log(path: Path) -> list[dict[str, Any]]:
    """The rows of a ``log.jsonl``; a torn last line (a crash mid-write) is skipped."""
    rows = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def row_kind(row: dict[str, Any]) -> str:
    return str(row.get("kind", "epoch"))


def truncate_log(path: Path, step: int, epochs_done: int) -> None:
    """Keep the rows of the state at ``step`` with ``epochs_done`` complete epochs (atomic rewrite)."""
    if not path.is_file():
        return
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    rows = read_log(path)
    keep = [
        r
        for r in rows
        if int(r.get("step", 0)) <= step and (row_kind(r) != "epoch" or int(r.get("epoch", 0)) <= epochs_done)
    ]
    if len(keep) == len(lines):
        return
    write_text_atomic(path, "".join(json.dumps(r) + "\n" for r in keep))


def _scalars(prefix: str, values: dict[str, Any] | None) -> dict[str, float]:
    return {
        f"{prefix}/{k}": float(v)
        for k, v in (values or {}).items()
        if isinstance(v, (int, float)) and not isinstance(v, bool)
    }


def check_logger(logger: str) -> None:
    """Refuse ``train.logger`` whose package is missing, naming the extra that installs it."""
    if logger == "tensorboard":
        require("tensorboard", "tensorboard", "train.logger tensorboard (--logger tensorboard)")


class RunLog:
    """Appends rows to ``RUN/log.jsonl`` (and TensorBoard); ``enabled=False`` (ranks > 0) writes nothing."""

    def __init__(self, out: Path, step: int, epochs_done: int, logger: str = "jsonl", enabled: bool = True) -> None:
        self.path, self.enabled, self.tb = out / "log.jsonl", enabled, None
        check_logger(logger)
        if not enabled:
            return
        out.mkdir(parents=True, exist_ok=True)
        truncate_log(self.path, step, epochs_done)
        if logger == "tensorboard":
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tensorboard"), purge_step=step + 1 if step > 0 else None)

    def _write(self, row: dict[str, Any], scalars: dict[str, float]) -> None:
        if not self.enabled:
            return
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if self.tb is not None:
            for name, value in scalars.items():
                self.tb.add_scalar(name, value, int(row["step"]))

    def step(
        self, step: int, epoch: int, losses: dict[str, float], lr: float, samples_per_s: float, time_s: float
    ) -> None:
        self._write(
            {
                "kind": "step",
                "step": step,
                "epoch": epoch,
                "train": losses,
                "lr": lr,
                "samples_per_s": samples_per_s,
                "time_s": time_s,
            },
            {**_scalars("train", losses), "lr": lr, "samples_per_s": samples_per_s},
        )

    def val(self, step: int, epoch: int, metrics: dict[str, Any]) -> None:
        self._write({"kind": "val", "step": step, "epoch": epoch, "val": metrics}, _scalars("val", metrics))

    def epoch(
        self,
        epochs_done: int,
        step: int,
        lr: float,
        time_s: float,
        train: dict[str, float],
        val: dict[str, Any] | None,
        png: Path | None = None,
    ) -> None:
        self._write(
            {
                "kind": "epoch",
                "epoch": epochs_done,
                "step": step,
                "lr": lr,
                "time_s": time_s,
                "train": train,
                "val": val,
            },
            {**_scalars("epoch", train), **_scalars("val", val)},
        )
        if self.enabled and png is not None:
            plot_log(self.path, png)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
            self.tb = None


def plot_log(log_path: Path, png_path: Path) -> None:
    """Loss and validation errors per epoch → PNG (a bare Figure: pyplot's backend is left alone)."""
    from uvilar.figures import new_figure, save_figure

    rows = [r for r in read_log(log_path) if row_kind(r) == "epoch"]
    if not rows:
        return
    ep = [r["epoch"] for r in rows]
    fig = new_figure(figsize=(10, 3.5))
    axes = fig.subplots(1, 2)
    axes[0].plot(ep, [r["train"].get("total", float("nan")) for r in rows], "o-")
    axes[0].set(xlabel="epoch", ylabel="train loss", title="training loss")
    for key, label in (
        ("lateral_m_mae", "lateral MAE (m)"),
        ("longitudinal_m_mae", "longitudinal MAE (m)"),
        ("orientation_deg_mae", "orientation MAE (°)"),
    ):
        vals = [r["val"].get(key, float("nan")) if r.get("val") else float("nan") for r in rows]
        axes[1].plot(ep, vals, "o-", label=label)
    axes[1].set(xlabel="epoch", title="validation")
    axes[1].legend()
    fig.tight_layout()
    save_figure(fig, png_path, dpi=100)
