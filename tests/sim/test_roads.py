"""Road graph, routes and the drive: junctions, lane keeping, speed, frame rate."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from uvilar.errors import UvilarError
from uvilar.sim.roads import DriveConfig, drive_along, plan_route, road_graph


def test_crossing_roads_are_noded_into_a_junction() -> None:
    # two ways that cross without a shared vertex, plus a spur off the east arm
    g = road_graph([shapely.LineString([(-100, 0), (100, 0)]), shapely.LineString([(0, -100), (0, 100)]),
                    shapely.LineString([(50, 0), (50, 40)])])
    degree = {n: len(v) for n, v in g.incident.items()}
    centre = int(np.argmin(np.linalg.norm(g.nodes, axis=1)))
    assert np.allclose(g.nodes[centre], (0, 0)) and degree[centre] == 4
    assert sorted(degree.values()).count(3) == 1          # the spur's junction
    assert len(g.edges) == 6 and np.isclose(g.lengths_m.sum(), 440.0)


def test_routes_follow_the_graph_and_turn_only_at_junctions() -> None:
    g = road_graph([shapely.LineString([(-100, 0), (100, 0)]), shapely.LineString([(0, -100), (0, 100)])])
    rng = np.random.default_rng(0)
    for _ in range(10):
        route = plan_route(g, rng, 150.0, (-101, -101, 101, 101))
        seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
        assert seg.sum() >= 150.0
        on_axis = np.isclose(route[:, 0], 0) | np.isclose(route[:, 1], 0)
        assert on_axis.all()
    with pytest.raises(UvilarError, match="far enough inside"):
        plan_route(g, rng, 10.0, (-10, -10, 10, 10))


def test_the_car_keeps_right_at_speed_and_is_sampled_at_the_frame_rate() -> None:
    cfg = DriveConfig(fps=2.0, cruise_speed_mps=(10.0, 10.0), lane_offset_m=(1.5, 1.5), lane_wander_m=0.2)
    route = np.array([[0.0, 0.0], [400.0, 0.0]])
    d = drive_along(route, np.random.default_rng(1), cfg, 20)
    assert d.poses.shape == (20, 3) and np.allclose(np.diff(d.timestamps_s), 0.5)
    # heading east, the right side is −y: 1.5 m ± 0.2 m wander
    assert np.all((d.poses[:, 1] <= -1.29) & (d.poses[:, 1] >= -1.71))
    assert np.abs(d.poses[:, 2]).max() < 0.05                    # the heading follows the gentle wander
    step = np.linalg.norm(np.diff(d.poses[:, :2], axis=0), axis=1)
    assert np.all(step <= 10.0 / cfg.fps * 1.01)                 # the wander adds well under 1 %
    assert np.isclose(step[-5:].mean(), 5.0, atol=0.1)          # cruising at 10 m/s after the start
    assert d.speeds_mps[0] < d.speeds_mps[-1]                      # accelerates from the start


def test_the_car_slows_down_in_a_sharp_turn() -> None:
    cfg = DriveConfig(fps=5.0, cruise_speed_mps=(14.0, 14.0), lane_offset_m=(1.5, 1.5), lane_wander_m=0.0)
    route = np.array([[0.0, 0.0], [150.0, 0.0], [150.0, 150.0]])
    d = drive_along(route, np.random.default_rng(2), cfg, 120)
    corner = np.argmin(np.linalg.norm(d.poses[:, :2] - (150.0, 0.0), axis=1))
    assert d.speeds_mps[corner] < 0.6 * d.speeds_mps.max()
    assert np.isclose(d.poses[-1, 2], np.pi / 2, atol=0.05)


def test_a_route_too_short_for_the_frames_is_an_error() -> None:
    with pytest.raises(UvilarError, match="too short"):
        drive_along(np.array([[0.0, 0.0], [20.0, 0.0]]), np.random.default_rng(0), DriveConfig(), 50)
