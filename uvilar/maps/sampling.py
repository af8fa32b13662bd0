"""Area-correct rotated sampling of coverage: which level, which footprint, cv2 kernels.

A crop pixel coarser than the store is an area average of the store's raster, never a
bilinear point sample at the crop's pitch, which aliases thin classes (a 0.5 m centreline
seen at 1 m/px appears or vanishes with the sub-pixel phase). :func:`sampling_plan`
picks one of three ways (``TileStore.crop(..., sampling=…)``):

- ``exact``: the mean of ``s × s`` bilinear samples of full resolution on a grid ``s``
  times finer than the crop, box-reduced: the rotated pixel's area average.
- ``box``: full resolution box-filtered ``s × s`` (axis-aligned), then one bilinear sample
  per crop pixel: the same footprint, not rotated with the crop. The filtered window is
  kept, so along a drive it costs one warp at the crop's size.
- ``level``: one bilinear sample of the pyramid level at the crop's resolution: reads the
  least, and its footprint is one level pixel wider (the level's box plus bilinear).

Measured on the 13-class Bayreuth OSM store (20 rotated 64 m crops; relative difference =
mean |crop − reference| / mean reference, reference = the 0.25 m crop box-averaged; the
worst class): exact 0.5 % at 0.5 m/px and 0.8 % at 1 m/px; box 2.7 % and 3.3 %; level
34 % and 43 %; point sampling (format 1) 15 % and 50 %. Speeds: ``benchmarks/bench_maps.py``.
The rest of this module are the array kernels a crop runs per group of up to four classes
(cv2's fast 4-channel path).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from uvilar.errors import UvilarError


@dataclass(frozen=True)
class LevelTile:
    """One decoded chunk square of a level, all classes: per group of classes (see
    :func:`class_groups`) ``uint8[512, 512, lanes]`` (``uint8[512, 512]`` for a one-class
    group), or None where the group is all zero there."""

    groups: tuple[NDArray[np.uint8] | None, ...]

    @property
    def nbytes(self) -> int:
        return 256 + sum(g.nbytes for g in self.groups if g is not None)


def class_groups(num_classes: int, pixels_per_class: Sequence[float] | None = None) -> tuple[tuple[int, ...], ...]:
    """Classes packed four to a group for cv2's 4-channel warps, most common first.

    A crop warps only the groups present under it, so grouping the classes that are
    usually present together (the most pixels in the store: roads, buildings, their
    lines) and the rare ones apart saves warps: ~2 instead of ~2.6 per crop in Monaco.
    """
    order = list(range(num_classes))
    if pixels_per_class is not None and len(pixels_per_class) == num_classes:
        order.sort(key=lambda k: -float(pixels_per_class[k]))
    return tuple(tuple(order[i : i + 4]) for i in range(0, num_classes, 4))


def decode_tile(planes: dict[int, NDArray[np.uint8]], groups: Sequence[Sequence[int]]) -> LevelTile:
    """Pack non-empty class planes {class: uint8[P, P]} into the lanes of their groups (the
    last group may have fewer than four)."""
    packed: list[NDArray[np.uint8] | None] = []
    for classes in groups:
        if not any(k in planes for k in classes):
            packed.append(None)
            continue
        shape = next(iter(planes.values())).shape
        lanes = [planes.get(k, np.zeros(shape, np.uint8)) for k in classes]
        packed.append(np.ascontiguousarray(lanes[0]) if len(lanes) == 1 else np.asarray(cv2.merge(lanes), np.uint8))
    return LevelTile(tuple(packed))


SAMPLINGS = ("exact", "box", "level")


def sampling_plan(
    store_resolution_m: float, level_factors: Sequence[int], resolution_m: float, sampling: str = "exact"
) -> tuple[int, int, bool]:
    """(level factor, s, box) for a crop at ``resolution_m``: read level ``factor``; ``box``
    False: take s × s bilinear samples per crop pixel and average them; True: box-filter
    the level s × s (axis-aligned) and take one bilinear sample per crop pixel.

    ``exact``: s = ceil(resolution_m / store resolution) samples of full resolution.
    ``box``: the same footprint, axis-aligned instead of rotated with the crop.
    ``level``: one sample of the coarsest pyramid level not coarser than ``resolution_m``.
    """
    if not resolution_m > 0:
        raise UvilarError(f"crop resolution_m must be > 0 metres per pixel, got {resolution_m}")
    if sampling not in SAMPLINGS:
        raise UvilarError(f"sampling {sampling!r} is not one of {list(SAMPLINGS)}")
    s = max(1, math.ceil(resolution_m / store_resolution_m - 1e-6))
    if sampling == "level":
        fitting = [f for f in level_factors if store_resolution_m * f <= resolution_m * (1 + 1e-6)]
        return (max(fitting) if fitting else 1), 1, False
    return 1, s, sampling == "box" and s > 1


def box_filter(image: NDArray[np.uint8], s: int) -> NDArray[np.uint8]:
    """s × s box mean of an HW(C) uint8 image, same size. For even s, output pixel i is the
    mean centred at i − ½ (cv2's anchor); callers sample it half a pixel further on."""
    return np.asarray(cv2.blur(image, (s, s)), np.uint8)


def warp_group(src: NDArray[np.uint8], m_inverse: NDArray[np.float64], size_px: int) -> NDArray[np.uint8]:
    """Bilinear inverse-mapped warp of an HW or HWC uint8 image (≤ 4 channels) → size_px²; 0 outside."""
    out = cv2.warpAffine(
        src,
        m_inverse,
        (size_px, size_px),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0.0, 0.0, 0.0, 0.0),
    )
    return np.asarray(out, dtype=np.uint8)


def reduce_supersampled(image: NDArray[np.uint8], s: int) -> NDArray[np.uint8]:
    """Mean of each s × s block of an HW(C) uint8 image whose sides are multiples of s."""
    if s == 1:
        return image
    h, w = image.shape[:2]
    # cv2's INTER_AREA at an integer factor is the exact box mean; its 2× path is ~6×
    # faster than the general one, so powers of two reduce in 2× steps (rounding ≤ ½ per step)
    while s % 2 == 0:
        image = np.asarray(cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA), np.uint8)
        h, w, s = h // 2, w // 2, s // 2
    if s > 1:
        image = np.asarray(cv2.resize(image, (w // s, h // s), interpolation=cv2.INTER_AREA), np.uint8)
    return image


def write_group(
    out: NDArray[np.uint8], group_hwc: NDArray[np.uint8], classes: Sequence[int], channels_last: bool
) -> None:
    """Put a warped group (HW or HWC, one lane per class in ``classes``) into a crop
    uint8[C, S, S] (or [S, S, C] if ``channels_last``)."""
    if channels_last:
        lanes = group_hwc.reshape(group_hwc.shape[0], group_hwc.shape[1], len(classes))
        for lane, k in enumerate(classes):
            out[..., k] = lanes[..., lane]
    elif len(classes) == 1:
        out[classes[0]] = group_hwc
    else:  # cv2.split writes into the channel planes in place: ~6× faster than a transpose
        cv2.split(group_hwc, [out[k] for k in classes])
