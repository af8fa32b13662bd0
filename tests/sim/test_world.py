"""The world is not the map: elements missing, displaced and extra; the road kept; heights."""

from __future__ import annotations

import cv2
import numpy as np

from uvilar.sim.world import WorldConfig, _occluders, perturb

NAMES = ["road", "building", "crossing"]


def _map(n: int = 60) -> np.ndarray:
    """A road across the middle, ``n`` 4×4 m buildings beside it and a few crossings on it (0.5 m/px)."""
    cov = np.zeros((400, 400, 3), np.uint8)
    cov[190:210, :, 0] = 255
    rng = np.random.default_rng(0)
    for k in range(n):
        r = int(rng.choice([rng.integers(10, 170), rng.integers(220, 380)]))
        c = 6 * (k % 60) + 10
        cov[r : r + 8, c : c + 4, 1] = 255
    for c in range(20, 400, 80):
        cov[192:208, c : c + 6, 2] = 255
    return cov


def _count(ch: np.ndarray) -> int:
    return cv2.connectedComponents((ch > 0).astype(np.uint8))[0] - 1


def test_elements_go_missing_move_and_appear_but_the_road_stays() -> None:
    cov = _map()
    cfg = WorldConfig(missing_fraction=0.2, displaced_fraction=0.4, extra_fraction=0.1, max_displacement_m=1.5)
    world, counts = perturb(cov, NAMES, np.random.default_rng(3), cfg)
    assert np.array_equal(world[..., 0], cov[..., 0])
    n = _count(cov[..., 1]) + _count(cov[..., 2])
    assert 0.1 * n < counts["missing"] < 0.3 * n and 0.25 * n < counts["displaced"] < 0.55 * n
    assert counts["extra"] >= 1
    # extra buildings never land on the road
    assert not (world[190:210, :, 1] > 0).any()
    # without extras, a moved element moved at most 1.5 m = 3 px: every world building pixel is near a map one
    moved_only, _ = perturb(
        cov,
        NAMES,
        np.random.default_rng(3),
        WorldConfig(missing_fraction=0.0, displaced_fraction=1.0, extra_fraction=0.0, max_displacement_m=1.5),
    )
    dist = cv2.distanceTransform((cov[..., 1] == 0).astype(np.uint8), cv2.DIST_L2, 5)
    off = (moved_only[..., 1] > 0) & (dist > 0)
    assert off.any() and dist[off].max() <= 3 * np.sqrt(2) + 0.1


def test_perturbation_is_deterministic_given_the_seed() -> None:
    cov, cfg = _map(), WorldConfig()
    a, ca = perturb(cov, NAMES, np.random.default_rng(7), cfg)
    b, cb = perturb(cov, NAMES, np.random.default_rng(7), cfg)
    c, _ = perturb(cov, NAMES, np.random.default_rng(8), cfg)
    assert np.array_equal(a, b) and ca == cb and not np.array_equal(a, c)


def test_buildings_are_extruded_to_one_height_each_within_the_configured_range() -> None:
    cov = np.zeros((100, 100, 2), np.uint8)
    cov[10:30, 10:30, 1] = 255
    cov[50:70, 50:90, 1] = 255
    cfg = WorldConfig(building_height_m=(8.0, 20.0))
    bottom, top, _ = _occluders(cov, ["road", "building"], np.random.default_rng(0), cfg)
    for sl in ((slice(10, 30), slice(10, 30)), (slice(50, 70), slice(50, 90))):
        assert np.all(bottom[sl] == 0) and len(np.unique(top[sl])) == 1 and 8.0 <= top[sl][0, 0] <= 20.0
    assert np.all(np.isneginf(top[0:5, 0:5]))  # open ground: no occluder


def test_the_road_is_drawn_over_land_use_areas_and_its_markings_over_the_road() -> None:
    """OSM land-use areas (meadow, farmland) often cover the roads that cross them; the ground the
    camera sees must still show the road the car drives on — and its centreline — as the map does."""
    from uvilar.maps.grid import Grid
    from uvilar.sim.world import GROUND_LOOK, _ground

    names = ["road", "road_centreline", "vegetation"]
    cov = np.zeros((80, 80, 3), np.uint8)
    cov[30:50, :, 0] = 255  # a road across
    cov[39:41, :, 1] = 255  # its centreline
    cov[:, :, 2] = 255  # all of it inside a meadow
    img = _ground(cov, names, Grid(0.0, 40.0, 0.5, 80, 80), np.random.default_rng(0)).astype(np.float32)

    def near(region: np.ndarray, name: str) -> bool:
        return bool(np.abs(np.median(region.reshape(-1, 3), 0) - np.array(GROUND_LOOK[name][0])).max() < 40)

    assert near(img[32:38], "road") and not near(img[32:38], "vegetation")
    assert near(img[0:20], "vegetation")
    dashes = img[39:41].reshape(-1, 3).mean(-1)  # dashed: the bright paint on part of the line
    assert dashes.max() > 180
