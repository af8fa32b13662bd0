"""Area-correct rotated sampling of coverage: which pyramid level, how many samples, cv2 warps.

A crop pixel at ``resolution_m`` is the area average of the store's raster over the
rotated pixel. It is computed as the mean of ``s × s`` bilinear samples (``s``: the
supersampling factor) taken from one pyramid level on a grid ``s`` times finer than the
crop, then box-reduced — not by bilinear point samples at the crop's pitch, which alias
thin classes (a 0.5 m centreline seen at 1 m/px appears or vanishes with the sub-pixel
phase). :func:`sampling_plan` picks (level, s); the rest are the array kernels a crop
runs per group of four classes (cv2's fast 4-channel path).

Measured on a 13-class OSM store (``tests/maps/test_pyramid.py``, ``benchmarks/bench_maps.py``):
sampling the full-resolution level ``s = resolution / store resolution`` times per side
matches the reference (supersampled crop at the store's resolution, box-reduced) to
< 0.2 % for every class; sampling a coarser level is up to ~8× cheaper but blurs by the
level's pixel: 10–17 % relative difference for 0.5 m lines and 1 m points at 1 m/px from
the 2× level (``supersample=2``), 15–45 % from the 4× level (``supersample=1``).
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
    """One decoded chunk square of a level, all classes: per group of four classes
    ``uint8[512, 512, lanes]`` (``uint8[512, 512]`` for a one-class group), or None where
    the group is all zero there."""

    groups: tuple[NDArray[np.uint8] | None, ...]

    @property
    def nbytes(self) -> int:
        return 256 + sum(g.nbytes for g in self.groups if g is not None)


def decode_tile(planes: dict[int, NDArray[np.uint8]], num_classes: int) -> LevelTile:
    """Pack non-empty class planes {class: uint8[P, P]} into groups (class k → group k // 4,
    lane k % 4; the last group has the leftover lanes only)."""
    groups: list[NDArray[np.uint8] | None] = []
    for k0 in range(0, num_classes, 4):
        k1 = min(k0 + 4, num_classes)
        if not any(k in planes for k in range(k0, k1)):
            groups.append(None)
            continue
        shape = next(iter(planes.values())).shape
        lanes = [planes.get(k, np.zeros(shape, np.uint8)) for k in range(k0, k1)]
        groups.append(np.ascontiguousarray(lanes[0]) if len(lanes) == 1
                      else np.asarray(cv2.merge(lanes), np.uint8))
    return LevelTile(tuple(groups))


def sampling_plan(store_resolution_m: float, level_factors: Sequence[int], resolution_m: float,
                  supersample: int | None = None) -> tuple[int, int]:
    """(level factor, samples per crop pixel side) for a crop at ``resolution_m``.

    ``supersample=None``: the exact area average, ``s = ceil(resolution_m / store resolution)``
    samples per side from the full-resolution level. ``supersample=k``: ``k`` samples per
    side from the coarsest level whose pixel is not coarser than ``resolution_m / k``.
    """
    if not resolution_m > 0:
        raise UvilarError(f"crop resolution_m must be > 0 metres per pixel, got {resolution_m}")
    if supersample is None:
        return 1, max(1, math.ceil(resolution_m / store_resolution_m - 1e-6))
    if isinstance(supersample, bool) or not isinstance(supersample, int) or not 1 <= supersample <= 16:
        raise UvilarError(f"supersample must be None (exact area average) or an integer 1..16, "
                          f"got {supersample!r}")
    pitch_m = resolution_m / supersample
    fitting = [f for f in level_factors if store_resolution_m * f <= pitch_m * (1 + 1e-6)]
    return (max(fitting) if fitting else 1), supersample


def warp_group(src: NDArray[np.uint8], m_inverse: NDArray[np.float64], size_px: int) -> NDArray[np.uint8]:
    """Bilinear inverse-mapped warp of an HW or HWC uint8 image (≤ 4 channels) → size_px²; 0 outside."""
    out = cv2.warpAffine(src, m_inverse, (size_px, size_px), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=(0.0, 0.0, 0.0, 0.0))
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


def write_group(out: NDArray[np.uint8], group_hwc: NDArray[np.uint8], k0: int, channels_last: bool) -> None:
    """Put a warped group (HW or HWC, lanes = classes k0…) into a crop uint8[C, S, S] or [S, S, C]."""
    lanes = 1 if group_hwc.ndim == 2 else group_hwc.shape[2]
    if channels_last:
        out[..., k0 : k0 + lanes] = group_hwc.reshape(group_hwc.shape[0], group_hwc.shape[1], lanes)
    elif lanes == 1:
        out[k0] = group_hwc
    else:  # cv2.split writes into the channel planes in place: ~6× faster than a transpose
        cv2.split(group_hwc, [out[k] for k in range(k0, k0 + lanes)])
