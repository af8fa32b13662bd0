"""A pinhole camera rendering of a :class:`~uvilar.sim.world.World` (numpy + cv2, no GPU).

Every pixel's ray (``K⁻¹ [j, i, 1]``, the loader's pixel convention) is cast from the
camera centre: it is marched across the world's 2.5-D occluder layer (buildings, walls,
trees, poles) in steps shorter than a cell, and the first cell whose [bottom, top]
height span contains the ray is the hit — so a building hides what is behind it. A ray
that reaches the ground first (``z = 0``, solved exactly: inverse perspective) takes
the ground texture there (bilinear, :func:`cv2.remap`); one that rises out of the scene
sees the sky. Dynamic clutter (vehicles, pedestrians) are oriented boxes intersected
analytically and z-buffered against the scene. Photometric effects are applied last:
exposure, white balance, gamma, blur, sensor noise, vignetting.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from uvilar.sim.world import World

STEP_M = 0.35  # march step along the ray's ground track: < the 0.5 m cell, so poles are hit
MAX_RANGE_M = 80.0  # beyond this the scene fades into haze
FOG_M = 140.0
HORIZON_RGB = np.array([205, 212, 222], np.float32)
ZENITH_RGB = np.array([105, 145, 205], np.float32)


@dataclass(frozen=True)
class Box:
    """An upright box on the ground: centre (x_m, y_m), yaw_rad, size metres, colour RGB."""

    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    height_m: float
    rgb: tuple[int, int, int]


@dataclass(frozen=True)
class Photometric:
    """Per-image effects (drawn per frame by the simulator)."""

    gain: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    blur_sigma_px: float = 0.0
    motion_blur_px: int = 0
    noise_sigma: float = 0.0
    vignette: float = 0.0


def pixel_rays(intrinsics: NDArray[np.float64], width_px: int, height_px: int) -> NDArray[np.float64]:
    """Camera-frame ray directions (z = 1) of every pixel → float64[H, W, 3]."""
    jj, ii = np.meshgrid(np.arange(width_px, dtype=np.float64), np.arange(height_px, dtype=np.float64))
    pix = np.stack([jj, ii, np.ones_like(jj)], axis=-1)
    result: NDArray[np.float64] = pix @ np.linalg.inv(intrinsics).T
    return result


def ground_rays(
    cam_to_frame: NDArray[np.float64], intrinsics: NDArray[np.float64], width_px: int, height_px: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Every pixel's ray and where it meets the ground plane ``z = 0`` (inverse perspective).

    ``cam_to_frame`` float64[4, 4]: the OpenCV camera in the frame the rays are wanted in (the
    world, or the vehicle). Returns (directions float64[N, 3], origin float64[3], ray parameter
    of the ground hit float64[N]: ``origin + t · direction`` lies on the ground; inf for a ray that
    does not point down), N = H·W pixels in row-major order.
    """
    rays = pixel_rays(intrinsics, width_px, height_px).reshape(-1, 3)
    dirs = rays @ cam_to_frame[:3, :3].T
    origin = cam_to_frame[:3, 3].astype(np.float64)
    down = dirs[:, 2] < -1e-9
    t_ground = np.where(down, -origin[2] / np.where(down, dirs[:, 2], -1.0), np.inf)
    return dirs, origin, t_ground


def project(
    intrinsics: NDArray[np.float64], cam_to_world: NDArray[np.float64], points_world: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """World points float64[N, 3] → (pixel (u=column, v=row) float64[N, 2], depth float64[N])."""
    world_to_cam = np.linalg.inv(cam_to_world)
    pc = points_world @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    uv = pc @ intrinsics.T
    return uv[:, :2] / uv[:, 2:3], pc[:, 2]


def _march(
    world: World, origin: NDArray[np.float64], dirs: NDArray[np.float64], limit: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
    """First occluder hit of each ray within ``limit`` (ray parameter) → (t, cell index, face-x)."""
    g = world.grid
    n = len(dirs)
    t_hit = np.full(n, np.inf)
    cell_hit = np.zeros(n, np.int64)
    face_x = np.zeros(n, bool)
    horiz = np.maximum(np.linalg.norm(dirs[:, :2], axis=1), 1e-9)
    ceiling = world.max_height_m
    # a ray above every occluder after some distance can stop there
    rising = dirs[:, 2] > 0
    t_top = np.where(rising, (ceiling - origin[2]) / np.where(rising, dirs[:, 2], 1.0), np.inf)
    t_end = np.minimum(limit, np.maximum(t_top, 0.0))
    t_end = np.minimum(t_end, MAX_RANGE_M / horiz)
    active = np.flatnonzero(t_end > 0)
    dt = STEP_M / horiz
    flat_b, flat_t = world.z_bottom_m.ravel(), world.z_top_m.ravel()
    h, w = world.z_top_m.shape
    k0, chunk = 0, 24
    while active.size:
        ks = np.arange(k0, k0 + chunk, dtype=np.float64) + 0.5
        t = dt[active, None] * ks[None, :]
        p = origin[None, None, :] + t[..., None] * dirs[active, None, :]
        col, row = g.cell_index(p[..., 0], p[..., 1])
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h) & (t < t_end[active, None])
        idx = np.where(inside, row * w + col, 0)
        z = p[..., 2]
        hit = inside & (flat_b[idx] <= z) & (z <= flat_t[idx])
        any_hit = hit.any(axis=1)
        if any_hit.any():
            first = hit.argmax(axis=1)
            rows = np.flatnonzero(any_hit)
            a = active[rows]
            f = first[rows]
            t_hit[a] = t[rows, f]
            cell_hit[a] = idx[rows, f]
            prev_col = np.floor((p[rows, f, 0] - dirs[a, 0] * dt[a] - g.origin_x_m) / g.resolution_m)
            face_x[a] = prev_col != col[rows, f]
        done = any_hit | (dt[active] * (k0 + chunk) >= t_end[active])
        active = active[~done]
        k0 += chunk
    return t_hit, cell_hit, face_x


def _boxes(
    boxes: list[Box], origin: NDArray[np.float64], dirs: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """Nearest ray parameter of a box hit (inf: none) and its shaded colour → (float64[N], uint8[N, 3])."""
    n = len(dirs)
    t_best = np.full(n, np.inf)
    rgb = np.zeros((n, 3), np.uint8)
    for b in boxes:
        c, s = np.cos(b.yaw_rad), np.sin(b.yaw_rad)
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world → box axes
        o = rot @ (origin - np.array([b.x_m, b.y_m, 0.0]))
        d = dirs @ rot.T
        lo = np.array([-b.length_m / 2, -b.width_m / 2, 0.0])
        hi = np.array([b.length_m / 2, b.width_m / 2, b.height_m])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= tmin) & (tmin > 0) & (tmin < t_best)
        if hit.any():
            t_best[hit] = tmin[hit]
            zrel = (o[2] + tmin[hit] * d[hit, 2]) / b.height_m
            shade = np.where(zrel > 0.6, 0.55, 1.0)  # windows darker than the body
            rgb[hit] = np.clip(np.array(b.rgb)[None, :] * shade[:, None], 0, 255).astype(np.uint8)
    return t_best, rgb


def render(
    world: World,
    cam_to_world: NDArray[np.float64],
    intrinsics: NDArray[np.float64],
    width_px: int,
    height_px: int,
    boxes: list[Box] | None = None,
    photometric: Photometric | None = None,
    rng: np.random.Generator | None = None,
) -> NDArray[np.uint8]:
    """One camera image → uint8[H, W, 3] RGB. ``cam_to_world`` float64[4, 4] (OpenCV camera)."""
    dirs, origin, t_ground = ground_rays(cam_to_world, intrinsics, width_px, height_px)
    t_occ, cell, face_x = _march(world, origin, dirs, t_ground)
    t_box, box_rgb = _boxes(boxes or [], origin, dirs)
    horiz = np.linalg.norm(dirs[:, :2], axis=1)
    n = len(dirs)
    out = np.zeros((n, 3), np.float32)
    # sky: a gradient by elevation
    elev = np.clip(dirs[:, 2] / np.maximum(np.linalg.norm(dirs, axis=1), 1e-9), 0, 1)
    sky = HORIZON_RGB + (ZENITH_RGB - HORIZON_RGB) * np.sqrt(elev)[:, None]
    ground_ok = np.isfinite(t_ground) & (t_ground * horiz < MAX_RANGE_M * 1.5)
    t_scene = np.where(np.isfinite(t_occ), t_occ, np.where(ground_ok, t_ground, np.inf))
    is_box = t_box < t_scene
    is_occ = ~is_box & np.isfinite(t_occ)
    is_ground = ~is_box & ~is_occ & ground_ok
    out[:] = sky
    if is_ground.any():
        g = world.grid
        p = origin[None, :] + t_ground[is_ground, None] * dirs[is_ground]
        u = ((p[:, 0] - g.origin_x_m) / g.resolution_m - 0.5).astype(np.float32)
        v = ((g.origin_y_m - p[:, 1]) / g.resolution_m - 0.5).astype(np.float32)
        m = len(u)
        side = 1024  # cv2.remap maps must be < 32767 on each side: lay the points out in rows
        pad = (-m) % side
        u, v = np.pad(u, (0, pad)).reshape(-1, side), np.pad(v, (0, pad)).reshape(-1, side)
        tex = cv2.remap(
            world.ground_rgb, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(128, 122, 112)
        )
        out[is_ground] = tex.reshape(-1, 3)[:m]
    if is_occ.any():
        colour = world.occluder_rgb.reshape(-1, 3)[cell[is_occ]].astype(np.float32)
        p = origin[None, :] + t_occ[is_occ, None] * dirs[is_occ]
        along = np.where(face_x[is_occ], p[:, 1], p[:, 0])
        window = ((p[:, 2] % 3.0) > 1.0) & ((p[:, 2] % 3.0) < 2.2) & ((along % 3.0) > 0.8) & ((along % 3.0) < 2.2)
        tall = world.z_top_m.ravel()[cell[is_occ]] > 4.0
        shade = np.where(face_x[is_occ], 0.88, 1.0) * np.where(window & tall, 0.6, 1.0)
        out[is_occ] = colour * shade[:, None]
    if is_box.any():
        out[is_box] = box_rgb[is_box]
    # haze with distance
    dist = np.where(is_box, t_box, np.where(is_occ, t_occ, np.where(is_ground, t_ground, np.inf))) * horiz
    fog = (1.0 - np.exp(-np.minimum(dist, 1e6) / FOG_M))[:, None]
    seen = np.isfinite(dist)
    out[seen] = out[seen] * (1 - fog[seen]) + HORIZON_RGB * fog[seen]
    img = out.reshape(height_px, width_px, 3)
    if photometric is not None:
        img = apply_photometric(img, photometric, rng or np.random.default_rng(0))
    return np.clip(img, 0, 255).astype(np.uint8)


def apply_photometric(img: NDArray[np.float32], p: Photometric, rng: np.random.Generator) -> NDArray[np.float32]:
    """Exposure, white balance, gamma, blur, vignetting and sensor noise on a float RGB image."""
    h, w = img.shape[:2]
    x: NDArray[Any] = img / 255.0 * p.gain * np.asarray(p.white_balance, np.float32)
    x = np.clip(x, 0, 1) ** (1.0 / p.gamma)
    if p.motion_blur_px > 1:
        k = np.zeros((p.motion_blur_px, p.motion_blur_px), np.float32)
        k[p.motion_blur_px // 2, :] = 1.0 / p.motion_blur_px
        x = cv2.filter2D(x, -1, k)
    if p.blur_sigma_px > 0.05:
        x = cv2.GaussianBlur(x, (0, 0), p.blur_sigma_px)
    if p.vignette > 0:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
        x = x * (1 - p.vignette * r2 / 2)[..., None]
    x = x * 255.0 + rng.normal(0, p.noise_sigma, x.shape).astype(np.float32)
    result: NDArray[np.float32] = x.astype(np.float32)
    return result
