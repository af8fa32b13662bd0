"""The camera model and renderer: projection, occlusion, clutter, sky, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from uvilar.geometry import pose_to_se3
from uvilar.sim.camera import Box, Photometric, project, render
from uvilar.sim.rigs import CameraSpec, get_rig
from uvilar.sim.world import World

from .conftest import GROUND_RGB, cells, flat_world

RED, BLUE, YELLOW = (220, 30, 30), (30, 40, 220), (230, 210, 40)


@pytest.fixture(scope="module")
def camera(data_dir) -> CameraSpec:  # type: ignore[no-untyped-def]
    return get_rig("kitti", data_dir, 0.4)[0]


def _render(world: World, cam: CameraSpec, boxes: list[Box] | None = None) -> tuple[np.ndarray, np.ndarray]:
    c2w = pose_to_se3(np.zeros(3)) @ cam.cam_to_vehicle
    return render(world, c2w, cam.intrinsics, cam.width_px, cam.height_px, boxes), c2w


def _pixel(cam: CameraSpec, c2w: np.ndarray, xyz: tuple[float, float, float]) -> tuple[int, int]:
    uv, depth = project(cam.intrinsics, c2w, np.array([xyz], np.float64))
    assert depth[0] > 0
    u, v = uv[0]
    assert 0 <= u < cam.width_px and 0 <= v < cam.height_px
    return round(v), round(u)  # pixel centres sit at integer indices


def _pole(world: World, x: float, y: float, top_m: float, rgb: tuple[int, int, int]) -> None:
    rows, cols = cells(world, x - 0.25, y - 0.25, x + 0.25, y + 0.25)
    world.z_bottom_m[rows, cols], world.z_top_m[rows, cols], world.occluder_rgb[rows, cols] = 0.0, top_m, rgb


def test_a_ground_mark_appears_where_the_camera_model_projects_it(camera: CameraSpec) -> None:
    world = flat_world()
    rows, cols = cells(world, 14.75, -2.25, 15.25, -1.75)  # one 0.5 m cell centred at (15, -2)
    world.ground_rgb[rows, cols] = RED
    img, c2w = _render(world, camera)
    red = (img[..., 0] > 150) & (img[..., 1] < 110)
    assert red.any()
    ii, jj = np.nonzero(red)
    uv, _ = project(camera.intrinsics, c2w, np.array([[15.0, -2.0, 0.0]]))
    # the mark's image centroid is its projected centre (bilinear texture: within a pixel)
    assert abs(jj.mean() - uv[0, 0]) < 1.0 and abs(ii.mean() - uv[0, 1]) < 1.0
    # and red only inside the cell's projected outline (+ the bilinear half-cell blur)
    corners, _ = project(camera.intrinsics, c2w, np.array([[x, y, 0.0] for x in (14.5, 15.5) for y in (-2.5, -1.5)]))
    assert corners[:, 0].min() - 1 <= jj.min() and jj.max() <= corners[:, 0].max() + 1
    assert corners[:, 1].min() - 1 <= ii.min() and ii.max() <= corners[:, 1].max() + 1
    assert np.abs(img[-1, camera.width_px // 2].astype(int) - GROUND_RGB).max() < 15


def test_a_pole_is_seen_at_its_projected_pixel_and_the_sky_above_the_horizon(camera: CameraSpec) -> None:
    world = flat_world()
    _pole(world, 20.0, 3.0, 4.0, BLUE)
    img, c2w = _render(world, camera)
    r, c = _pixel(camera, c2w, (20.0, 3.0, 1.5))
    assert img[r, c, 2] > 150 and img[r, c, 0] < 100
    # above the pole's top: sky (brighter, bluish), not the pole
    r_top, c_top = _pixel(camera, c2w, (20.0, 3.0, 5.5))
    assert img[r_top, c_top, 2] > img[r_top, c_top, 0] > 90
    assert img[0, 0, 2] > img[0, 0, 0]


def test_a_building_occludes_what_is_behind_it(camera: CameraSpec) -> None:
    world = flat_world()
    _pole(world, 30.0, 0.0, 3.0, BLUE)
    rows, cols = cells(world, 30.75, -2.25, 31.25, 2.25)
    world.ground_rgb[rows, cols] = RED
    img, c2w = _render(world, camera)
    pole_px = _pixel(camera, c2w, (30.0, 0.0, 1.0))
    assert img[pole_px][2] > 150  # visible without the building
    rows, cols = cells(world, 15.0, -3.0, 19.0, 3.0)
    world.z_bottom_m[rows, cols], world.z_top_m[rows, cols], world.occluder_rgb[rows, cols] = 0.0, 10.0, YELLOW
    img2, _ = _render(world, camera)
    assert img2[pole_px][0] > 150 and img2[pole_px][2] < 120  # now the yellow facade
    red_before = ((img[..., 0] > 150) & (img[..., 1] < 110)).sum()
    red_after = ((img2[..., 0] > 150) & (img2[..., 1] < 110)).sum()
    assert red_before > 0 and red_after == 0  # the ground behind is hidden too
    # a building *behind* the pole does not hide it
    world2 = flat_world()
    _pole(world2, 30.0, 0.0, 3.0, BLUE)
    rows, cols = cells(world2, 35.0, -3.0, 39.0, 3.0)
    world2.z_bottom_m[rows, cols], world2.z_top_m[rows, cols], world2.occluder_rgb[rows, cols] = 0.0, 10.0, YELLOW
    img3, _ = _render(world2, camera)
    assert img3[pole_px][2] > 150


def test_a_vehicle_hides_the_road_and_is_hidden_by_nothing_in_front(camera: CameraSpec) -> None:
    world = flat_world()
    car = Box(12.0, 0.0, 0.2, 4.4, 1.8, 1.5, (200, 20, 200))
    img, c2w = _render(world, camera, [car])
    r, c = _pixel(camera, c2w, (12.0 - 2.2 * np.cos(0.2), -2.2 * np.sin(0.2), 0.5))
    assert img[r, c, 0] > 150 and img[r, c, 1] < 80 and img[r, c, 2] > 150
    behind = _pixel(camera, c2w, (13.0, 0.0, 0.0))  # ground point under the car: hidden
    assert not np.allclose(img[behind].astype(int), GROUND_RGB, atol=15)


def test_rendering_is_deterministic_given_the_generator(camera: CameraSpec) -> None:
    world = flat_world()
    _pole(world, 10.0, 1.0, 3.0, BLUE)
    c2w = pose_to_se3(np.array([0.0, 0.0, 0.1])) @ camera.cam_to_vehicle
    photo = Photometric(gain=1.1, gamma=0.9, blur_sigma_px=0.7, motion_blur_px=3, noise_sigma=4.0, vignette=0.2)
    a, b, c = (
        render(world, c2w, camera.intrinsics, camera.width_px, camera.height_px, None, photo, np.random.default_rng(s))
        for s in (1, 1, 2)
    )
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
