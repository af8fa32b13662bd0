import numpy as np
import pytest

from uvilar.maps.grid import Grid, crop_affine, crop_pixel_to_vehicle, vehicle_to_crop_pixel


def test_world_pixel_round_trip_and_centres() -> None:
    g = Grid(origin_x_m=100.0, origin_y_m=50.0, resolution_m=0.25, width_px=40, height_px=20)
    # centre of pixel (row 0, col 0) is half a pixel east and south of the origin corner
    u, v = g.world_to_pixel(100.125, 49.875)
    assert (u, v) == (0.5, 0.5)
    x = np.random.default_rng(0).uniform(100, 110, 50)
    y = np.random.default_rng(1).uniform(45, 50, 50)
    x2, y2 = g.pixel_to_world(*g.world_to_pixel(x, y))
    np.testing.assert_allclose(x2, x)
    np.testing.assert_allclose(y2, y)
    assert g.bounds_m == (100.0, 45.0, 110.0, 50.0)


def test_rows_run_north_to_south() -> None:
    g = Grid(0.0, 10.0, 1.0, 10, 10)
    _, v_north = g.world_to_pixel(0.0, 9.0)
    _, v_south = g.world_to_pixel(0.0, 1.0)
    assert v_north < v_south


def test_covering_aligns_and_covers() -> None:
    g = Grid.covering(0.1, -3.3, 10.05, 7.2, 0.5)
    assert g.origin_x_m == 0.0 and g.origin_y_m == 7.5
    min_x, min_y, max_x, max_y = g.bounds_m
    assert min_x <= 0.1 and min_y <= -3.3 and max_x >= 10.05 and max_y >= 7.2


def test_crop_pixel_vehicle_round_trip() -> None:
    i, j = vehicle_to_crop_pixel(3.0, -2.0, 100, 0.5)
    # 3 m ahead is 6 px above the centre; 2 m to the right is 4 px right of the centre
    assert (i, j) == (44.0, 54.0)
    assert crop_pixel_to_vehicle(i, j, 100, 0.5) == (3.0, -2.0)


def test_crop_affine_maps_centre_and_forward() -> None:
    g = Grid(0.0, 100.0, 1.0, 100, 100)
    yaw = np.pi / 2  # facing north
    m = crop_affine(g, 50.0, 50.0, yaw, 20, 1.0)
    # crop pixel centre (index 9.5, 9.5 in cv2 convention = continuous 10, 10) → world (50, 50)
    col, row = m @ np.array([9.5, 9.5, 1.0])
    assert col == pytest.approx(49.5) and row == pytest.approx(49.5)
    # one pixel up in the crop (forward) is one metre north: one row up in the store
    col2, row2 = m @ np.array([9.5, 8.5, 1.0])
    assert col2 == pytest.approx(49.5) and row2 == pytest.approx(48.5)
    # one pixel left in the crop (vehicle left = west when facing north)
    col3, row3 = m @ np.array([8.5, 9.5, 1.0])
    assert col3 == pytest.approx(48.5) and row3 == pytest.approx(49.5)
