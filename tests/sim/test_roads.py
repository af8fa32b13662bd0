"""Road graph, routes and the drive: junctions, lanes and lane changes, speed, frame rate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely

from uvilar.errors import UvilarError
from uvilar.maps.grid import Grid
from uvilar.maps.store import StoreMetadata, TileStore, write_store
from uvilar.maps.taxonomy import ClassInfo
from uvilar.sim.roads import (
    DriveConfig,
    HalfWidthProbe,
    drive_along,
    plan_route,
    road_graph,
    road_half_width_probe,
)
from uvilar.sim.simulate import SimulateConfig

EAST = np.array([[0.0, 0.0], [600.0, 0.0]])  # heading east, the right side is −y


def _offsets(
    hw: float | HalfWidthProbe, seeds: range, cfg: DriveConfig | None = None, frames: int = 40
) -> list[np.ndarray]:
    """Per drive along EAST: the car's offsets right of the centreline (m)."""
    cfg = cfg or DriveConfig()
    return [-drive_along(EAST, np.random.default_rng(s), cfg, frames, hw).poses[:, 1] for s in seeds]


def test_crossing_roads_are_noded_into_a_junction() -> None:
    # two ways that cross without a shared vertex, plus a spur off the east arm
    g = road_graph(
        [
            shapely.LineString([(-100, 0), (100, 0)]),
            shapely.LineString([(0, -100), (0, 100)]),
            shapely.LineString([(50, 0), (50, 40)]),
        ]
    )
    degree = {n: len(v) for n, v in g.incident.items()}
    centre = int(np.argmin(np.linalg.norm(g.nodes, axis=1)))
    assert np.allclose(g.nodes[centre], (0, 0)) and degree[centre] == 4
    assert sorted(degree.values()).count(3) == 1  # the spur's junction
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
    cfg = DriveConfig(
        fps=2.0, cruise_speed_mps=(10.0, 10.0), lane_mode="keep", lane_offset_m=(1.5, 1.5), lane_wander_m=0.2
    )
    route = np.array([[0.0, 0.0], [400.0, 0.0]])
    d = drive_along(route, np.random.default_rng(1), cfg, 20)
    assert d.poses.shape == (20, 3) and np.allclose(np.diff(d.timestamps_s), 0.5)
    # heading east, the right side is −y: 1.5 m ± 0.2 m wander
    assert np.all((d.poses[:, 1] <= -1.29) & (d.poses[:, 1] >= -1.71))
    assert np.abs(d.poses[:, 2]).max() < 0.05  # the heading follows the gentle wander
    step = np.linalg.norm(np.diff(d.poses[:, :2], axis=0), axis=1)
    assert np.all(step <= 10.0 / cfg.fps * 1.01)  # the wander adds well under 1 %
    assert np.isclose(step[-5:].mean(), 5.0, atol=0.1)  # cruising at 10 m/s after the start
    assert d.speeds_mps[0] < d.speeds_mps[-1]  # accelerates from the start


@pytest.mark.parametrize("mode", ["keep", "lanes"])
def test_the_car_slows_down_in_a_sharp_turn(mode: str) -> None:
    cfg = DriveConfig(
        fps=5.0, cruise_speed_mps=(14.0, 14.0), lane_mode=mode, lane_offset_m=(1.5, 1.5), lane_wander_m=0.0
    )
    route = np.array([[0.0, 0.0], [150.0, 0.0], [150.0, 150.0]])
    d = drive_along(route, np.random.default_rng(2), cfg, 120)
    corner = np.argmin(np.linalg.norm(d.poses[:, :2] - (150.0, 0.0), axis=1))
    assert d.speeds_mps[corner] < 0.6 * d.speeds_mps.max()
    assert np.isclose(d.poses[-1, 2], np.pi / 2, atol=0.05)


def test_a_route_too_short_for_the_frames_is_an_error() -> None:
    with pytest.raises(UvilarError, match="too short"):
        drive_along(np.array([[0.0, 0.0], [20.0, 0.0]]), np.random.default_rng(0), DriveConfig(), 50)


def test_lane_drives_are_reproducible_with_a_seed() -> None:
    a, b, c = (drive_along(EAST, np.random.default_rng(s), DriveConfig(), 40, 13.0) for s in (5, 5, 6))
    assert np.array_equal(a.poses, b.poses) and np.array_equal(a.path, b.path)
    assert not np.allclose(a.poses, c.poses)


def test_on_a_wide_road_the_car_uses_several_lanes_and_changes_lane() -> None:
    # four lanes each way (half-width 13 m): the old lane keeping had a spread of about 0.3 m
    drives = _offsets(13.0, range(30))
    pooled = np.concatenate(drives)
    assert pooled.std() > 2.0
    assert pooled.min() >= 0.3 - 1e-9 and pooled.max() <= 13.0 - 1.0 + 1e-9
    lanes = [np.clip(np.floor(o / 3.25), 0, 3).astype(int) for o in drives]
    assert len(set(np.concatenate(lanes).tolist())) == 4  # every lane is driven in
    changed = sum(int(np.ptp(o) > 2.5) for o in drives)  # moved over by most of a lane
    assert 5 <= changed <= 28
    # a lane change is a smooth S-curve, not a jump: at 10 Hz, under 0.35 m sideways per metre along the road
    for seed in range(10):
        poses = drive_along(EAST, np.random.default_rng(seed), DriveConfig(fps=10.0), 200, 13.0).poses
        assert np.abs(np.diff(poses[:, 1]) / np.diff(poses[:, 0])).max() < 0.35


def test_on_a_narrow_road_the_car_stays_on_its_side() -> None:
    for hw, top in ((3.0, 2.0), (1.5, 0.5)):  # a 6 m residential street, a 3 m track
        pooled = np.concatenate(_offsets(hw, range(20)))
        assert pooled.min() >= 0.3 - 1e-9 and pooled.max() <= top + 1e-9  # right of the centre, off the kerb
    spread = np.concatenate(_offsets(3.0, range(20))).std()
    assert spread > 0.25  # still a spread: wander and swerves inside the lane


def test_swerves_and_wander_can_be_switched_off_and_keep_mode_is_the_old_drive() -> None:
    calm = DriveConfig(lane_change_per_100m=0.0, wander_std_m=0.0, swerve_per_100m=0.0)
    for o in _offsets(13.0, range(5), calm):
        assert np.ptp(o[5:]) < 1e-6 and abs(o[5] / 3.25 - 0.5 - round(o[5] / 3.25 - 0.5)) < 1e-6  # a lane centre
    keep = np.concatenate(_offsets(13.0, range(10), DriveConfig(lane_mode="keep")))
    assert keep.min() >= 1.2 - 0.3 - 1e-9 and keep.max() <= 2.0 + 0.3 + 1e-9  # width ignored, as before
    with pytest.raises(UvilarError, match="lane_mode"):
        DriveConfig(lane_mode="wild")
    assert SimulateConfig.from_dict({"drive": {"lane_mode": "keep", "swerve_m": [0.5, 1.0]}}).drive.lane_mode == "keep"


@pytest.mark.parametrize(
    "route",
    [
        EAST,
        np.array([[0.0, 0.0], [200.0, 0.0], [200.0, -400.0]]),
        np.array([[0.0, 0.0], [100.0, 0.0], [100.0, -100.0], [200.0, -100.0], [200.0, 300.0]]),
    ],
    ids=["straight", "right-turn", "zigzag"],
)
def test_the_heading_is_continuous(route: np.ndarray) -> None:
    for hw in (13.0, 3.0):
        for seed in range(10):
            d = drive_along(route, np.random.default_rng(seed), DriveConfig(fps=10.0), 250, hw)
            seg = np.diff(d.path, axis=0)
            turn = np.abs(np.diff(np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))))
            assert turn.max() < np.deg2rad(6.0)  # per 0.5 m of path: no kink, no fold-over
            dyaw = np.abs(np.diff(np.unwrap(d.poses[:, 2])))
            assert dyaw.max() < np.deg2rad(6.0)  # per frame at 10 Hz
            if route is EAST:
                assert np.abs(d.poses[:, 2]).max() < np.deg2rad(15.0)


def _road_store(tmp_path: Path, shape: list[tuple[float, float, float, float]]) -> TileStore:
    """A one-class (road) store, 0.25 m/px, over x ∈ [−100, 600], y ∈ [−60, 60], road boxes filled."""
    grid = Grid.covering(-100.0, -60.0, 600.0, 60.0, 0.25)
    cov = np.zeros((1, grid.height_px, grid.width_px), np.uint8)
    u = (np.arange(grid.width_px) + 0.5) * 0.25 + grid.origin_x_m
    v = grid.origin_y_m - (np.arange(grid.height_px) + 0.5) * 0.25
    for x0, x1, y0, y1 in shape:
        cov[0][np.ix_((v >= y0) & (v <= y1), (u >= x0) & (u <= x1))] = 255
    meta = StoreMetadata(
        crs="EPSG:32633",
        grid=grid,
        classes=(ClassInfo("road", "area"),),
        source={"kind": "test"},
        builder_version="test",
        build_time="2026-01-01T00:00:00",
        options={},
    )
    return write_store(tmp_path / "road.zarr", cov, meta)


def test_the_half_width_is_measured_on_the_road_raster(tmp_path: Path) -> None:
    # 26 m wide up to x = 250, then 6 m; a 10 m wide side road crosses at x = 100
    store = _road_store(tmp_path, [(-100, 250, -13, 13), (250, 600, -3, 3), (95, 105, -60, 60)])
    probe = road_half_width_probe(store)
    assert probe is not None and road_half_width_probe(store, "building") is None
    pts = np.array([[0.0, 0.0], [200.0, 2.0], [400.0, 0.0], [400.0, 20.0]])
    left = np.tile([0.0, 1.0], (4, 1))
    hw = probe(pts, left)
    assert np.allclose(hw[:3], [13.0, 11.0, 3.0], atol=0.3) and np.isnan(hw[3])  # the nearer edge; off the road
    for seed in range(15):
        d = drive_along(
            np.array([[-50.0, 0.0], [580.0, 0.0]]),
            np.random.default_rng(seed),
            DriveConfig(cruise_speed_mps=(11.0, 11.0)),
            80,
            probe,
        )
        x, off = d.poses[:, 0], -d.poses[:, 1]
        assert off.min() >= 0.3 - 1e-9
        assert off[x < 200].max() <= 12.0 + 1e-6  # the crossing does not widen the road
        assert off[x > 275].max() <= 2.0 + 0.05  # merged into the one lane of the narrow part
