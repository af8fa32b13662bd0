"""Seeded generator of a small Lanelet2 map in the real format (OSM XML as lanelet2_io writes it).

A street grid (``streets`` × ``streets`` two-lane streets ``spacing_m`` apart, turned by
``rotation_deg``) around the projector origin (default lanelet2's example origin 49.0, 8.4 near
Karlsruhe). Per street segment between two intersections: a curb (``curbstone``) on each side and a
centre marking (``line_thin dashed`` on east–west streets, ``line_thin solid`` on north–south ones,
``line_thick dashed`` on the middle one), two ``lanelet`` relations (``subtype=road``, one per
direction, right-hand traffic: the centre marking is each one's ``left`` bound; bounds written in
alternating directions, as real maps have them), a ``stop_line``
before the next intersection tied to a ``regulatory_element`` (``right_of_way``, role ``ref_line``)
and a ``crosswalk`` lanelet (``pedestrian_marking`` bounds) after the last one. Intersections hold
straight-through lanelets with ``virtual`` bounds. North–south segments bend sideways by a seeded
amplitude (zero at both ends). One block holds a ``multipolygon`` parking area (two open outer ways,
an inner hole). Coordinates: local metres in lanelet2's ``UtmProjector(Origin(lat, lon))`` frame (UTM
minus the origin's UTM coordinates) → WGS84 through pyproj's UTM, written with 9 decimals (~0.1 mm).

``negative_ids`` writes JOSM-style negative ids; :func:`truth` returns the generator's own
geometry in the local frame (what tests compare against).

:func:`generate_drive` writes a drive over the map as a custom table (CSV + JPEGs).

Usage: ``python tests/data/generate_lanelet2.py OUT_DIR`` (the committed ``tests/data/lanelet2/`` is
``generate(OUT/map.osm)`` and ``generate_drive(OUT/drive)`` with the defaults).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pyproj import Transformer

ORIGIN = (49.0, 8.4)
LANE_M = 3.5
STREET_HALF_M = LANE_M
JUNCTION_HALF_M = 8.0  # an intersection is 16 m × 16 m
STEP_M = 5.0  # node spacing along ways
CROSSWALK_M = 4.0
STOP_BACK_M = 2.0  # a stop line lies this far before the intersection


@dataclass
class Truth:
    """The map's geometry in the local frame: lanelet polygons by subtype, lines by class."""

    lanelets: dict[str, list[np.ndarray]] = field(default_factory=dict)  # subtype → rings
    parking: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (outer, inner)
    lines: dict[str, list[np.ndarray]] = field(default_factory=dict)  # type/subtype → polylines


class _Writer:
    def __init__(self, origin: tuple[float, float], rotation_deg: float, negative_ids: bool, seed: int) -> None:
        zone = int((origin[1] + 180) // 6) + 1
        self.to_lonlat = Transformer.from_crs(f"EPSG:{32600 + zone}", "EPSG:4326", always_xy=True)
        self.e0, self.n0 = Transformer.from_crs("EPSG:4326", f"EPSG:{32600 + zone}", always_xy=True).transform(
            origin[1], origin[0]
        )
        a = math.radians(rotation_deg)
        self.rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        self.sign = -1 if negative_ids else 1
        self.next_id = 1
        self.nodes: list[str] = []
        self.ways: list[str] = []
        self.relations: dict[int, tuple[list[tuple[str, int, str]], dict[str, str]]] = {}
        self.node_at: dict[tuple[float, float], int] = {}
        self.rng = np.random.default_rng(seed)
        self.truth = Truth()

    def _id(self) -> int:
        i = self.sign * self.next_id
        self.next_id += 1
        return i

    def node(self, p: np.ndarray) -> int:
        """The node at local point ``p`` (rotated): one node per position, shared by every way through it."""
        key = (round(float(p[0]), 3), round(float(p[1]), 3))
        if key in self.node_at:
            return self.node_at[key]
        lon, lat = self.to_lonlat.transform(p[0] + self.e0, p[1] + self.n0)
        nid = self._id()
        ele = self.rng.uniform(110.0, 112.0)
        self.nodes.append(
            f'  <node id="{nid}" visible="true" version="1" lat="{lat:.9f}" lon="{lon:.9f}">\n'
            f'    <tag k="ele" v="{ele:.2f}"/>\n  </node>'
        )
        self.node_at[key] = nid
        return nid

    def way(self, xy: np.ndarray, tags: dict[str, str]) -> tuple[int, np.ndarray]:
        """A way through the local points ``xy`` (before rotation); returns (id, rotated points)."""
        pts = xy @ self.rot.T
        refs = [self.node(p) for p in pts]
        wid = self._id()
        body = "".join(f'\n    <nd ref="{r}"/>' for r in refs)
        body += "".join(f'\n    <tag k="{k}" v="{v}"/>' for k, v in tags.items())
        self.ways.append(f'  <way id="{wid}" visible="true" version="1">{body}\n  </way>')
        key = "/".join(v for k, v in tags.items() if k in ("type", "subtype"))
        self.truth.lines.setdefault(key, []).append(pts)
        return wid, pts

    def relation(self, members: list[tuple[str, int, str]], tags: dict[str, str]) -> int:
        rid = self._id()
        self.relations[rid] = (members, tags)
        return rid

    def lanelet(self, left: tuple[int, np.ndarray], right: tuple[int, np.ndarray], subtype: str) -> int:
        lp, rp = left[1], right[1]
        if np.hypot(*(lp[0] - rp[-1])) < np.hypot(*(lp[0] - rp[0])):
            rp = rp[::-1]
        self.truth.lanelets.setdefault(subtype, []).append(np.concatenate([lp, rp[::-1]]))
        tags = {"type": "lanelet", "subtype": subtype, "location": "urban", "one_way": "yes"}
        if subtype == "crosswalk":
            tags = {"type": "lanelet", "subtype": "crosswalk", "participant:pedestrian": "yes", "one_way": "no"}
        return self.relation([("way", left[0], "left"), ("way", right[0], "right")], tags)

    def document(self) -> str:
        rels = []
        for rid, (members, tags) in self.relations.items():
            body = "".join(f'\n    <member type="{t}" ref="{r}" role="{role}"/>' for t, r, role in members)
            body += "".join(f'\n    <tag k="{k}" v="{v}"/>' for k, v in tags.items())
            rels.append(f'  <relation id="{rid}" visible="true" version="1">{body}\n  </relation>')
        return (
            '<?xml version="1.0" encoding="UTF-8"?>\n<osm version="0.6" generator="lanelet2">\n'
            + "\n".join(self.nodes + self.ways + rels)
            + "\n</osm>\n"
        )


def _line(a: tuple[float, float], b: tuple[float, float], bend_m: float = 0.0) -> np.ndarray:
    """Points every ~STEP_M from a to b, bent sideways by ``bend_m``·sin(π·s) (zero at both ends)."""
    a_, b_ = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    n = max(2, math.ceil(np.hypot(*(b_ - a_)) / STEP_M) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = a_ + t * (b_ - a_)
    d = (b_ - a_) / np.hypot(*(b_ - a_))
    return pts + bend_m * np.sin(np.pi * t) * np.array([-d[1], d[0]])


def _segment(
    w: _Writer, start: float, end: float, across: float, ns: bool, centre: dict[str, str], bend: float
) -> None:
    """One street segment from ``start`` to ``end`` along the street at ``across``."""

    def pt(s: float, off: float) -> tuple[float, float]:
        return (across + off, s) if ns else (s, across + off)

    def bent(off: float, a: float, b: float) -> np.ndarray:
        xy = _line(pt(a, off), pt(b, off))
        if ns and bend:
            frac = (xy[:, 1] - start) / (end - start)
            xy[:, 0] += bend * np.sin(np.pi * frac)
        return xy

    a, b = start + JUNCTION_HALF_M, end - JUNCTION_HALF_M
    flip = w.rng.random() < 0.5
    left_curb = bent(STREET_HALF_M, a, b)
    right_curb = bent(-STREET_HALF_M, a, b)
    curb_l = w.way(left_curb[::-1] if flip else left_curb, {"type": "curbstone", "subtype": "high"})
    curb_r = w.way(right_curb, {"type": "curbstone", "subtype": "high"})
    mid = w.way(bent(0.0, a, b), centre)
    # right-hand traffic: each lane has the centre marking on its left. lanelet2 orients a lanelet
    # by its roles (geometry::align turns the bounds so that the right one lies on the left one's
    # right), so the role order sets the direction. ``off`` points left of +s on east–west streets
    # (y = across + off) and right of it on north–south ones (x = across + off).
    right_of_ahead, right_of_back = (curb_l, curb_r) if ns else (curb_r, curb_l)
    ahead = w.lanelet(mid, right_of_ahead, "road")  # along +s
    back = w.lanelet(mid, right_of_back, "road")  # along −s (its right bound may be written along +s)
    # a stop line across the +s lane before the next intersection, tied to a right-of-way rule
    s_stop = b - STOP_BACK_M
    ahead_side = STREET_HALF_M if ns else -STREET_HALF_M
    stop = w.way(np.array([pt(s_stop, 0.0), pt(s_stop, ahead_side)]), {"type": "stop_line"})
    rule = w.relation(
        [("relation", back, "right_of_way"), ("relation", ahead, "yield"), ("way", stop[0], "ref_line")],
        {"type": "regulatory_element", "subtype": "right_of_way"},
    )
    w.relations[ahead][0].append(("relation", rule, "regulatory_element"))
    # a crosswalk right after the intersection the segment starts from
    c0, c1 = a + 1.0, a + 1.0 + CROSSWALK_M
    edge0 = w.way(np.array([pt(c0, -STREET_HALF_M), pt(c0, STREET_HALF_M)]), {"type": "pedestrian_marking"})
    edge1 = w.way(np.array([pt(c1, -STREET_HALF_M), pt(c1, STREET_HALF_M)]), {"type": "pedestrian_marking"})
    w.lanelet(edge0, edge1, "crosswalk")


def _junction(w: _Writer, cx: float, cy: float) -> None:
    """Straight-through lanelets with virtual bounds across the intersection at (cx, cy)."""
    h, j = STREET_HALF_M, JUNCTION_HALF_M
    for ns in (False, True):

        def pt(s: float, off: float, ns: bool = ns) -> tuple[float, float]:
            return (cx + off, cy + s) if ns else (cx + s, cy + off)

        lines = [w.way(_line(pt(-j, off), pt(j, off)), {"type": "virtual"}) for off in (-h, 0.0, h)]
        w.lanelet(lines[1], lines[0], "road")  # one way through (the centre on its left) ...
        w.lanelet(lines[1], lines[2], "road")  # ... and the other


def generate(
    out: str | Path,
    *,
    origin: tuple[float, float] = ORIGIN,
    streets: int = 3,
    spacing_m: float = 80.0,
    rotation_deg: float = 17.0,
    seed: int = 0,
    negative_ids: bool = False,
    georeference: bool = False,
) -> Path:
    """Write the map to ``out`` (``.osm``); returns the path. See the module docstring."""
    w = _Writer(origin, rotation_deg, negative_ids, seed)
    coords = [(k - (streets - 1) / 2) * spacing_m for k in range(streets)]
    middle = streets // 2
    for i, across in enumerate(coords):
        for k in range(streets - 1):
            ew = {"type": "line_thick" if i == middle else "line_thin", "subtype": "dashed"}
            _segment(w, coords[k], coords[k + 1], across, False, ew, 0.0)
            bend = float(w.rng.uniform(1.0, 3.0)) * (1 if w.rng.random() < 0.5 else -1)
            _segment(w, coords[k], coords[k + 1], across, True, {"type": "line_thin", "subtype": "solid"}, bend)
    for cx in coords:
        for cy in coords:
            _junction(w, cx, cy)
    # a parking area in the first block: two open outer ways (joined end to end) and an inner hole
    x0, y0 = coords[0] + STREET_HALF_M + 6.0, coords[0] + STREET_HALF_M + 6.0
    x1, y1 = x0 + 30.0, y0 + 20.0
    outer_a = w.way(np.array([(x0, y0), (x1, y0), (x1, y1)]), {"type": "fence"})
    outer_b = w.way(np.array([(x1, y1), (x0, y1), (x0, y0)]), {"type": "fence"})
    hole = np.array([(x0 + 12, y0 + 8), (x0 + 18, y0 + 8), (x0 + 18, y0 + 12), (x0 + 12, y0 + 12), (x0 + 12, y0 + 8)])
    inner = w.way(hole, {"type": "keepout"})
    w.relation(
        [("way", outer_a[0], "outer"), ("way", outer_b[0], "outer"), ("way", inner[0], "inner")],
        {"type": "multipolygon", "subtype": "parking"},
    )
    w.truth.parking.append((np.concatenate([outer_a[1], outer_b[1][1:]]), inner[1]))
    text = w.document()
    if georeference:
        zone = int((origin[1] + 180) // 6) + 1
        proj = f"+proj=utm +zone={zone} +ellps=WGS84 +units=m +no_defs"
        text = text.replace(
            'generator="lanelet2">\n', f'generator="lanelet2">\n  <geoReference>{proj}</geoReference>\n', 1
        )
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    _TRUTH[str(path)] = w.truth
    return path


_TRUTH: dict[str, Truth] = {}


def generate_drive(out_dir: str | Path, *, frames: int = 8, rotation_deg: float = 17.0, seed: int = 0) -> Path:
    """A drive over the map as a custom table (``uvilar.datasets.custom``): ``OUT/drive.csv`` and one
    small seeded JPEG per frame (``OUT/images/``). The car drives the eastbound lane of the middle
    east–west street at 10 m/s; poses are in the map's lanelet2 frame (``x_m``, ``y_m``, ``yaw_deg``),
    the camera (128×64, fx 64 px) sits 1.5 m up looking ahead. Returns the table's path."""
    import cv2

    rng = np.random.default_rng(seed)
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    a = math.radians(rotation_deg)
    rows = ["image_path,frame_id,sequence,timestamp_s,camera,fx,fy,cx,cy,x_m,y_m,yaw_deg,cam_z_m"]
    yy, xx = np.mgrid[0:64, 0:128]
    for k in range(frames):
        s, v = -60.0 + 1.0 * k, -LANE_M / 2
        x, y = math.cos(a) * s - math.sin(a) * v, math.sin(a) * s + math.cos(a) * v
        phase = rng.uniform(0, 2 * np.pi, size=3)
        img = np.stack([127 + 90 * np.sin(xx / (9.0 + 3 * c) + yy / 14.0 + phase[c]) for c in range(3)], -1)
        ok, buf = cv2.imencode(".jpg", img.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 70])
        assert ok
        (out / "images" / f"{k:04d}.jpg").write_bytes(buf.tobytes())
        rows.append(
            f"images/{k:04d}.jpg,drive/{k:04d},drive,{0.1 * k:.1f},front,64,64,64,32,"
            f"{x:.4f},{y:.4f},{rotation_deg:.1f},1.5"
        )
    table = out / "drive.csv"
    table.write_text("\n".join(rows) + "\n")
    return table


def truth(path: str | Path) -> Truth:
    """The geometry :func:`generate` wrote to ``path`` in this process (local frame, rotated)."""
    return _TRUTH[str(Path(path))]


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    print(generate(Path(sys.argv[1]) / "map.osm"), generate_drive(Path(sys.argv[1]) / "drive"))
