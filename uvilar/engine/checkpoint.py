"""Checkpoints that load with ``torch.load(weights_only=True)``: tensors and plain Python only.

Contents: ``format``, ``model_name``, ``model_config`` (plain dict), ``train_config``,
``data_config``, ``state_dict``, ``optimizer``, ``scheduler``, ``scaler``, ``epoch``, ``step``,
``batch_in_epoch``, ``torch_rng``, ``cuda_rng`` (a list of CUDA generator states: one per device
of a single-process run, or one per rank when ``cuda_rng_ranks`` > 0; empty on CPU),
``best``, ``class_names`` (the map channels, in order), ``init_from`` (``--init-from`` path or
None), ``checksum`` (:func:`payload_checksum`: a damaged file is refused on load). ``best.pt``
adds ``best_source``: ``"validation"`` (lowest validation lateral + longitudinal MAE) or
``"last"`` (no validation has run: the latest state).

A checkpoint is portable: rebuilding a model from it never reads the files its config names
for initialisation (``pretrained_backbone``), since the checkpoint's weights replace them.
"""

from __future__ import annotations

import errno
import hashlib
import io
import logging
import pickle
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from uvilar.errors import UvilarError
from uvilar.io import atomic_file, open_input, short
from uvilar.model.contract import LocalizationModel
from uvilar.model.registry import check_size, construct, get_model_class, meta_shapes

FORMAT = "uvilar-checkpoint/1"
# config fields that load weights from a file when the model is built; skipped when the
# weights come from a checkpoint (the file may not exist on this machine)
FILE_INIT_KEYS = ("pretrained_backbone",)

_log = logging.getLogger(__name__)
_warned: set[str] = set()


def payload_checksum(payload: Mapping[str, Any]) -> str:
    """sha256 over every value of a checkpoint payload but ``checksum``: each tensor's key path,
    dtype, shape and bytes, and the ``repr`` of everything else (the order of keys included)."""
    h = hashlib.sha256()

    def feed(key: str, value: Any) -> None:
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"{key}|tensor|{t.dtype}|{tuple(t.shape)}|".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(value, Mapping):
            h.update(f"{key}|dict|{len(value)}|".encode())
            for k, v in value.items():
                feed(f"{key}/{k!r}", v)
        elif isinstance(value, (list, tuple)):
            h.update(f"{key}|{type(value).__name__}|{len(value)}|".encode())
            for i, v in enumerate(value):
                feed(f"{key}/{i}", v)
        else:
            h.update(f"{key}|{value!r}|".encode())

    for k, v in payload.items():
        if k != "checksum":
            feed(str(k), v)
    return h.hexdigest()


def non_finite_tensors(state: Mapping[str, Any]) -> list[str]:
    """The keys of ``state``'s floating-point tensors that hold NaN or ±inf."""
    return [
        k
        for k, v in state.items()
        if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write atomically (temp file + rename): an interrupted save never leaves a broken file.
    The file records :func:`payload_checksum` (``checksum``), checked when it is loaded."""
    full = {"format": FORMAT, **payload}
    full["checksum"] = payload_checksum(full)
    # serialised in memory, written as plain bytes: a full disk is then an OSError saying so (ENOSPC),
    # not torch's "inline_container.cc … unexpected pos"
    buf = io.BytesIO()
    torch.save(full, buf)
    try:
        with atomic_file(path) as tmp, open(tmp, "wb") as f:
            f.write(buf.getbuffer())
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        try:
            free = f"{shutil.disk_usage(Path(path).parent).free / 2**20:.0f} MiB free"
        except OSError:
            free = "no space left"
        raise UvilarError(
            f"disk full: cannot save checkpoint {path} ({buf.getbuffer().nbytes / 2**20:.0f} MiB; "
            f"{free} there); free space on that disk or train into another --out; the previous "
            f"{Path(path).name}, if any, is unchanged"
        ) from None


def damaged_fix(path: Path) -> str:
    """What to do about a damaged checkpoint: ``--restart`` for a run's ``last.pt``."""
    if path.name == "last.pt" and path.parent.name == "checkpoints":
        return (
            f"rerun `uvilar train` with --restart to train {path.parent.parent} afresh, or copy a good "
            f"step_NNNNNN.pt / epoch_NNN.pt of {path.parent} over it to resume from there"
        )
    return "use another checkpoint (e.g. another step_/epoch_ file of the run) or retrain the model"


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True`` and verify its checksum (files written before
    checkpoints had one load unverified). ``release:NAME`` is a released model (:mod:`uvilar.release`),
    whose file is first checked against its release's sha256."""
    from uvilar.release import resolve_checkpoint

    path = resolve_checkpoint(path)
    if not path.is_file() and not path.exists():
        last = path.with_name("last.pt")
        if path.name == "best.pt" and last.is_file():
            raise UvilarError(f"checkpoint {path} not found (its run predates best.pt without validation); use {last}")
        raise UvilarError(f"checkpoint {path} not found; give a .pt written by `uvilar train`")
    open_input(path, "checkpoint", "checkpoint").close()  # a regular file of a bounded size (not a FIFO)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        if isinstance(e, pickle.UnpicklingError) or "weights_only" in str(e):  # torch's advice to load unsafely: never
            raise UvilarError(
                f"{path} holds pickled Python objects besides tensors, which uvilar never loads (they "
                "can run code); give a .pt written by `uvilar train`"
            ) from None
        reason = short(" ".join(str(e).split()).split(". ")[0], 160)  # torch's first sentence says what failed
        with path.open("rb") as f:
            head = f.read(2)
        if head in (b"", b"PK"):  # a zip (torch.save's format) that does not read: cut or corrupted
            raise UvilarError(f"checkpoint {path} is damaged (it does not read: {reason}); {damaged_fix(path)}") from e
        raise UvilarError(f"{path} is not a uvilar checkpoint ({reason}); give a .pt written by `uvilar train`") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise UvilarError(f"{path} is not a {FORMAT} checkpoint; give a .pt written by `uvilar train`")
    recorded = ckpt.get("checksum")
    if recorded is not None and recorded != payload_checksum(ckpt):
        raise UvilarError(
            f"checkpoint {path} is damaged (its contents do not match the checksum written with it); "
            f"{damaged_fix(path)}"
        )
    return ckpt


def build_for_weights(
    name: str,
    config: Mapping[str, Any],
    state: Mapping[str, Any] | None = None,
    source: str = "the checkpoint",
    fix: str = "use a model config that fits the weights",
    allow_unexpected: bool = False,
) -> LocalizationModel:
    """Plugin ``name`` built for weights that are loaded right after (a checkpoint): the
    :data:`FILE_INIT_KEYS` files are not read, but ``model.config`` keeps them (provenance).

    With ``state`` (the weights), the model is first built on the ``meta`` device and its shapes
    compared with them (:func:`check_state_shapes`); only a config that fits them and stays within
    :data:`uvilar.model.registry.MAX_PARAMETERS` is built for real, so a checkpoint cannot make
    uvilar allocate what its weights do not hold."""
    cls = get_model_class(name)
    full = cls.config_class.from_dict(dict(config))
    skip = {k: None for k in FILE_INIT_KEYS if getattr(full, k, None) is not None}
    built = full.replace(**skip) if skip else full
    if state is not None:
        shapes = meta_shapes(cls, built)
        check_size(name, shapes, fix)
        check_state_shapes(shapes, state, source, fix, allow_unexpected=allow_unexpected)
    model = construct(cls, built)
    model.config = full
    return model


def check_state_shapes(
    own: Mapping[str, torch.Size],
    state: Mapping[str, Any],
    source: str,
    fix: str,
    allow_missing: bool = False,
    allow_unexpected: bool = False,
) -> tuple[list[str], list[str]]:
    """(missing, unexpected) keys of weights ``state`` against a model's state-dict shapes ``own``; a
    UvilarError naming them and ``fix`` for a weight that is not a tensor or has another shape (always)
    and for missing / unexpected keys (unless allowed)."""
    not_tensors = sorted(str(k) for k, v in state.items() if not isinstance(v, torch.Tensor))
    if not_tensors:
        raise UvilarError(
            f"the weights of {source} hold non-tensor entries (e.g. {short(not_tensors[:3])}); "
            "give a checkpoint written by `uvilar train`"
        )
    shapes = sorted(k for k in own.keys() & state.keys() if tuple(own[k]) != tuple(state[k].shape))
    missing, unexpected = sorted(own.keys() - state.keys()), sorted(state.keys() - own.keys())
    if shapes:
        detail = ", ".join(f"{k} {tuple(state[k].shape)} vs {tuple(own[k])}" for k in shapes[:3])
        raise UvilarError(
            f"the weights of {source} do not fit this model config ({len(shapes)} of other shapes: "
            f"{short(detail)}{', …' if len(shapes) > 3 else ''}); {fix}"
        )
    bad = (missing if not allow_missing else []) + (unexpected if not allow_unexpected else [])
    if bad:
        raise UvilarError(
            f"the weights of {source} do not fit this model config (missing {short(missing[:4])}, "
            f"unexpected {short(unexpected[:4])}); {fix}"
        )
    return missing, unexpected


def load_weights(
    model: LocalizationModel,
    state: Mapping[str, torch.Tensor],
    source: str,
    fix: str,
    allow_missing: bool = False,
    allow_unexpected: bool = False,
) -> tuple[list[str], list[str]]:
    """Load ``state`` into ``model``; returns (missing, unexpected) keys.

    Weights whose shapes differ are always refused (UvilarError naming them and ``fix``); missing or
    unexpected keys are refused unless allowed."""
    own = {k: v.shape for k, v in model.state_dict().items()}
    missing, unexpected = check_state_shapes(own, state, source, fix, allow_missing, allow_unexpected)
    model.load_state_dict(dict(state), strict=False)
    return missing, unexpected


def check_class_names(
    trained: Sequence[str] | None, data_classes: Sequence[str] | None, checkpoint: str, data: str
) -> None:
    """Refuse data whose map channels are not the ones the checkpoint was trained on, in order.

    ``trained`` empty (a checkpoint written before uvilar recorded them): a warning, once per
    checkpoint. ``data_classes`` None (a dataset that does not say): nothing to check."""
    if data_classes is None:
        return
    if not trained:
        if checkpoint not in _warned:
            _warned.add(checkpoint)
            _log.warning(
                "%s records no map class names (an older checkpoint), so the channel order "
                "of %s cannot be checked; make sure its stores use the training taxonomy",
                checkpoint,
                data,
            )
        return
    if list(trained) == list(data_classes):
        return
    raise UvilarError(
        f"the map classes of {data} are {list(data_classes)} but {checkpoint} was trained on "
        f"{list(trained)} (channel order matters); use a store built with the training taxonomy "
        "(--store KEY=PATH), or train a model on this one"
    )


def class_names_of(dataset: Any) -> list[str] | None:
    """The map channels' class names a dataset declares (None when it declares none)."""
    names = getattr(dataset, "class_names", None)
    return None if names is None else [str(n) for n in names]


def model_from_checkpoint(
    path: str | Path, device: str | torch.device = "cpu", overrides: Sequence[str] = ()
) -> tuple[LocalizationModel, dict[str, Any]]:
    """Rebuild the model (plugin + config from the file) with its weights, in eval mode.

    ``overrides``: ``model.config.KEY=VALUE`` strings (``--set``) applied to the recorded config;
    keys that change parameter shapes are refused when the weights do not fit."""
    from uvilar.engine.config import model_config_overrides

    ckpt = load_checkpoint(path)
    if not isinstance(ckpt.get("model_name"), str) or not isinstance(ckpt.get("model_config"), Mapping):
        raise UvilarError(f"{path} records no model name and config; give a .pt written by `uvilar train`")
    if not isinstance(ckpt.get("state_dict"), Mapping):
        raise UvilarError(f"{path} holds no state_dict of weights; give a .pt written by `uvilar train`")
    config = dict(ckpt["model_config"])
    fix = f"use a model config that fits {path}"
    if overrides:
        config = model_config_overrides(ckpt["model_name"], config, overrides)
        fix = "override only model.config keys that keep the parameter shapes (e.g. not dim or backbone_width)"
    bad = non_finite_tensors(ckpt["state_dict"])
    if bad:
        raise UvilarError(
            f"checkpoint {path} holds non-finite weights (NaN or inf in {len(bad)} tensors, e.g. "
            f"{', '.join(bad[:3])}); it would predict NaN: use an earlier checkpoint of the run or "
            "retrain with a lower train.lr"
        )
    state = ckpt["state_dict"]
    # the config is checked against the weights on the meta device before the model is allocated
    model = build_for_weights(ckpt["model_name"], config, state, str(path), fix, allow_unexpected=bool(overrides))
    _, unexpected = load_weights(model, ckpt["state_dict"], str(path), fix, allow_unexpected=bool(overrides))
    if unexpected:
        _log.warning("--set leaves %d weights of %s unused (e.g. %s)", len(unexpected), path, ", ".join(unexpected[:3]))
    return model.to(device).eval(), ckpt
