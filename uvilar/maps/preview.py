"""Colour previews of tile stores: classes composited north-up, with a legend and scale."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from uvilar.errors import UvilarError
from uvilar.figures import new_figure, save_figure
from uvilar.io import write_image
from uvilar.maps.colours import blend_classes, class_colours, layer_order
from uvilar.maps.outputs import check_out_parent, check_outside_inputs
from uvilar.maps.store import SHARD_PX, TileStore

if TYPE_CHECKING:
    from matplotlib.figure import Figure

BACKGROUND = (246, 244, 240)
# the largest picture side: the picture, its composite and matplotlib's canvas take about
# 40 bytes per pixel (8192² ≈ 2.7 GB); a detail of a big map is a --center/--size window
MAX_RENDER_PX = 8192


def check_colors(store: TileStore) -> None:
    """Every class colour of a store is drawable (a store from an older build may hold any)."""
    try:
        class_colours(store.metadata.classes, f"store {store.path}")
    except UvilarError as e:
        raise UvilarError(f"{e} and rebuild the store with `uvilar maps build --force`") from None


def composite(coverage_hwc: NDArray[np.uint8], store: TileStore) -> NDArray[np.uint8]:
    """Coverage uint8[H, W, C] → RGB uint8[H, W, 3]: areas under lines under points, in the
    store's legend colours over :data:`BACKGROUND` (:func:`uvilar.maps.colours.blend_classes`)."""
    classes = store.metadata.classes
    img = blend_classes(coverage_hwc, class_colours(classes), BACKGROUND, order=layer_order(classes), channel_axis=-1)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Window:
    """A north-up window of a store, in store pixels: rows [row0, row0+height), cols likewise."""

    row0: int
    col0: int
    height: int
    width: int


def window_around(store: TileStore, x_m: float, y_m: float, size_m: float) -> Window:
    if not (math.isfinite(x_m) and math.isfinite(y_m)):
        raise UvilarError(
            f"the window centre ({x_m}, {y_m}) is not a finite point; give --center X,Y in "
            "metres or --center-lonlat LON,LAT inside the map"
        )
    if not (math.isfinite(size_m) and size_m > 0):
        raise UvilarError(f"--size must be a finite number of metres > 0, got {size_m}")
    u, v = store.grid.world_to_pixel(x_m, y_m)
    half = round(size_m / store.resolution_m / 2)
    if half <= 0:
        raise UvilarError(f"--size {size_m} m is smaller than a pixel ({store.resolution_m} m); give a larger --size")
    return Window(round(float(v)) - half, round(float(u)) - half, 2 * half, 2 * half)


def read_downsampled(store: TileStore, window: Window | None, max_px: int) -> tuple[NDArray[np.uint8], float]:
    """Coverage of a window (or the whole store) area-averaged to ≤ max_px per side.

    Returns (uint8[H, W, C], metres per output pixel). Reads the coarsest pyramid level
    that is not coarser than the output (its area averages are the map's), shard by
    shard, so the whole map never sits in memory at full resolution.
    """
    g = store.grid
    win = window or Window(0, 0, g.height_px, g.width_px)
    scale = max(1.0, max(win.height, win.width) / max_px)
    out_h, out_w = max(1, round(win.height / scale)), max(1, round(win.width / scale))
    f = max(lv for lv in store.level_factors if lv <= scale)
    # the window in level pixels and its output scale there
    lr0, lc0 = win.row0 / f, win.col0 / f
    lscale = scale / f
    out = np.zeros((out_h, out_w, store.num_classes), np.uint8)
    step = SHARD_PX
    # only the part of the window on the map is read (the rest stays empty)
    lg = store.levels[f].grid
    r_start, r_end = max(math.floor(lr0), 0), min(math.ceil((win.row0 + win.height) / f), lg.height_px)
    c_start, c_end = max(math.floor(lc0), 0), min(math.ceil((win.col0 + win.width) / f), lg.width_px)
    for r in range(r_start, r_end, step):
        for c in range(c_start, c_end, step):
            h, w = min(step, r_end - r), min(step, c_end - c)
            o_r0, o_r1 = max(0, round((r - lr0) / lscale)), min(out_h, round((r + h - lr0) / lscale))
            o_c0, o_c1 = max(0, round((c - lc0) / lscale)), min(out_w, round((c + w - lc0) / lscale))
            if o_r1 <= o_r0 or o_c1 <= o_c0:
                continue
            tile = store.read_window(r, c, h, w, factor=f)
            if not tile.any():
                continue
            out[o_r0:o_r1, o_c0:o_c1] = _area_resize(tile, o_c1 - o_c0, o_r1 - o_r0)
    return out, store.resolution_m * scale


def _area_resize(tile: NDArray[np.uint8], width: int, height: int) -> NDArray[np.uint8]:
    channels = tile.shape[2]
    parts = [
        cv2.resize(np.ascontiguousarray(tile[..., i : i + 4]), (width, height), interpolation=cv2.INTER_AREA).reshape(
            height, width, -1
        )
        for i in range(0, channels, 4)
    ]
    return np.concatenate(parts, axis=2)


def render_png(
    store: TileStore,
    out: str | Path,
    *,
    center_m: tuple[float, float] | None = None,
    size_m: float | None = None,
    max_px: int = 2000,
    legend: bool = True,
) -> Path:
    """Render the store (or a ``size_m`` window around ``center_m``) to a PNG with a legend."""
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise UvilarError(f"--out {out} must end in .png")
    if not 16 <= max_px <= MAX_RENDER_PX:
        raise UvilarError(
            f"--max-px {max_px} is outside 16 … {MAX_RENDER_PX} pixels a side (a bigger picture "
            f"needs more than ~{MAX_RENDER_PX**2 * 40 / 1e9:.1f} GB of memory); give --max-px ≤ "
            f"{MAX_RENDER_PX}, and a --center/--size window for detail"
        )
    if out.is_dir():
        raise UvilarError(f"--out {out} is a folder; give a .png file path")
    check_out_parent(out)
    if store.local:
        check_outside_inputs(out, [store.path])
    check_colors(store)
    window = None
    if center_m is not None:
        window = window_around(store, center_m[0], center_m[1], size_m or 200.0)
    elif size_m is not None:
        raise UvilarError("--size needs --center (or --center-lonlat); leave both out to render the whole store")
    coverage, m_per_px = read_downsampled(store, window, max_px)
    rgb = composite(coverage, store)
    if not legend:
        write_image(out, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        return out
    return save_figure(preview_figure(store, rgb, window, m_per_px), out)


def preview_figure(store: TileStore, rgb: NDArray[np.uint8], window: Window | None, m_per_px: float) -> Figure:
    """The picture ``rgb`` (uint8[H, W, 3], north up) of ``window`` (None: the whole store) on
    metric axes, with a title, a legend of every class and the source's attribution.

    Constrained layout gives the legend (outside the axes, on the right) and the axis labels
    the room they need, so no class name is cut however long; the map keeps about one figure
    pixel per picture pixel.
    """
    from matplotlib.patches import Patch

    g = store.grid
    win = window or Window(0, 0, g.height_px, g.width_px)
    x0, y1 = g.pixel_to_world(win.col0, win.row0)
    x1, y0 = g.pixel_to_world(win.col0 + win.width, win.row0 + win.height)
    h, w = rgb.shape[:2]
    map_w_in = 10.0
    dpi = max(100, int(w / map_w_in))
    longest = max((len(c.name) for c in store.metadata.classes), default=0)
    legend_w_in = 0.6 + 0.075 * longest  # 8 pt text: about 0.075 in per character, plus the swatch
    fig = new_figure(figsize=(map_w_in + legend_w_in + 1.0, map_w_in * h / w + 1.2), dpi=dpi, layout="constrained")
    ax = fig.add_subplot()
    ax.imshow(rgb, extent=(float(x0), float(x1), float(y0), float(y1)), interpolation="nearest")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    src = store.metadata.source
    ax.set_title(
        f"{Path(str(src.get('path', store.path))).name} — {store.resolution_m} m/px store, "
        f"shown at {m_per_px:.2f} m/px",
        fontsize=9,
    )
    # an edge on every swatch: white or pale classes stay visible against the white figure
    handles = [Patch(facecolor=c.color, edgecolor="0.45", linewidth=0.5, label=c.name) for c in store.metadata.classes]
    fig.legend(handles=handles, loc="outside right upper", fontsize=8, frameon=False)
    if src.get("attribution"):
        # inside the map's lower-right corner, as web maps place it: always on the picture
        ax.annotate(
            str(src["attribution"]),
            xy=(1.0, 0.0),
            xycoords="axes fraction",
            xytext=(-3, 3),
            textcoords="offset points",
            ha="right",
            va="bottom",
            fontsize=7,
            color="#333333",
            bbox={"boxstyle": "square,pad=0.2", "facecolor": "white", "alpha": 0.7, "linewidth": 0},
        )
    # constrained layout places a fixed-aspect (equal-scale) axes exactly only from its second pass
    fig.draw_without_rendering()
    return fig
