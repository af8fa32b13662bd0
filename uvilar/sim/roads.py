"""Roads of the simulator: a junction graph from map centrelines, routes, and the drive.

Pipeline: centreline LineStrings (the tile store's own source, e.g. OSM ``highway`` ways)
→ :func:`road_graph` (noded at every crossing, so junctions are the real ones) →
:func:`plan_route` (a random walk that turns at junctions and avoids U-turns) →
:func:`drive_along` (lane-keeping offset to the right of the centreline, a speed profile
limited by curvature and acceleration, poses sampled at the frame rate).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import LineString, MultiLineString
from shapely.geometry.base import BaseGeometry

from uvilar.config import parse_config
from uvilar.errors import UvilarError
from uvilar.geometry import wrap_angle

if TYPE_CHECKING:
    from uvilar.maps.store import TileStore

CENTRELINE_CLASSES = ("road_centreline", "lane_centreline")
LANE_MODES = ("lanes", "keep")

# (centre points float64[N, 2], unit left normals float64[N, 2]) → half-widths float64[N] (NaN: unknown)
HalfWidthProbe = Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]


@dataclass(frozen=True)
class DriveConfig:
    """How the virtual car drives. Speeds m/s, accelerations m/s², offsets m, rate Hz."""

    fps: float = 2.0  # frames per second written
    cruise_speed_mps: tuple[float, float] = (7.0, 13.0)  # per-drive cruise speed range
    lateral_accel_mps2: float = 2.0  # slows down in curves: v ≤ sqrt(a / κ)
    accel_mps2: float = 1.5  # acceleration and braking limit
    smooth_m: float = 6.0  # corners at junctions are rounded over this length (lanes: + 4 × offset room)
    lane_mode: str = "lanes"  # "lanes" (whole right half, lane changes, swerves) or "keep" (old)
    # lane_mode "lanes" (offsets right of the centreline, right-hand traffic):
    lane_width_m: float = 3.25  # the right half holds round(half-width / lane width) lanes
    lane_change_per_100m: float = 0.5  # rate of attempted changes to an adjacent lane
    lane_change_m: tuple[float, float] = (40.0, 80.0)  # length of a lane change (per drive; an S-curve
    # as steep as a cosine over 0.8 × that length)
    wander_std_m: float = 0.4  # smooth random wander inside the lane (std)
    wander_length_m: float = 20.0  # its correlation length
    swerve_per_100m: float = 0.3  # swerves towards the centre (round a parked car)
    swerve_m: tuple[float, float] = (0.5, 1.5)  # their depth
    swerve_length_m: tuple[float, float] = (25.0, 40.0)  # and length
    centre_margin_m: float = 0.3  # the car's centre stays ≥ this right of the centreline
    kerb_margin_m: float = 1.0  # and ≥ this inside the road's edge
    road_half_width_m: float = 3.0  # half-width where the map gives none
    max_half_width_m: float = 15.0  # widths measured on the map are capped here
    # lane_mode "keep":
    lane_offset_m: tuple[float, float] = (1.2, 2.0)  # right of the centreline (right-hand traffic)
    lane_wander_m: float = 0.3  # slow sinusoidal lateral wander inside the lane

    def __post_init__(self) -> None:
        if self.lane_mode not in LANE_MODES:
            raise UvilarError(f"unknown lane_mode {self.lane_mode!r}; valid: {', '.join(LANE_MODES)}")
        if self.lane_width_m <= 0 or self.centre_margin_m < 0 or self.kerb_margin_m < 0:
            raise UvilarError("lane_width_m must be > 0 and the margins ≥ 0")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise UvilarError(f"--fps must be a finite number > 0, got {self.fps}; pass e.g. --fps 2")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> DriveConfig:
        return parse_config(cls, d, "drive", "option")


@dataclass(frozen=True)
class RoadGraph:
    """Nodes (junctions and dead ends) and edges (polylines between them), metres.

    ``edges[k]``: float64[P, 2] from node ``ends[k, 0]`` to ``ends[k, 1]``;
    ``incident[n]``: (edge, forward) pairs leaving node ``n``.
    """

    nodes: NDArray[np.float64]
    edges: list[NDArray[np.float64]]
    ends: NDArray[np.int64]
    incident: dict[int, list[tuple[int, bool]]]

    @property
    def lengths_m(self) -> NDArray[np.float64]:
        return np.array([float(np.linalg.norm(np.diff(e, axis=0), axis=1).sum()) for e in self.edges])


def _lines(geom: BaseGeometry) -> list[LineString]:
    if isinstance(geom, LineString):
        return [geom]
    if isinstance(geom, MultiLineString):
        return list(geom.geoms)
    return [g for part in getattr(geom, "geoms", []) for g in _lines(part)]


def road_graph(lines: Iterable[BaseGeometry], bounds_m: tuple[float, float, float, float] | None = None) -> RoadGraph:
    """Centrelines → a graph noded at every crossing (``shapely.unary_union``), clipped to ``bounds_m``."""
    geoms = [g for line in lines for g in _lines(line) if g.length > 0]
    if bounds_m is not None:
        box = shapely.box(*bounds_m)
        geoms = [g for part in geoms for g in _lines(part.intersection(box))]
    if not geoms:
        raise UvilarError("the map has no road centrelines to drive on inside its bounds")
    noded = _lines(shapely.unary_union(geoms))
    key_of: dict[tuple[int, int], int] = {}
    nodes: list[tuple[float, float]] = []

    def node(p: tuple[float, ...]) -> int:
        k = (round(p[0] * 10), round(p[1] * 10))  # 0.1 m: shared vertices are bit-identical anyway
        if k not in key_of:
            key_of[k] = len(nodes)
            nodes.append((p[0], p[1]))
        return key_of[k]

    edges: list[NDArray[np.float64]] = []
    ends: list[tuple[int, int]] = []
    incident: dict[int, list[tuple[int, bool]]] = defaultdict(list)
    for g in noded:
        xy = np.asarray(g.coords, dtype=np.float64)[:, :2]
        a, b = node(tuple(xy[0])), node(tuple(xy[-1]))
        k = len(edges)
        edges.append(xy)
        ends.append((a, b))
        incident[a].append((k, True))
        incident[b].append((k, False))
    return RoadGraph(np.asarray(nodes), edges, np.asarray(ends, dtype=np.int64), dict(incident))


def centrelines_from_store(store_path: str | Path, source_path: str | Path | None = None) -> list[BaseGeometry]:
    """Road centrelines of a tile store, streamed from the OSM extract it was built from.

    ``source_path`` overrides the recorded source file (the store's ``source.path``).
    """
    from uvilar.maps.osm import OsmSource
    from uvilar.maps.store import read_metadata

    meta = read_metadata(store_path)
    path = Path(source_path) if source_path is not None else Path(str(meta.source.get("path", "")))
    if source_path is None and meta.source.get("kind") != "osm":
        raise UvilarError(
            f"store {store_path} was built from a {meta.source.get('kind')!r} source; the simulator "
            "reads road centrelines from OSM: pass --osm PATH of an extract over the same area"
        )
    if not path.is_file():
        raise UvilarError(f"the store's OSM source {path} is missing; pass --osm PATH to the extract it was built from")
    bbox = meta.source.get("bbox_lonlat")
    src = OsmSource(path, crs=meta.crs, bbox_lonlat=tuple(bbox) if bbox else None)
    names = [c.name for c in src.classes]
    wanted = {names.index(n) for n in CENTRELINE_CLASSES if n in names}
    if not wanted:
        raise UvilarError(f"the OSM taxonomy has no centreline class ({', '.join(CENTRELINE_CLASSES)})")
    return [f.geometry for f in src.features() if f.class_index in wanted]


def _heading(xy: NDArray[np.float64]) -> float:
    d = xy[-1] - xy[-2] if len(xy) > 1 else np.zeros(2)
    return float(np.arctan2(d[1], d[0]))


def plan_route(
    graph: RoadGraph,
    rng: np.random.Generator,
    length_m: float,
    inside: tuple[float, float, float, float],
    start_weights: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """A route of at least ``length_m`` (float64[P, 2]) whose every vertex is ``inside`` the box.

    Starts on a random edge (chosen by length × ``start_weights``, e.g. how built-up the
    map is around each edge) and at each junction takes a random
    other edge, preferring straight-on (weight ∝ 1 + cos turn); U-turns only at dead ends.
    """
    lengths = graph.lengths_m
    x0, y0, x1, y1 = inside

    def ok(e: NDArray[np.float64]) -> bool:
        return bool(np.all((e[:, 0] > x0) & (e[:, 0] < x1) & (e[:, 1] > y0) & (e[:, 1] < y1)))

    usable = np.array([ok(e) for e in graph.edges])
    if not usable.any():
        raise UvilarError("no road lies far enough inside the map for a drive; use a larger map")
    p = lengths * usable * (1.0 if start_weights is None else start_weights)
    for _ in range(50):
        k = int(rng.choice(len(p), p=p / p.sum()))
        fwd = bool(rng.random() < 0.5)
        pts = [graph.edges[k] if fwd else graph.edges[k][::-1]]
        total, last_edge = lengths[k], k
        at = int(graph.ends[k, 1] if fwd else graph.ends[k, 0])
        while total < length_m:
            options = [(e, f) for e, f in graph.incident.get(at, []) if e != last_edge and usable[e]]
            if not options:
                options = [(last_edge, graph.ends[last_edge, 0] == at)]  # dead end: turn round
            h = _heading(pts[-1])
            w = np.array(
                [
                    1.05 + np.cos(wrap_angle(_heading((graph.edges[e] if f else graph.edges[e][::-1])[:2]) - h))
                    for e, f in options
                ]
            )
            e, f = options[int(rng.choice(len(options), p=w / w.sum()))]
            seg = graph.edges[e] if f else graph.edges[e][::-1]
            pts.append(seg[1:])
            total += lengths[e]
            last_edge = e
            at = int(graph.ends[e, 1] if f else graph.ends[e, 0])
        route = np.concatenate(pts)
        if len(route) >= 2:
            return route
    raise UvilarError("could not plan a route on this road graph")


def resample(polyline: NDArray[np.float64], step_m: float) -> NDArray[np.float64]:
    """A polyline resampled at equal arc-length steps → float64[Q, 2]."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    polyline, s = polyline[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-6])])
    q = np.arange(0.0, s[-1], step_m)
    return np.stack([np.interp(q, s, polyline[:, 0]), np.interp(q, s, polyline[:, 1])], axis=1)


def _smooth(xy: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    if n <= 1 or len(xy) <= 2 * n:
        return xy
    kernel = np.ones(n) / n
    pad = np.concatenate([np.repeat(xy[:1], n, 0), xy, np.repeat(xy[-1:], n, 0)])
    out = np.stack([np.convolve(pad[:, d], kernel, mode="same") for d in range(2)], axis=1)
    return out[n:-n]


@dataclass(frozen=True)
class Drive:
    """Poses float64[M, 3] (x_m, y_m, yaw_rad), timestamps float64[M] s, speeds float64[M] m/s,
    and the lane-offset path float64[Q, 2] (for plots)."""

    poses: NDArray[np.float64]
    timestamps_s: NDArray[np.float64]
    speeds_mps: NDArray[np.float64]
    path: NDArray[np.float64]


def _running_mean(
    v: NDArray[np.float64], half: NDArray[np.float64] | float, extend: bool = False
) -> NDArray[np.float64]:
    """Moving average of ``v`` (float64[Q] or [Q, D]) over ±``half`` samples (a float, or one
    per sample), continuous in ``half``. Padding: the end values, or with ``extend`` a straight
    continuation of the end segments (so a straight polyline stays exactly itself)."""
    one_d = v.ndim == 1
    x = v[:, None] if one_d else v
    q = len(x)
    h = np.maximum(np.broadcast_to(np.asarray(half, np.float64), (q,)), 0.5)
    p = int(np.ceil(h.max())) + 1
    k = np.arange(1, p + 1, dtype=np.float64)[:, None]
    if extend and q >= 2:
        head, tail = x[0] - x[1], x[-1] - x[-2]
        before, after = x[0] + k[::-1] * head, x[-1] + k * tail
    else:
        before, after = np.repeat(x[:1], p, 0), np.repeat(x[-1:], p, 0)
    pad = np.concatenate([before, x, after]) - x[0]  # relative: the sums stay small
    # integral of the piecewise-constant padded signal at the sample borders −0.5, 0.5, …
    cum = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(pad, axis=0)])
    knots = np.arange(len(cum)) - 0.5
    i = np.arange(q) + p
    out = (
        np.stack(
            [np.interp(i + h, knots, cum[:, d]) - np.interp(i - h, knots, cum[:, d]) for d in range(x.shape[1])], axis=1
        )
        / (2 * h)[:, None]
    )
    out += x[0]
    result: NDArray[np.float64] = out[:, 0] if one_d else out
    return result


def _hann_smooth(v: NDArray[np.float64], length: float) -> NDArray[np.float64]:
    """``v`` float64[Q] convolved with a Hann window ``length`` samples long (end values padded):
    a step becomes a smooth S-curve over ``length`` (zero slope and curvature at its ends)."""
    n = round(length)
    if n < 3:
        return v
    w = np.hanning(n + 2)[1:-1]
    w /= w.sum()
    pad = np.concatenate([np.full(n, v[0]), v, np.full(n, v[-1])])
    return np.convolve(pad, w, mode="same")[n:-n]


def _windows(v: NDArray[np.float64], half: int) -> NDArray[np.float64]:
    """float64[Q, 2·half + 1]: the window of ±``half`` samples around each sample (end values padded)."""
    pad = np.concatenate([np.full(half, v[0]), v, np.full(half, v[-1])])
    return np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1)


def road_half_width_probe(
    store: TileStore, class_name: str = "road", max_m: float = 15.0, step_m: float = 0.25, threshold: int = 128
) -> HalfWidthProbe | None:
    """A :data:`HalfWidthProbe` that measures the carriageway on the store's ``class_name`` raster.

    At each centre point it walks along the normal to both sides in ``step_m`` steps until
    the coverage drops below ``threshold`` (of 255) and returns the smaller side (up to
    ``max_m``; NaN where the point itself is off the road). One window read per call.
    None when the store has no such class.
    """
    if class_name not in store.class_names:
        return None
    k = store.class_index(class_name)
    g = store.grid
    d = np.arange(0.0, max_m + step_m / 2, step_m)

    def probe(points: NDArray[np.float64], left: NDArray[np.float64]) -> NDArray[np.float64]:
        lo, hi = points.min(axis=0) - max_m - 1.0, points.max(axis=0) + max_m + 1.0
        u0, v0 = g.world_to_pixel(lo[0], hi[1])
        u1, v1 = g.world_to_pixel(hi[0], lo[1])
        col0, row0 = int(np.floor(u0)), int(np.floor(v0))
        win = store.read_window(row0, col0, int(np.ceil(v1)) - row0 + 1, int(np.ceil(u1)) - col0 + 1)[..., k]
        sides = []
        for sign in (1.0, -1.0):
            pts = points[:, None, :] + sign * left[:, None, :] * d[None, :, None]
            u, v = g.world_to_pixel(pts[..., 0], pts[..., 1])
            r = np.clip(np.floor(v).astype(np.int64) - row0, 0, win.shape[0] - 1)
            c = np.clip(np.floor(u).astype(np.int64) - col0, 0, win.shape[1] - 1)
            off = win[r, c] < threshold
            first = np.where(off.any(axis=1), off.argmax(axis=1), len(d) - 1)
            width = np.maximum(d[first] - step_m / 2, 0.0)
            width[off[:, 0]] = np.nan
            sides.append(width)
        result: NDArray[np.float64] = np.minimum(sides[0], sides[1])
        return result

    return probe


def _half_widths(
    centre: NDArray[np.float64],
    left: NDArray[np.float64],
    ds: float,
    cfg: DriveConfig,
    half_width_m: float | HalfWidthProbe | None,
) -> NDArray[np.float64]:
    """The carriageway half-width float64[Q] along ``centre``: probed, a running median over
    ±15 m (junctions and side roads are outvoted), smoothed over 20 m."""
    if half_width_m is None:
        return np.full(len(centre), cfg.road_half_width_m)
    if not callable(half_width_m):
        return np.full(len(centre), float(half_width_m))
    raw = np.asarray(half_width_m(centre, left), np.float64)
    ok = np.isfinite(raw)
    if not ok.any():
        return np.full(len(centre), cfg.road_half_width_m)
    i = np.arange(len(raw))
    raw = np.clip(np.interp(i, i[ok], raw[ok]), 0.0, cfg.max_half_width_m)
    return _hann_smooth(np.median(_windows(raw, int(15.0 / ds)), axis=1), 20.0 / ds)


def _events(rng: np.random.Generator, per_100m: float, length_m: float) -> list[float]:
    """Positions (m) of a Poisson process of ``per_100m`` events per 100 m over ``length_m``."""
    out: list[float] = []
    if per_100m <= 0:
        return out
    at = float(rng.exponential(100.0 / per_100m))
    while at < length_m:
        out.append(at)
        at += float(rng.exponential(100.0 / per_100m))
    return out


def _lane_offsets(
    hw: NDArray[np.float64], hi: NDArray[np.float64], ds: float, rng: np.random.Generator, cfg: DriveConfig
) -> NDArray[np.float64]:
    """Offsets right of the centre float64[Q]: lane (with changes) + wander − swerves, clamped."""
    q = len(hw)
    lanes = np.maximum(1, np.floor(hw / cfg.lane_width_m + 0.5)).astype(np.int64)
    change_n = rng.uniform(*cfg.lane_change_m) / ds
    lane = int(rng.integers(lanes[0]))
    changes = {int(at / ds) for at in _events(rng, cfg.lane_change_per_100m, q * ds)}
    target = np.empty(q)
    for i in range(q):
        if i in changes:
            fits = int(lanes[i : i + int(change_n) + 1].min())
            options = [k for k in (lane - 1, lane + 1) if 0 <= k < fits]
            if options:
                lane = options[int(rng.integers(len(options)))]
        lane = min(lane, int(lanes[i]) - 1)  # a lane that ends: merge
        target[i] = (lane + 0.5) * hw[i] / lanes[i]
    offset = _hann_smooth(target, change_n)
    if cfg.wander_std_m > 0:
        sigma = max(cfg.wander_length_m / ds, 1.0)
        taps = np.exp(-0.5 * (np.arange(-int(3 * sigma), int(3 * sigma) + 1) / sigma) ** 2)
        taps /= np.sqrt((taps**2).sum())  # unit variance out of unit white noise
        noise = rng.standard_normal(q + len(taps) - 1)
        offset = offset + cfg.wander_std_m * np.convolve(noise, taps, mode="valid")
    s = np.arange(q) * ds
    for at in _events(rng, cfg.swerve_per_100m, q * ds):
        depth, length = rng.uniform(*cfg.swerve_m), rng.uniform(*cfg.swerve_length_m)
        x = s - at
        inside = (x >= 0) & (x <= length)
        offset[inside] -= depth * 0.5 * (1.0 - np.cos(2 * np.pi * x[inside] / length))
    offset = np.clip(offset, cfg.centre_margin_m, hi)
    return np.clip(_running_mean(offset, 4.0 / ds), cfg.centre_margin_m, hi)  # no kinks where it touched a bound


def _lanes_path(
    route: NDArray[np.float64],
    rng: np.random.Generator,
    cfg: DriveConfig,
    ds: float,
    half_width_m: float | HalfWidthProbe | None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """lane_mode "lanes": (centre float64[Q, 2], offset right of it float64[Q])."""
    base = resample(route, ds)
    centre = _running_mean(base, cfg.smooth_m / ds / 2, extend=True)
    tangent = np.gradient(centre, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    hw = _half_widths(centre, left, ds, cfg, half_width_m)
    hi = np.maximum(cfg.centre_margin_m, hw - cfg.kerb_margin_m)
    # wider roads turn on wider corners: round them over smooth_m + 4 × the room for an offset
    # (a box-smoothed right angle turns on a radius of about 0.35 × the window)
    room = _hann_smooth(_windows(hi, int(20.0 / ds)).max(axis=1), 40.0 / ds)
    centre = _running_mean(base, (cfg.smooth_m / 2 + 2 * room) / ds, extend=True)
    tangent = np.gradient(centre, axis=0)
    norm = np.maximum(np.linalg.norm(tangent, axis=1), 1e-9)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    curvature = np.gradient(heading) / np.maximum(norm, 1e-3)  # signed: > 0 turning left
    # on the inside of a right turn an offset beyond the radius would fold the path over
    # (sharper than a right angle); the car moves over ahead of such a turn
    inside = np.minimum(0.7 / np.maximum(-curvature, 1e-6), hi.max())
    cap = _hann_smooth(_windows(inside, int(20.0 / ds)).min(axis=1), 30.0 / ds)
    hi = np.maximum(cfg.centre_margin_m, np.minimum(hi, cap))
    return centre, _lane_offsets(hw, hi, ds, rng, cfg)


def _keep_path(
    route: NDArray[np.float64], rng: np.random.Generator, cfg: DriveConfig, ds: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """lane_mode "keep": (centre, offset) of the previous simulator (same draws, same drives)."""
    centre = _smooth(resample(route, ds), max(1, int(cfg.smooth_m / ds)))
    s = np.arange(len(centre)) * ds
    base = rng.uniform(*cfg.lane_offset_m)
    phase, wavelength = rng.uniform(0, 2 * np.pi), rng.uniform(60.0, 150.0)
    return centre, base + cfg.lane_wander_m * np.sin(2 * np.pi * s / wavelength + phase)


def drive_along(
    route: NDArray[np.float64],
    rng: np.random.Generator,
    cfg: DriveConfig,
    num_frames: int,
    half_width_m: float | HalfWidthProbe | None = None,
) -> Drive:
    """Drive ``num_frames`` frames along ``route``; raises when the route is too short.

    ``half_width_m``: the carriageway's half-width (lane_mode "lanes"): a constant, a
    :data:`HalfWidthProbe` (e.g. :func:`road_half_width_probe` of the store), or None for
    ``cfg.road_half_width_m``.
    """
    ds = 0.5
    if cfg.lane_mode == "keep":
        centre, offset = _keep_path(route, rng, cfg, ds)
    else:
        centre, offset = _lanes_path(route, rng, cfg, ds, half_width_m)
    tangent = np.gradient(centre, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    path = centre - left * offset[:, None]
    heading = np.unwrap(np.arctan2(np.gradient(path[:, 1]), np.gradient(path[:, 0])))
    if cfg.lane_mode == "keep":
        s = np.arange(len(centre)) * ds
        curvature = np.abs(np.gradient(heading)) / ds
    else:  # arc length of the driven path itself (offsets lengthen or shorten it in curves)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        curvature = np.abs(np.gradient(heading)) / np.maximum(np.gradient(s), 0.05)
    cruise = rng.uniform(*cfg.cruise_speed_mps)
    v = np.minimum(cruise, np.sqrt(cfg.lateral_accel_mps2 / np.maximum(curvature, 1e-6)))
    v[0] = min(v[0], cruise * 0.5)
    step = np.diff(s)
    for k in range(1, len(v)):  # forward pass: acceleration limit
        v[k] = min(v[k], np.sqrt(v[k - 1] ** 2 + 2 * cfg.accel_mps2 * step[k - 1]))
    for k in range(len(v) - 2, -1, -1):  # backward pass: braking limit
        v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 2 * cfg.accel_mps2 * step[k]))
    v = np.maximum(v, 1.0)
    t = np.concatenate([[0.0], np.cumsum(step / (0.5 * (v[1:] + v[:-1])))])
    times = np.arange(num_frames) / cfg.fps
    if times[-1] > t[-1]:
        raise UvilarError(f"route of {s[-1]:.0f} m is too short for {num_frames} frames at {cfg.fps} Hz")
    sf = np.interp(times, t, s)
    x, y = np.interp(sf, s, path[:, 0]), np.interp(sf, s, path[:, 1])
    yaw = wrap_angle(np.interp(sf, s, heading))
    return Drive(np.stack([x, y, yaw], axis=1), times, np.interp(sf, s, v), path[: int(np.searchsorted(s, sf[-1])) + 1])
