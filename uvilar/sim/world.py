"""The world a simulated drive sees: the map, changed, and given height.

Per drive, :func:`build_world` reads the store's coverage around the drive, then treats
every connected element of every class (a building, a crossing, a tree) as a map element
that the world may disagree with — missing (demolished, repainted), displaced by up to
``max_displacement_m``, or extra (a copy placed where the map has nothing) — as real OSM
is out of date. The drivable road itself is kept: the car drives on it.

From the changed coverage it makes what the renderer needs, on a north-up grid:

* ``ground_rgb`` uint8[H, W, 3]: the ground textured per class (asphalt, lane markings,
  zebra crossings, pavements, grass, water) with per-drive colour jitter and grain;
* an occluder layer — ``z_bottom_m``/``z_top_m`` float32[H, W] and ``occluder_rgb``: buildings
  extruded to a height per building, walls and fences, trees (a trunk under a crown)
  and poles (street furniture); a ray hits a cell when its height lies in [bottom, top].
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from uvilar.config import parse_config
from uvilar.errors import UvilarError
from uvilar.maps.grid import Grid
from uvilar.maps.store import TileStore

# ground appearance per class: (RGB, opacity); classes not named here leave the ground as is
GROUND_LOOK: dict[str, tuple[tuple[int, int, int], float]] = {
    "road": ((72, 72, 76), 1.0),
    "drivable_area": ((72, 72, 76), 1.0),
    "road_segment": ((72, 72, 76), 1.0),
    "lane": ((74, 74, 78), 1.0),
    "carpark_area": ((95, 95, 100), 1.0),
    "parking": ((95, 95, 100), 1.0),
    "footway": ((158, 150, 140), 1.0),
    "walkway": ((158, 150, 140), 1.0),
    "cycleway": ((150, 85, 75), 1.0),
    "water": ((40, 75, 115), 1.0),
    "vegetation": ((70, 118, 52), 1.0),
    "road_centreline": ((235, 235, 225), 0.9),
    "lane_divider": ((235, 235, 225), 0.9),
    "road_divider": ((230, 200, 60), 0.9),
    "stop_line": ((240, 240, 235), 1.0),
    "crossing": ((240, 240, 235), 1.0),
    "ped_crossing": ((240, 240, 235), 1.0),
    "building": ((120, 110, 100), 1.0),
    "building_outline": ((110, 100, 95), 0.6),
}
STRIPED = ("crossing", "ped_crossing")  # zebra stripes
DASHED = ("road_centreline", "lane_divider")
KEEP = ("road", "drivable_area", "road_segment", "lane")  # never perturbed: the car drives on them
MARKINGS = ("road_centreline", "lane_divider", "road_divider", "stop_line", "crossing", "ped_crossing")  # on the road
NOT_ON_ROAD = ("building", "tree", "street_furniture", "vegetation", "water", "barrier")


@dataclass(frozen=True)
class WorldConfig:
    """Map-vs-world disagreement and scene heights (metres; fractions of map elements)."""

    resolution_m: float = 0.5
    missing_fraction: float = 0.1
    displaced_fraction: float = 0.3
    max_displacement_m: float = 1.5
    extra_fraction: float = 0.05
    building_height_m: tuple[float, float] = (6.0, 30.0)
    wall_height_m: tuple[float, float] = (0.8, 2.5)
    tree_crown_m: tuple[float, float] = (2.2, 7.0)  # bottom, top of a crown
    pole_height_m: tuple[float, float] = (2.5, 6.0)
    margin_m: float = 80.0  # world around the drive: the camera's reach

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> WorldConfig:
        return parse_config(cls, d, "world", "option")


@dataclass(frozen=True, eq=False)
class World:
    """A north-up raster world. ``grid``: its geometry; ``coverage`` uint8[H, W, C] the
    world's (perturbed) classes; ``ground_rgb``/``occluder_rgb`` uint8[H, W, 3];
    ``z_bottom_m``/``z_top_m`` float32[H, W] (bottom > top: no occluder in the cell)."""

    grid: Grid
    class_names: list[str]
    coverage: NDArray[np.uint8]
    ground_rgb: NDArray[np.uint8]
    z_bottom_m: NDArray[np.float32]
    z_top_m: NDArray[np.float32]
    occluder_rgb: NDArray[np.uint8]
    changes: dict[str, int]

    @property
    def max_height_m(self) -> float:
        occupied = self.z_top_m >= self.z_bottom_m
        return float(self.z_top_m[occupied].max()) if occupied.any() else 0.0


def read_coverage(store: TileStore, grid: Grid) -> NDArray[np.uint8]:
    """The store's coverage resampled onto ``grid`` (area average) → uint8[H, W, C]."""
    g = store.grid
    factor = grid.resolution_m / g.resolution_m
    col0 = round((grid.origin_x_m - g.origin_x_m) / g.resolution_m)
    row0 = round((g.origin_y_m - grid.origin_y_m) / g.resolution_m)
    h, w = round(grid.height_px * factor), round(grid.width_px * factor)
    hwc = store.read_window(row0, col0, h, w)
    if factor == 1:
        return hwc
    out = np.empty((grid.height_px, grid.width_px, hwc.shape[2]), np.uint8)
    for c0 in range(0, hwc.shape[2], 4):  # cv2 resizes at most 4 channels at a time
        part = cv2.resize(
            np.ascontiguousarray(hwc[..., c0 : c0 + 4]), (grid.width_px, grid.height_px), interpolation=cv2.INTER_AREA
        )
        out[..., c0 : c0 + 4] = part.reshape(grid.height_px, grid.width_px, -1)
    return out


def _perturb_class(
    ch: NDArray[np.uint8],
    rng: np.random.Generator,
    cfg: WorldConfig,
    forbidden: NDArray[np.bool_] | None,
    counts: dict[str, int],
) -> NDArray[np.uint8]:
    """Drop, displace and add the connected elements of one class channel (uint8[H, W])."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats((ch > 0).astype(np.uint8), connectivity=8)
    if n <= 1:
        return ch
    out = ch.copy()
    max_px = cfg.max_displacement_m / cfg.resolution_m
    h, w = ch.shape
    for k in range(1, n):
        x, y, bw, bh, _ = stats[k]
        r = rng.random()
        if r < cfg.missing_fraction + cfg.displaced_fraction:
            mask = labels[y : y + bh, x : x + bw] == k
            piece = np.where(mask, ch[y : y + bh, x : x + bw], 0)
            out[y : y + bh, x : x + bw][mask] = 0
            if r < cfg.missing_fraction:
                counts["missing"] += 1
                continue
            dx, dy = (int(v) for v in np.round(rng.uniform(-max_px, max_px, 2)))
            x2, y2 = x + dx, y + dy
            if 0 <= x2 and 0 <= y2 and x2 + bw <= w and y2 + bh <= h:
                dst = out[y2 : y2 + bh, x2 : x2 + bw]
                np.maximum(dst, piece, out=dst)
                counts["displaced"] += 1
    extras = rng.binomial(n - 1, cfg.extra_fraction) if cfg.extra_fraction > 0 else 0
    for _ in range(extras):
        k = int(rng.integers(1, n))
        x, y, bw, bh, _ = stats[k]
        if bw >= w or bh >= h:
            continue
        x2, y2 = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
        if forbidden is not None and forbidden[y2 : y2 + bh, x2 : x2 + bw].any():
            continue
        mask = labels[y : y + bh, x : x + bw] == k
        dst = out[y2 : y2 + bh, x2 : x2 + bw]
        np.maximum(dst, np.where(mask, ch[y : y + bh, x : x + bw], 0).astype(np.uint8), out=dst)
        counts["extra"] += 1
    return out


def perturb(
    coverage: NDArray[np.uint8], class_names: list[str], rng: np.random.Generator, cfg: WorldConfig
) -> tuple[NDArray[np.uint8], dict[str, int]]:
    """Per-element map/world disagreement over all classes except the drivable road."""
    counts = {"missing": 0, "displaced": 0, "extra": 0}
    road = np.zeros(coverage.shape[:2], bool)
    for name in KEEP:
        if name in class_names:
            road |= coverage[..., class_names.index(name)] > 0
    out = coverage.copy()
    for c, name in enumerate(class_names):
        if name in KEEP or not coverage[..., c].any():
            continue
        out[..., c] = _perturb_class(coverage[..., c], rng, cfg, road if name in NOT_ON_ROAD else None, counts)
    return out, counts


def _grain(shape: tuple[int, int], rng: np.random.Generator) -> NDArray[np.float32]:
    """Multi-scale value noise in [-1, 1] (float32[H, W]): texture that is fixed to the world."""
    h, w = shape
    total = np.zeros(shape, np.float32)
    for cell, amp in ((16, 0.5), (4, 0.3), (1, 0.2)):
        small = rng.uniform(-1, 1, (h // cell + 2, w // cell + 2)).astype(np.float32)
        total += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR if cell > 1 else cv2.INTER_NEAREST)
    return total


def _ground(cov: NDArray[np.uint8], class_names: list[str], grid: Grid, rng: np.random.Generator) -> NDArray[np.uint8]:
    h, w = cov.shape[:2]
    base = np.array([128, 122, 112], np.float32) * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    ii, jj = np.mgrid[0:h, 0:w].astype(np.float32)
    xw, yw = grid.origin_x_m + (jj + 0.5) * grid.resolution_m, grid.origin_y_m - (ii + 0.5) * grid.resolution_m
    colours = {}  # drawn in class order, so the random stream does not depend on the paint order
    for c, name in enumerate(class_names):
        look = GROUND_LOOK.get(name)
        if look is not None and cov[..., c].any():
            colours[c] = np.array(look[0], np.float32) * rng.uniform(0.9, 1.1, 3).astype(np.float32)
    # paint order: the other areas, then the drivable road over them, then the markings on the road.
    # OSM land-use areas (meadow, farmland, park) and bridges over water often cover the roads that
    # cross them; painted in class order they turned the road the car drives on into grass (12 % of
    # the Bayreuth and 16 % of the Liechtenstein frames), while the map the model reads shows a road
    for c in sorted(colours, key=lambda c: (class_names[c] in KEEP) + 2 * (class_names[c] in MARKINGS)):
        name, look = class_names[c], GROUND_LOOK[class_names[c]]
        colour = colours[c]
        alpha = cov[..., c].astype(np.float32) / 255.0 * look[1]
        if name in STRIPED:  # zebra: half the paint, 0.5 m stripes
            alpha *= (np.sin((xw + yw) * np.pi / 0.5) > 0).astype(np.float32)
        elif name in DASHED:
            alpha *= (np.sin((xw - yw) * np.pi / 3.0) > -0.3).astype(np.float32)
        img += alpha[..., None] * (colour - img)
    img *= 1.0 + 0.12 * _grain((h, w), rng)[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def _occluders(
    cov: NDArray[np.uint8], class_names: list[str], rng: np.random.Generator, cfg: WorldConfig
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.uint8]]:
    h, w = cov.shape[:2]
    bottom = np.full((h, w), np.inf, np.float32)
    top = np.full((h, w), -np.inf, np.float32)
    rgb = np.zeros((h, w, 3), np.uint8)

    def put(
        mask: NDArray[np.bool_],
        z0: NDArray[np.float32] | float,
        z1: NDArray[np.float32] | float,
        colour: NDArray[np.uint8],
    ) -> None:
        z0a = np.broadcast_to(np.asarray(z0, np.float32), (h, w))
        z1a = np.broadcast_to(np.asarray(z1, np.float32), (h, w))
        bottom[mask] = np.minimum(bottom[mask], z0a[mask])
        top[mask] = np.maximum(top[mask], z1a[mask])
        rgb[mask] = colour[mask] if colour.ndim == 3 else colour

    def channel(name: str) -> NDArray[np.uint8] | None:
        return cov[..., class_names.index(name)] if name in class_names else None

    road = np.zeros((h, w), bool)
    for name in KEEP:
        if name in class_names:
            road |= cov[..., class_names.index(name)] > 127
    b = channel("building")
    if b is not None and b.any():
        # nothing stands on the roadway: where a road passes under a building (tunnels, arcades,
        # a footprint displaced onto the kerb) the road stays open, or the car would drive into a wall
        n, labels = cv2.connectedComponents(((b > 127) & ~road).astype(np.uint8), connectivity=4)
        heights = np.asarray(rng.uniform(*cfg.building_height_m, n), dtype=np.float32)
        facade = rng.uniform(110, 230, (n, 3)).astype(np.uint8)
        put(labels > 0, 0.0, heights[labels], facade[labels])
    for name, z in (("barrier", cfg.wall_height_m), ("road_divider", (0.3, 0.9))):
        m = channel(name)
        if m is not None and m.any():
            put(m > 100, 0.0, float(rng.uniform(*z)), np.array(rng.uniform(60, 150, 3), np.uint8))
    t = channel("tree")
    if t is not None and t.any():
        crown = t > 60
        green = np.array([40, 95, 35], np.uint8)
        put(crown, cfg.tree_crown_m[0], cfg.tree_crown_m[1], green)
        # the stem: the core of the crown's disc (eroded by about a metre)
        trunk = cv2.erode((t > 200).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        put(trunk, 0.0, cfg.tree_crown_m[0], np.array([80, 60, 40], np.uint8))
    f = channel("street_furniture")
    if f is not None and f.any():
        put(f > 200, 0.0, float(rng.uniform(*cfg.pole_height_m)), np.array([55, 58, 62], np.uint8))
    return bottom, top, rgb


def build_world(store: TileStore, poses: NDArray[np.float64], rng: np.random.Generator, cfg: WorldConfig) -> World:
    """The world around a drive's poses (float64[M, 3]): read, perturbed, textured, extruded."""
    x0, y0 = poses[:, :2].min(axis=0) - cfg.margin_m
    x1, y1 = poses[:, :2].max(axis=0) + cfg.margin_m
    grid = Grid.covering(x0, y0, x1, y1, cfg.resolution_m)
    if grid.width_px * grid.height_px > 6000 * 6000:
        raise UvilarError(f"a drive spans {x1 - x0:.0f} × {y1 - y0:.0f} m; use fewer frames per drive")
    names = store.class_names
    cov, counts = perturb(read_coverage(store, grid), names, rng, cfg)
    ground = _ground(cov, names, grid, rng)
    bottom, top, occ = _occluders(cov, names, rng, cfg)
    return World(grid, names, cov, ground, bottom, top, occ, counts)
