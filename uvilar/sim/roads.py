"""Roads of the simulator: a junction graph from map centrelines, routes, and the drive.

Pipeline: centreline LineStrings (the tile store's own source, e.g. OSM ``highway`` ways)
→ :func:`road_graph` (noded at every crossing, so junctions are the real ones) →
:func:`plan_route` (a random walk that turns at junctions and avoids U-turns) →
:func:`drive_along` (lane-keeping offset to the right of the centreline, a speed profile
limited by curvature and acceleration, poses sampled at the frame rate).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import LineString, MultiLineString
from shapely.geometry.base import BaseGeometry

from uvilar.errors import UvilarError
from uvilar.geometry import wrap_angle

CENTRELINE_CLASSES = ("road_centreline", "lane_centreline")


@dataclass(frozen=True)
class DriveConfig:
    """How the virtual car drives. Speeds m/s, accelerations m/s², offsets m, rate Hz."""

    fps: float = 2.0                            # frames per second written
    cruise_speed_mps: tuple[float, float] = (7.0, 13.0)   # per-drive cruise speed range
    lateral_accel_mps2: float = 2.0             # slows down in curves: v ≤ sqrt(a / κ)
    accel_mps2: float = 1.5                     # acceleration and braking limit
    lane_offset_m: tuple[float, float] = (1.2, 2.0)       # right of the centreline (right-hand traffic)
    lane_wander_m: float = 0.3                  # slow lateral wander inside the lane
    smooth_m: float = 6.0                       # corners at junctions are rounded over this length

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DriveConfig:
        valid = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - valid)
        if unknown:
            raise UvilarError(f"unknown drive option(s) {unknown}; valid: {sorted(valid)}")
        return cls(**d)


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
        raise UvilarError(f"store {store_path} was built from a {meta.source.get('kind')!r} source; the simulator "
                          "reads road centrelines from OSM: pass --osm PATH of an extract over the same area")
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


def plan_route(graph: RoadGraph, rng: np.random.Generator, length_m: float,
               inside: tuple[float, float, float, float],
               start_weights: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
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
            w = np.array([1.05 + np.cos(wrap_angle(_heading((graph.edges[e] if f else graph.edges[e][::-1])[:2]) - h))
                          for e, f in options])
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


def drive_along(route: NDArray[np.float64], rng: np.random.Generator, cfg: DriveConfig, num_frames: int) -> Drive:
    """Drive ``num_frames`` frames along ``route``; raises when the route is too short."""
    ds = 0.5
    centre = _smooth(resample(route, ds), max(1, int(cfg.smooth_m / ds)))
    tangent = np.gradient(centre, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    s = np.arange(len(centre)) * ds
    base = rng.uniform(*cfg.lane_offset_m)
    phase, wavelength = rng.uniform(0, 2 * np.pi), rng.uniform(60.0, 150.0)
    offset = base + cfg.lane_wander_m * np.sin(2 * np.pi * s / wavelength + phase)
    path = centre - left * offset[:, None]
    heading = np.unwrap(np.arctan2(np.gradient(path[:, 1]), np.gradient(path[:, 0])))
    curvature = np.abs(np.gradient(heading)) / ds
    cruise = rng.uniform(*cfg.cruise_speed_mps)
    v = np.minimum(cruise, np.sqrt(cfg.lateral_accel_mps2 / np.maximum(curvature, 1e-6)))
    v[0] = min(v[0], cruise * 0.5)
    for k in range(1, len(v)):  # forward pass: acceleration limit
        v[k] = min(v[k], np.sqrt(v[k - 1] ** 2 + 2 * cfg.accel_mps2 * ds))
    for k in range(len(v) - 2, -1, -1):  # backward pass: braking limit
        v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 2 * cfg.accel_mps2 * ds))
    v = np.maximum(v, 1.0)
    t = np.concatenate([[0.0], np.cumsum(ds / (0.5 * (v[1:] + v[:-1])))])
    times = np.arange(num_frames) / cfg.fps
    if times[-1] > t[-1]:
        raise UvilarError(f"route of {s[-1]:.0f} m is too short for {num_frames} frames at {cfg.fps} Hz")
    sf = np.interp(times, t, s)
    x, y = np.interp(sf, s, path[:, 0]), np.interp(sf, s, path[:, 1])
    yaw = wrap_angle(np.interp(sf, s, heading))
    return Drive(np.stack([x, y, yaw], axis=1), times, np.interp(sf, s, v), path[: int(np.searchsorted(s, sf[-1])) + 1])
