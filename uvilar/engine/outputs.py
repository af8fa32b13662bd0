"""Output folders of the engine: where ``--out`` may write, and what ``--force`` may replace.

* :func:`check_out_location` — the folders above ``--out`` must be folders (not a regular file),
  checked before any work starts;
* :func:`check_replaceable_predictions` / :func:`replace_dir` — ``uvilar infer | evaluate | track
  --force`` replace only a prediction folder uvilar wrote (``meta.json`` with the prediction
  format, and nothing in it that uvilar does not write), never an input (a sample set, a run, a
  tile store) or a foreign folder; the replacement is atomic: the new folder is written beside,
  the old one renamed aside, the new one renamed in, and only then the old one deleted;
* :func:`check_run_dir` — ``uvilar train --out`` writes into a new or empty folder or a run it wrote;
* :class:`OutputLock` — one writer per output folder: a second ``uvilar train`` into the same RUN
  fails at once (:class:`uvilar.outputs.OutputLock`: an owner record and its ``flock``, which the OS
  releases when its process dies; the one staleness rule where the flock cannot be trusted).

This module is the compatibility surface of :mod:`uvilar.outputs` for the engine: its names and
signatures stay for their callers; the lock, the staleness rule and the staged replacement live there.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from uvilar import outputs
from uvilar.errors import UvilarError
from uvilar.io import read_input_text

PREDICTIONS_FORMAT = "uvilar-predictions/1"
# what uvilar writes into a prediction folder (infer, evaluate, track)
PREDICTION_ENTRIES = frozenset(
    {
        "meta.json",
        "predictions.jsonl",
        "figures",
        "evaluation.json",
        "evaluation.md",
        "per_frame.csv",
        "drive.png",
        "tracking.json",
        "tracking.md",
    }
)
# what `uvilar train` writes into a run folder
RUN_ENTRIES = frozenset({"config.yaml", "checkpoints", "log.jsonl", "metrics.png", "tensorboard", ".lock"})
# the metadata files that mark the other artefacts uvilar writes (never to be replaced by a prediction)
_ARTEFACT_MARKERS = {"manifest.json": "a sample set", "zarr.json": "a tile store", "checkpoints": "a training run"}


def check_out_location(path: str | Path, flag: str = "--out") -> None:
    """Refuse a ``path`` below a regular file (``file.txt/pred``): nothing could be written there."""
    parent = outputs.file_above(path)
    if parent is not None:
        raise UvilarError(
            f"{flag} {path} is under {parent}, which is a file, not a folder; "
            f"choose a {flag} whose parent folders are folders"
        )


def _describe(path: Path) -> str | None:
    """What uvilar artefact other than a prediction folder ``path`` is, if any."""
    for marker, what in _ARTEFACT_MARKERS.items():
        if (path / marker).exists():
            return what
    return None


def is_prediction_dir(path: str | Path) -> bool:
    p = Path(path)
    try:  # not a FIFO (it would block), not unbounded
        meta = json.loads(read_input_text(p / "meta.json", "json", "prediction meta"))
    except (UvilarError, ValueError, RecursionError):
        return False
    return isinstance(meta, dict) and meta.get("format") == PREDICTIONS_FORMAT


def check_replaceable_predictions(out: str | Path, force: bool) -> None:
    """Refuse to write predictions to ``out`` unless it is new, or ``force`` and a prediction
    folder that uvilar wrote (nothing foreign inside). Called before the work and again before
    the replacement."""
    p = Path(out)
    check_out_location(p)
    if not (p.exists() or p.is_symlink()):
        return
    if not force:
        raise UvilarError(f"{out} already exists; choose another --out or pass --force to replace it")
    if p.is_symlink():
        raise UvilarError(
            f"--out {out} is a symbolic link; --force replaces only a prediction folder itself, "
            "so give the folder's own path or another --out"
        )
    if not p.is_dir():
        raise UvilarError(
            f"--out {out} is a file, not a prediction folder; --force replaces only a folder "
            "written by `uvilar infer` / `track`, so choose another --out"
        )
    what = _describe(p)
    if what is not None:
        raise UvilarError(
            f"--out {out} is {what}, not a prediction folder; --force never replaces an input, so choose another --out"
        )
    if not is_prediction_dir(p):
        raise UvilarError(
            f"--out {out} is not a prediction folder (no meta.json with format "
            f"{PREDICTIONS_FORMAT}); --force replaces only a folder written by `uvilar infer` / "
            "`track`, so choose another --out"
        )
    foreign = sorted(e.name for e in p.iterdir() if e.name not in PREDICTION_ENTRIES and not e.name.endswith(".tmp"))
    if foreign:
        shown = ", ".join(foreign[:3]) + (", …" if len(foreign) > 3 else "")
        raise UvilarError(
            f"--out {out} holds files uvilar did not write ({shown}); move them out of it or choose "
            "another --out (--force replaces only what uvilar wrote)"
        )


def replace_dir(out: str | Path, fill: Callable[[Path], None], force: bool = False) -> Path:
    """Write a folder at ``out`` atomically (:func:`uvilar.outputs.replace_dir`): ``fill(tmp)`` writes it
    beside ``out``, which then takes its name (an existing prediction folder is swapped out and deleted
    only after the swap; see :func:`check_replaceable_predictions`). An error or Ctrl-C while filling
    leaves ``out`` as it was and no temporary folder behind."""
    return outputs.replace_dir(out, fill, check=lambda dest: check_replaceable_predictions(dest, force))


def check_run_dir(out: str | Path) -> None:
    """``uvilar train --out``: a new or empty folder, or a run folder uvilar wrote; never an input
    (a sample set, a tile store, a prediction folder) or a foreign folder."""
    p = Path(out)
    check_out_location(p)
    if not (p.exists() or p.is_symlink()):
        return
    if not p.is_dir():
        raise UvilarError(f"--out {out} is a file, not a run folder; choose a new folder for the run")
    # a lock's temporary record or moved-away file (``.lock.HOST.PID.RANDOM.tmp``) a killed writer left
    entries = {e.name for e in p.iterdir() if not e.name.startswith(".lock.")}
    if not entries:
        return
    if "checkpoints" in entries or "log.jsonl" in entries:
        if "manifest.json" not in entries and "zarr.json" not in entries:
            return
    if is_prediction_dir(p):
        raise UvilarError(f"--out {out} is a prediction folder, not a training run; choose a new folder for the run")
    what = _describe(p)
    if what is not None and what != "a training run":
        raise UvilarError(
            f"--out {out} is {what}, not a training run; choose a new folder for the run "
            "(training never writes into an input)"
        )
    if entries <= RUN_ENTRIES:  # a run stopped before its first checkpoint (config.yaml only)
        return
    foreign = sorted(entries - RUN_ENTRIES)
    shown = ", ".join(foreign[:3]) + (", …" if len(foreign) > 3 else "")
    raise UvilarError(
        f"--out {out} is a folder that is not a uvilar run (it holds {shown}); choose a new or empty folder for the run"
    )


class OutputLock(outputs.OutputLock):
    """An exclusive, non-blocking lock of an output folder: :class:`uvilar.outputs.OutputLock` on
    ``folder/.lock`` (or ``lock_file``), with the engine's messages (``FOLDER is in use by another WHAT
    (HOLDER); FIX``). The lock file is removed on release (``remove`` is kept for its callers)."""

    def __init__(
        self,
        folder: str | Path,
        what: str = "run",
        fix: str = "wait for it to finish, or choose another --out",
        lock_file: str | Path | None = None,
        remove: bool = False,
    ) -> None:
        self.folder, self.what, self.remove = Path(folder), what, remove
        super().__init__(
            Path(lock_file) if lock_file is not None else self.folder / ".lock",
            subject=str(self.folder),
            busy=f"{self.folder} is in use by another {what}",
            fix=fix,
            by=what,
        )
        self.lock_file = self.path


def prediction_lock(out: str | Path) -> OutputLock:
    """One writer per prediction folder (``uvilar infer | evaluate | track --out PRED``): the lock
    is ``.PRED.lock`` beside PRED (PRED itself is swapped in whole at the end), taken before any
    work, so a second command writing the same PRED fails at once instead of after its inference."""
    dest = Path(out)
    return OutputLock(
        dest,
        "command writing predictions",
        "wait for it to finish, or choose another --out",
        lock_file=dest.parent / f".{dest.name}.lock",
        remove=True,
    )
