"""Class colours: the one compositor of per-class coverage into an RGB picture.

Every picture of map classes goes through :func:`blend_classes`: the store previews
(:func:`uvilar.maps.preview.composite`), the demo report's maps (:mod:`uvilar.report`) and the
inference figures' crops (:func:`uvilar.engine.viz.map_rgb`). They differ only in their
arguments: the palette (a store's legend colours, :func:`class_colours`, or a fixed one for a
crop without its store), the background, the opacity and the order of the layers
(:func:`layer_order`: areas under lines under points).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, DTypeLike, NDArray

from uvilar.maps.taxonomy import check_color


class ClassStyle(Protocol):
    """What a class needs to be drawn: a store's ``ClassInfo`` has it."""

    @property
    def name(self) -> str: ...
    @property
    def kind(self) -> str: ...
    @property
    def color(self) -> str: ...


KIND_ORDER = {"area": 0, "line": 1, "point": 2}  # lower layers first; another kind sits with the lines


def class_colours(classes: Sequence[ClassStyle], where: str = "") -> NDArray[np.float64]:
    """The legend colours (``#RRGGBB``) of ``classes`` → float[C, 3] in 0 … 255; a colour that is
    not ``#RRGGBB`` is an error naming the class (and ``where``, e.g. the store)."""
    prefix = f"{where}: " if where else ""
    out = np.zeros((len(classes), 3))
    for k, c in enumerate(classes):
        hex6 = check_color(c.color, f"{prefix}class {c.name!r}").lstrip("#")
        out[k] = [int(hex6[i : i + 2], 16) for i in (0, 2, 4)]
    return out


def layer_order(classes: Sequence[ClassStyle]) -> list[int]:
    """Class indices in drawing order: areas, then lines, then points, each in class order."""
    return sorted(range(len(classes)), key=lambda i: (KIND_ORDER.get(classes[i].kind, 1), i))


def blend_classes(
    coverage: ArrayLike,
    colours: ArrayLike,
    background: ArrayLike,
    *,
    full: float = 255.0,
    opacity: float = 1.0,
    order: Iterable[int] | None = None,
    channel_axis: int = 0,
    dtype: DTypeLike = np.float32,
) -> NDArray[np.floating[Any]]:
    """Per-class coverage → an RGB picture: each class, in ``order`` (default: class order), laid
    over the picture so far with its coverage ÷ ``full`` × ``opacity`` as the alpha.

    ===========  =========================================  ==========================================
    coverage     [C, H, W] (``channel_axis=0``) or          0 … ``full`` (uint8 0 … 255, or float 0 … 1
                 [H, W, C] (``channel_axis=-1``)            with ``full=1``); values outside are clipped
    colours      [C, 3]                                     in the units of ``background``
    background   [3]                                        e.g. 0 … 255, or 0 … 1
    returns      ``dtype`` [H, W, 3]                        the same units; not rounded
    ===========  =========================================  ==========================================
    """
    cov = np.moveaxis(np.asarray(coverage), channel_axis, 0)
    cols = np.asarray(colours, dtype)
    img = np.empty((*cov.shape[1:], 3), dtype)
    img[:] = np.asarray(background, dtype)
    for c in range(cov.shape[0]) if order is None else order:
        alpha = np.clip(cov[c].astype(dtype), 0, full) / full
        if not alpha.any():
            continue
        if opacity != 1.0:
            alpha = alpha * opacity
        img += alpha[..., None] * (cols[c] - img)
    return img
