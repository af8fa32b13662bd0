"""Seeded generator of a small nuScenes map expansion (schema version 1.3) for tests.

There is no real expansion file small enough to ship (they are 30–130 MB), so this writes
one in the real schema, under a real map name, that the real ``NuScenesMap`` loads:

* a Manhattan grid of streets (2 or 4 lanes, seeded), ``block_m`` apart, spanning ``size_m``;
* ``drivable_area``: one polygon per network whose holes are the city blocks, plus a
  second record holding the car parks' drivable polygons;
* ``road_segment`` per street stretch and per intersection (``is_intersection``),
  ``road_block`` per direction with edge lines;
* ``lane`` polygons with ``left/right_lane_divider_segments`` and straight ``arcline_path_3``
  paths; ``lane_connector`` turns and straights inside intersections (``LSL``/``RSR`` arcs)
  with ``connectivity`` both ways;
* ``lane_divider`` lines (a node every ~10 m) between same-direction lanes, ``road_divider``
  lines: a 2-node line on 2-lane streets (it crosses windows without a vertex inside them)
  and a closed median ring on 4-lane streets (a window clips it into several pieces);
* ``ped_crossing``, ``stop_line`` (``PED_CROSSING`` or ``TRAFFIC_LIGHT`` with a
  ``traffic_light``), ``walkway`` rings (polygons with holes) and ``carpark_area``.

Usage::

    python tests/data/nuscenes_map/generate.py DATAROOT [--size-m 1100] [--seed 0]

writes ``DATAROOT/maps/expansion/<map_name>.json``. Tests call :func:`generate`.
"""

from __future__ import annotations

import argparse
import json
import math
import random
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from nuscenes.map_expansion.arcline_path_utils import discretize, pose_at_length
from shapely.geometry import LineString

# [width, height] of each map in metres, as the devkit documents them
MAP_DIMS_M = {
    "singapore-onenorth": (1585.6, 2025.0),
    "singapore-hollandvillage": (2808.3, 2922.9),
    "singapore-queenstown": (3228.6, 3687.1),
    "boston-seaport": (2979.5, 2118.1),
}
LANE_WIDTH_M = 3.5
CROSSING_DEPTH_M = 4.0
STOP_LINE_DEPTH_M = 2.0  # nuScenes stop-line polygons are stop zones, not painted bars
WALKWAY_WIDTH_M = 3.0
EAST, NORTH, WEST, SOUTH = 0.0, math.pi / 2, math.pi, -math.pi / 2


class _Writer:
    """Accumulates records in the expansion's layers with seeded 32-hex tokens."""

    def __init__(self, seed: int, map_name: str) -> None:
        self.rng = random.Random(seed)
        w, h = MAP_DIMS_M[map_name]
        self.obj: dict[str, Any] = {
            "version": "1.3",
            "canvas_edge": [w, h],
            "polygon": [],
            "line": [],
            "node": [],
            "drivable_area": [],
            "road_segment": [],
            "road_block": [],
            "lane": [],
            "ped_crossing": [],
            "walkway": [],
            "stop_line": [],
            "carpark_area": [],
            "road_divider": [],
            "lane_divider": [],
            "traffic_light": [],
            "lane_connector": [],
            "arcline_path_3": {},
            "connectivity": {},
        }

    def token(self) -> str:
        return f"{self.rng.getrandbits(128):032x}"

    def node(self, x: float, y: float) -> str:
        t = self.token()
        self.obj["node"].append({"token": t, "x": round(x, 4), "y": round(y, 4)})
        return t

    def polygon(self, exterior: list[tuple[float, float]], holes: Sequence[Sequence[tuple[float, float]]] = ()) -> str:
        t = self.token()
        self.obj["polygon"].append(
            {
                "token": t,
                "exterior_node_tokens": [self.node(x, y) for x, y in exterior],
                "holes": [{"node_tokens": [self.node(x, y) for x, y in h]} for h in holes],
            }
        )
        return t

    def line(self, points: list[tuple[float, float]], closed: bool = False) -> str:
        t = self.token()
        nodes = [self.node(x, y) for x, y in points]
        if closed:
            nodes.append(nodes[0])
        self.obj["line"].append({"token": t, "node_tokens": nodes})
        return t

    def add(self, layer: str, **fields: Any) -> str:
        t = self.token()
        self.obj[layer].append({"token": t, **fields})
        return t


def _rect(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
    """Counter-clockwise rectangle (no repeated closing vertex, as in the real files)."""
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def _straight_path(x: float, y: float, yaw: float, length: float) -> dict[str, Any]:
    path: dict[str, Any] = {
        "start_pose": [x, y, yaw],
        "shape": "LSR",
        "radius": 999.999,
        "segment_length": [0.0, length, 0.0],
    }
    path["end_pose"] = list(pose_at_length(path, length))
    return path


def _turn_path(
    x: float, y: float, yaw: float, along: float, across: float, offset: float, out_off: float, left: bool
) -> dict[str, Any]:
    """A quarter turn inside an intersection box as one Dubins arcline path.

    In the entry frame (u ahead, v left, origin at the box centre) the path starts at
    (-along, -offset) and leaves on the perpendicular road's lane ``out_off`` to the right
    of its centre line: the arc radius is the smaller of the two distances to cover and
    the rest is a straight before (``[0, s, arc]``) or after (``[arc, s, 0]``) the arc.
    """
    if left:
        du, dv = along + out_off, across + offset
    else:
        du, dv = along - out_off, across - offset
    radius = max(min(du, dv), 0.5)
    arc = radius * math.pi / 2
    lengths = [0.0, du - radius, arc] if du > dv else [arc, max(dv - radius, 0.0), 0.0]
    path: dict[str, Any] = {
        "start_pose": [x, y, yaw],
        "shape": "LSL" if left else "RSR",
        "radius": radius,
        "segment_length": lengths,
    }
    path["end_pose"] = list(pose_at_length(path, sum(lengths)))
    return path


def _lane_polygon_of_path(path: dict[str, Any], half_width: float) -> list[tuple[float, float]]:
    pts = [(p[0], p[1]) for p in discretize(path, 1.0)]
    ring = LineString(pts).buffer(half_width, cap_style="flat").exterior
    return [(float(x), float(y)) for x, y in list(ring.coords)[:-1]]


def generate(
    dataroot: str | Path,
    map_name: str = "singapore-onenorth",
    size_m: float = 300.0,
    block_m: float = 100.0,
    seed: int = 0,
    origin_m: tuple[float, float] = (150.0, 150.0),
    rotation_deg: float = 0.0,
) -> Path:
    """Write ``dataroot/maps/expansion/<map_name>.json`` and return its path.

    ``size_m``: side of the square street grid (metres; use ≥ 1000 for a ≥ 1 km² map).
    ``block_m``: street spacing. ``origin_m``: map-frame position of the south-west street.
    ``rotation_deg``: the whole layout turned counter-clockwise about its centre (real
    streets are not aligned with the pixel grid). Raises ValueError unless every node lies
    inside the map's canvas.
    """
    if map_name not in MAP_DIMS_M:
        raise ValueError(f"map_name must be one of {sorted(MAP_DIMS_M)}, got {map_name!r}")
    n = max(1, round(size_m / block_m))
    ox, oy = origin_m
    if ox + n * block_m + 20 > MAP_DIMS_M[map_name][0] or oy + n * block_m + 20 > MAP_DIMS_M[map_name][1]:
        raise ValueError(f"a {n * block_m:.0f} m grid at {origin_m} does not fit {map_name} {MAP_DIMS_M[map_name]}")
    w = _Writer(seed, map_name)
    rng = w.rng
    xs = [ox + i * block_m for i in range(n + 1)]  # north-south streets
    ys = [oy + j * block_m for j in range(n + 1)]  # east-west streets
    lanes_v = [rng.choice((1, 2)) for _ in xs]  # lanes per direction
    lanes_h = [rng.choice((1, 2)) for _ in ys]
    hw_v = [k * LANE_WIDTH_M for k in lanes_v]  # half widths
    hw_h = [k * LANE_WIDTH_M for k in lanes_h]

    network = _rect(xs[0] - hw_v[0], ys[0] - hw_h[0], xs[-1] + hw_v[-1], ys[-1] + hw_h[-1])
    blocks = [
        (xs[i] + hw_v[i], ys[j] + hw_h[j], xs[i + 1] - hw_v[i + 1], ys[j + 1] - hw_h[j + 1])
        for i in range(n)
        for j in range(n)
    ]
    drivable = w.add("drivable_area", polygon_tokens=[w.polygon(network, [_rect(*b) for b in blocks])])

    inter_seg = {}
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            inter_seg[i, j] = w.add(
                "road_segment",
                is_intersection=True,
                drivable_area_token=drivable,
                polygon_token=w.polygon(_rect(x - hw_v[i], y - hw_h[j], x + hw_v[i], y + hw_h[j])),
            )

    # lanes entering / leaving each intersection: (i, j, heading) → list of (lane token, lateral offset)
    entering: dict[tuple[int, int, int], list[tuple[str, float]]] = {}
    leaving: dict[tuple[int, int, int], list[tuple[str, float]]] = {}
    incoming_blocks: dict[tuple[int, int, int], str] = {}

    def street(a: tuple[int, int], b: tuple[int, int], horizontal: bool) -> None:
        """One stretch between intersections a and b (a west/south of b)."""
        k = lanes_h[a[1]] if horizontal else lanes_v[a[0]]
        hw = k * LANE_WIDTH_M
        if horizontal:
            y = ys[a[1]]
            s0, s1 = xs[a[0]] + hw_v[a[0]], xs[b[0]] - hw_v[b[0]]

            def pt(s: float, t: float) -> tuple[float, float]:
                return (s, y + t)  # s along +x, t to the left of +x (north)
        else:
            x = xs[a[0]]
            s0, s1 = ys[a[1]] + hw_h[a[1]], ys[b[1]] - hw_h[b[1]]

            def pt(s: float, t: float) -> tuple[float, float]:
                return (x - t, s)  # s along +y, t to the left of +y (west)

        forward = EAST if horizontal else NORTH
        backward = WEST if horizontal else SOUTH
        corners = [pt(s0, -hw), pt(s1, -hw), pt(s1, hw), pt(s0, hw)]
        segment = w.add(
            "road_segment", is_intersection=False, drivable_area_token=drivable, polygon_token=w.polygon(corners)
        )
        length = s1 - s0
        for direction, (tlo, thi) in (("fwd", (-hw, 0.0)), ("bwd", (0.0, hw))):
            block = w.add(
                "road_block",
                road_segment_token=segment,
                polygon_token=w.polygon([pt(s0, tlo), pt(s1, tlo), pt(s1, thi), pt(s0, thi)]),
                from_edge_line_token=w.line([pt(s0, tlo), pt(s0, thi)]),
                to_edge_line_token=w.line([pt(s1, tlo), pt(s1, thi)]),
            )
            if direction == "fwd":
                incoming_blocks[(*b, _dir(forward))] = block
            else:
                incoming_blocks[(*a, _dir(backward))] = block
        # dividers: a node every ~10 m between same-direction lanes
        n_seg = max(1, round(length / 10.0))
        divider_nodes: dict[float, list[dict[str, str]]] = {}
        for side in (-1.0, 1.0):
            for m in range(1, k):
                t = side * m * LANE_WIDTH_M
                pts = [pt(s0 + length * q / n_seg, t) for q in range(n_seg + 1)]
                lt = w.line(pts)
                nodes = w.obj["line"][-1]["node_tokens"]
                segs = [{"node_token": nt, "segment_type": "DOUBLE_DASHED_WHITE"} for nt in nodes]
                w.add("lane_divider", line_token=lt, lane_divider_segments=segs)
                divider_nodes[t] = segs
        if k == 1:
            rd = w.line([pt(s0, 0.0), pt(s1, 0.0)])  # two nodes only: crosses windows vertex-free
        else:
            rd = w.line([pt(s0 + 1, -0.3), pt(s1 - 1, -0.3), pt(s1 - 1, 0.3), pt(s0 + 1, 0.3)], closed=True)
        w.add("road_divider", line_token=rd, road_segment_token=segment)
        for m in range(k):
            for sign, heading, start, end in ((-1.0, forward, a, b), (1.0, backward, b, a)):
                t_lo, t_hi = sign * m * LANE_WIDTH_M, sign * (m + 1) * LANE_WIDTH_M
                t_c = (t_lo + t_hi) / 2
                if sign < 0:
                    p0 = pt(s0, t_c)
                else:
                    p0 = pt(s1, t_c)
                path = _straight_path(p0[0], p0[1], heading, length)
                ring = [pt(s0, t_lo), pt(s1, t_lo), pt(s1, t_hi), pt(s0, t_hi)]
                inner = divider_nodes.get(t_lo, []) if m > 0 else []
                outer = divider_nodes.get(t_hi, [])
                # left of travel is the road centre side (inner) for both directions
                lane = w.add(
                    "lane",
                    polygon_token=w.polygon(ring),
                    lane_type="CAR",
                    from_edge_line_token=w.line([pt(s0, t_lo), pt(s0, t_hi)]),
                    to_edge_line_token=w.line([pt(s1, t_lo), pt(s1, t_hi)]),
                    left_lane_divider_segments=inner,
                    right_lane_divider_segments=outer,
                )
                w.obj["arcline_path_3"][lane] = [path]
                w.obj["connectivity"][lane] = {"incoming": [], "outgoing": []}
                leaving.setdefault((*start, _dir(heading)), []).append((lane, abs(t_c)))
                entering.setdefault((*end, _dir(heading)), []).append((lane, abs(t_c)))

    for j in range(n + 1):
        for i in range(n):
            street((i, j), (i + 1, j), horizontal=True)
    for i in range(n + 1):
        for j in range(n):
            street((i, j), (i, j + 1), horizontal=False)

    _intersections(w, xs, ys, hw_v, hw_h, entering, leaving, incoming_blocks, inter_seg)
    _blocks(w, blocks, incoming_blocks)

    if rotation_deg:
        centre = (ox + n * block_m / 2, oy + n * block_m / 2)
        _rotate(w.obj, centre, math.radians(rotation_deg))
    width, height = MAP_DIMS_M[map_name]
    if not all(0 <= nd["x"] <= width and 0 <= nd["y"] <= height for nd in w.obj["node"]):
        raise ValueError(
            f"a {n * block_m:.0f} m grid at {origin_m} turned {rotation_deg}° leaves {map_name}'s "
            f"canvas {MAP_DIMS_M[map_name]}; move origin_m or make size_m smaller"
        )
    path = Path(dataroot) / "maps" / "expansion" / f"{map_name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(w.obj))
    return path


def _intersections(
    w: _Writer,
    xs: list[float],
    ys: list[float],
    hw_v: list[float],
    hw_h: list[float],
    entering: dict[tuple[int, int, int], list[tuple[str, float]]],
    leaving: dict[tuple[int, int, int], list[tuple[str, float]]],
    incoming_blocks: dict[tuple[int, int, int], str],
    inter_seg: dict[tuple[int, int], str],
) -> None:
    """Lane connectors (straight, left, right), crossings, stop lines and lights per intersection."""
    rng = w.rng
    for (i, j, code), lanes in sorted(entering.items()):
        heading = code * math.pi / 2
        x, y = xs[i], ys[j]
        cos_h, sin_h = round(math.cos(heading)), round(math.sin(heading))
        # half extents of the intersection box along / across the heading
        along, across = (hw_v[i], hw_h[j]) if cos_h else (hw_h[j], hw_v[i])
        for lane, offset in lanes:
            # entry point: the box edge, `offset` to the right of the box centre line
            ex = x - cos_h * along + sin_h * offset
            ey = y - sin_h * along - cos_h * offset
            targets = []
            straight_out = leaving.get((i, j, code), [])
            for out, out_off in straight_out:
                if abs(out_off - offset) < 1e-6:
                    targets.append((out, _straight_path(ex, ey, heading, 2 * along)))
            for turn_left in (True, False):
                for out, out_off in leaving.get((i, j, (code + (1 if turn_left else 3)) % 4), [])[:1]:
                    targets.append((out, _turn_path(ex, ey, heading, along, across, offset, out_off, turn_left)))
            for out, path in targets:
                connector = w.token()
                w.obj["lane_connector"].append(
                    {
                        "token": connector,
                        "polygon_token": w.polygon(_lane_polygon_of_path(path, LANE_WIDTH_M / 2)),
                    }
                )
                w.obj["arcline_path_3"][connector] = [path]
                w.obj["connectivity"][connector] = {"incoming": [lane], "outgoing": [out]}
                w.obj["connectivity"][lane]["outgoing"].append(connector)
                w.obj["connectivity"][out]["incoming"].append(connector)
        if rng.random() < 0.75:
            # across the incoming road just before the box; the stop line before it spans
            # the incoming half (right of travel)
            c0 = along
            crossing = w.add(
                "ped_crossing",
                road_segment_token=inter_seg[i, j],
                polygon_token=w.polygon(_box(x, y, heading, c0, c0 + CROSSING_DEPTH_M, -across, across)),
            )
            kind = rng.choice(("PED_CROSSING", "TRAFFIC_LIGHT"))
            lights: list[str] = []
            if kind == "TRAFFIC_LIGHT":
                lx, ly = _local(x, y, heading, -(c0 + CROSSING_DEPTH_M), -(across + 1.0))
                lights.append(
                    w.add(
                        "traffic_light",
                        line_token=w.line([(lx, ly), (lx + 0.3 * math.cos(heading), ly + 0.3 * math.sin(heading))]),
                        traffic_light_type="VERTICAL",
                        from_road_block_token=incoming_blocks[i, j, code],
                        items=[
                            {
                                "color": c,
                                "shape": "CIRCLE",
                                "to_road_block_tokens": [],
                                "rel_pos": {"tx": 0.0, "ty": 0.0, "tz": 0.3 * z, "rx": 0.0, "ry": 0.0, "rz": 0.0},
                            }
                            for z, c in enumerate(("RED", "YELLOW", "GREEN"))
                        ],
                        pose={"tx": lx, "ty": ly, "tz": 2.8, "rx": 0.0, "ry": 0.0, "rz": heading},
                    )
                )
            s0 = c0 + CROSSING_DEPTH_M + 0.5
            w.add(
                "stop_line",
                stop_line_type=kind,
                road_block_token=incoming_blocks[i, j, code],
                ped_crossing_tokens=[crossing] if kind == "PED_CROSSING" else [],
                traffic_light_tokens=lights,
                polygon_token=w.polygon(_box(x, y, heading, s0, s0 + STOP_LINE_DEPTH_M, -across, 0.0)),
            )


def _rotate(obj: dict[str, Any], centre: tuple[float, float], angle: float) -> None:
    """Turn every coordinate and heading of the map about ``centre`` (in place)."""
    c, s = math.cos(angle), math.sin(angle)

    def turn(x: float, y: float) -> tuple[float, float]:
        dx, dy = x - centre[0], y - centre[1]
        return round(centre[0] + c * dx - s * dy, 4), round(centre[1] + s * dx + c * dy, 4)

    for node in obj["node"]:
        node["x"], node["y"] = turn(node["x"], node["y"])
    for paths in obj["arcline_path_3"].values():
        for path in paths:
            for key in ("start_pose", "end_pose"):
                x, y, yaw = path[key]
                path[key] = [*turn(x, y), math.atan2(math.sin(yaw + angle), math.cos(yaw + angle))]
    for light in obj["traffic_light"]:
        pose = light["pose"]
        pose["tx"], pose["ty"] = turn(pose["tx"], pose["ty"])
        pose["rz"] += angle


def _dir(heading: float) -> int:
    """Heading → 0 (east), 1 (north), 2 (west), 3 (south): exact dictionary keys."""
    return round(heading / (math.pi / 2)) % 4


def _local(x: float, y: float, heading: float, s: float, t: float) -> tuple[float, float]:
    """Point `s` ahead of and `t` left of (x, y) facing `heading`."""
    c, sn = math.cos(heading), math.sin(heading)
    return x + c * s - sn * t, y + sn * s + c * t


def _box(
    x: float, y: float, heading: float, s_lo: float, s_hi: float, t_lo: float, t_hi: float
) -> list[tuple[float, float]]:
    """Rectangle behind (x, y) for a heading: s measured backwards from the box centre."""
    return [_local(x, y, heading, -s, t) for s, t in ((s_lo, t_lo), (s_hi, t_lo), (s_hi, t_hi), (s_lo, t_hi))]


def _blocks(
    w: _Writer, blocks: list[tuple[float, float, float, float]], incoming_blocks: dict[tuple[int, int, int], str]
) -> None:
    """Walkway rings round every block; car parks (with their drivable polygons) in some."""
    rng = w.rng
    any_block = next(iter(incoming_blocks.values()))
    park_polygons: list[str] = []
    for x0, y0, x1, y1 in blocks:
        d = WALKWAY_WIDTH_M
        w.add("walkway", polygon_token=w.polygon(_rect(x0, y0, x1, y1), [_rect(x0 + d, y0 + d, x1 - d, y1 - d)]))
        if rng.random() < 0.5:
            px0, py0 = x0 + d + 2.0, y0 + d + 2.0
            park = _rect(px0, py0, px0 + rng.uniform(20, 35), py0 + rng.uniform(15, 30))
            w.add(
                "carpark_area",
                polygon_token=w.polygon(park),
                orientation=rng.choice((0.0, math.pi / 2)),
                road_block_token=any_block,
            )
            park_polygons.append(w.polygon(park))
    if park_polygons:
        w.add("drivable_area", polygon_tokens=park_polygons)


def write_expansion(
    dataroot: str | Path, map_name: str, drivable: Sequence[Any] = (), version: str = "1.3", seed: int = 0
) -> Path:
    """Write an expansion whose only records are drivable-area polygons (shapely, with holes).

    Every layer of the schema is present (the devkit needs them all); the others are empty.
    """
    w = _Writer(seed, map_name)
    w.obj["version"] = version
    tokens = [
        w.polygon([tuple(c) for c in p.exterior.coords[:-1]], [[tuple(c) for c in r.coords[:-1]] for r in p.interiors])
        for p in drivable
    ]
    if tokens:
        w.add("drivable_area", polygon_tokens=tokens)
    path = Path(dataroot) / "maps" / "expansion" / f"{map_name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(w.obj))
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataroot", type=Path)
    p.add_argument("--map-name", default="singapore-onenorth", choices=sorted(MAP_DIMS_M))
    p.add_argument("--size-m", type=float, default=300.0)
    p.add_argument("--block-m", type=float, default=100.0)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    print(generate(a.dataroot, a.map_name, a.size_m, a.block_m, a.seed))


if __name__ == "__main__":
    main()
