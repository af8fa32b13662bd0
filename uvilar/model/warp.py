"""SE(2) warps of BEV feature grids, in the crop conventions of :mod:`uvilar.maps.grid`.

A BEV grid is heading-up in some vehicle frame: row 0 is the largest ``x`` (forward), column 0
the largest ``y`` (left); cell ``(i, j)``'s centre is at::

    x = x_max_m - (i + 0.5) * resolution_m        y = y_max_m - (j + 0.5) * resolution_m

A map crop of ``S`` pixels is the special case ``x_max_m = y_max_m = S * resolution_m / 2``
(exactly :func:`uvilar.maps.grid.crop_pixel_to_vehicle`). All functions are differentiable
with respect to features and poses.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def crop_cell_index(x_m: Tensor, y_m: Tensor, size_px: int, resolution_m: float | Tensor) -> tuple[Tensor, Tensor]:
    """The crop cell (row i, column j, int64) holding each point of the crop frame (x forward,
    y left, metres): the torch counterpart of :func:`uvilar.maps.grid.vehicle_to_crop_pixel`,
    floored. Not clamped: a point outside the ``size_px`` grid gets an index outside
    [0, size_px). ``resolution_m`` a float or a tensor broadcastable against ``x_m``."""
    return (torch.floor(size_px / 2 - x_m / resolution_m).long(), torch.floor(size_px / 2 - y_m / resolution_m).long())


def grid_cell_centers(height_px: int, width_px: int, x_max_m: float, y_max_m: float, resolution_m: float) -> Tensor:
    """Vehicle coordinates (x fwd, y left) of the cell centres of a BEV grid → [H, W, 2] metres."""
    i = torch.arange(height_px, dtype=torch.float32) + 0.5
    j = torch.arange(width_px, dtype=torch.float32) + 0.5
    x = x_max_m - i * resolution_m
    y = y_max_m - j * resolution_m
    return torch.stack(torch.meshgrid(x, y, indexing="ij"), dim=-1)


def se2_apply(pose: Tensor, points: Tensor) -> Tensor:
    """Map points from a pose's frame to its parent frame.

    pose: [B, ..., 3] (x_m, y_m, yaw_rad), broadcastable against points [B, ..., 2] → [B, ..., 2].
    """
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    x = pose[..., 0] + c * points[..., 0] - s * points[..., 1]
    y = pose[..., 1] + s * points[..., 0] + c * points[..., 1]
    return torch.stack([x, y], dim=-1)


def points_to_grid_coords(
    points: Tensor,
    height_px: int,
    width_px: int,
    x_max_m: Tensor | float,
    y_max_m: Tensor | float,
    resolution_m: Tensor | float,
) -> Tensor:
    """Metric points [B, ..., 2] → ``F.grid_sample`` coordinates [B, ..., 2] (align_corners=False).

    ``x_max_m``, ``y_max_m``, ``resolution_m``: floats or [B] tensors.
    """
    shape = (-1,) + (1,) * (points.dim() - 2)
    as_b = [
        torch.as_tensor(v, dtype=points.dtype, device=points.device).reshape(shape) if isinstance(v, Tensor) else v
        for v in (x_max_m, y_max_m, resolution_m)
    ]
    x_max, y_max, res = as_b
    row = (x_max - points[..., 0]) / res  # continuous, pixel edges at integers
    col = (y_max - points[..., 1]) / res
    return torch.stack([2.0 * col / width_px - 1.0, 2.0 * row / height_px - 1.0], dim=-1)


def sample_grid(
    features: Tensor,
    points: Tensor,
    x_max_m: Tensor | float,
    y_max_m: Tensor | float,
    resolution_m: Tensor | float,
    mode: str = "bilinear",
) -> Tensor:
    """Bilinearly sample a BEV grid at metric points; zeros outside.

    features: [B, C, H, W]; points: [B, P, Q, 2] in the grid's vehicle frame → [B, C, P, Q].
    """
    h, w = features.shape[-2:]
    coords = points_to_grid_coords(points, h, w, x_max_m, y_max_m, resolution_m)
    return F.grid_sample(features, coords.to(features.dtype), mode=mode, padding_mode="zeros", align_corners=False)


def sample_crop(features: Tensor, points: Tensor, resolution_m: Tensor | float, mode: str = "bilinear") -> Tensor:
    """Sample a square crop grid (pose at its centre) at metric points [B, P, Q, 2] → [B, C, P, Q]."""
    size = features.shape[-1]
    half = resolution_m * size / 2.0
    return sample_grid(features, points, half, half, resolution_m, mode=mode)


def warp_to_grid(
    src: Tensor,
    src_x_max_m: Tensor | float,
    src_y_max_m: Tensor | float,
    src_resolution_m: Tensor | float,
    dst_points: Tensor,
    pose_src_in_dst: Tensor,
    mode: str = "bilinear",
) -> Tensor:
    """Resample grid ``src`` (in frame A) onto destination points given in frame B.

    ``pose_src_in_dst`` [B, ..., 3] is frame A expressed in frame B, so a point ``q`` of B is
    ``inverse(pose) ∘ q`` in A. dst_points: [B, P, Q, 2] metres in frame B → [B, C, P, Q].
    This is the differentiable SE(2) warp ``T_θ(F)`` of the paper (eq. 12).
    """
    c, s = torch.cos(pose_src_in_dst[..., 2]), torch.sin(pose_src_in_dst[..., 2])
    dx = dst_points[..., 0] - pose_src_in_dst[..., 0]
    dy = dst_points[..., 1] - pose_src_in_dst[..., 1]
    pts_a = torch.stack([c * dx + s * dy, -s * dx + c * dy], dim=-1)
    return sample_grid(src, pts_a, src_x_max_m, src_y_max_m, src_resolution_m, mode=mode)


def pose_to_crop_pixel(pose: Tensor, size_px: int, resolution_m: Tensor) -> Tensor:
    """Pose positions [B, 2+] (x, y m) in a crop frame → continuous crop pixel (row i, col j) [B, 2]."""
    i = size_px / 2.0 - pose[..., 0] / resolution_m
    j = size_px / 2.0 - pose[..., 1] / resolution_m
    return torch.stack([i, j], dim=-1)


def sample_grid_quadratic(
    features: Tensor,
    points: Tensor,
    x_max_m: Tensor | float,
    y_max_m: Tensor | float,
    resolution_m: Tensor | float,
) -> Tensor:
    """Bilinear sampling with its curvature bias removed; zeros outside.

    Linear interpolation of a peaked field underestimates it between cell centres by
    ``t(1 − t)/2 · f''`` per axis (``t`` the fractional position): sampled at a pose whose cells
    fall between centres, a log-likelihood looks worse than at a pose whose cells coincide with
    them, so every score built from it is pulled to the lattice (for BEV grids: to the prior's
    yaw and whole-cell shifts). Here the discrete second differences along rows and columns are
    interpolated too and the bias is subtracted: exact for fields quadratic within a cell, so a
    Gaussian log-likelihood is sampled without the lattice preference. Same arguments and
    result as :func:`sample_grid` (features [B, C, H, W], points [B, P, Q, 2] → [B, C, P, Q]),
    except that within two cells outside the grid the zero extension's curvature shows. To sample one grid at
    many point sets, build :func:`curvature_stack` once and call
    :func:`sample_curvature_stack` per set.
    """
    return sample_curvature_stack(curvature_stack(features), points, x_max_m, y_max_m, resolution_m)


def curvature_stack(features: Tensor) -> Tensor:
    """[B, C, H, W] → [B, 3C, H + 4, W + 4]: the field and its second differences along rows and
    columns, on the grid extended by two cells of zeros (the field is zero outside, so samples just
    outside see the second differences of the zero-extended field)."""
    features = F.pad(features, (2, 2, 2, 2))
    pad = F.pad(features, (1, 1, 1, 1))
    fxx = pad[..., 2:, 1:-1] - 2 * features + pad[..., :-2, 1:-1]  # along rows (x)
    fyy = pad[..., 1:-1, 2:] - 2 * features + pad[..., 1:-1, :-2]  # along columns (y)
    return torch.cat([features, fxx, fyy], dim=1)


def sample_curvature_stack(
    stack: Tensor,
    points: Tensor,
    x_max_m: Tensor | float,
    y_max_m: Tensor | float,
    resolution_m: Tensor | float,
    debias: bool = True,
) -> Tensor:
    """Sample a :func:`curvature_stack` of a grid whose extent is ``x_max_m``, ``y_max_m`` (the
    original grid's, without the margin) → [B, C, P, Q], as :func:`sample_grid_quadratic`;
    ``debias=False``: the plain bilinear samples (only the field's channels are sampled)."""
    x_max_m, y_max_m = x_max_m + 2 * resolution_m, y_max_m + 2 * resolution_m
    h, w = stack.shape[-2:]
    coords = points_to_grid_coords(points, h, w, x_max_m, y_max_m, resolution_m)
    c = stack.shape[1] // 3
    if not debias:
        return F.grid_sample(
            stack[:, :c], coords.to(stack.dtype), mode="bilinear", padding_mode="zeros", align_corners=False
        )
    s = F.grid_sample(stack, coords.to(stack.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
    f, sxx, syy = s[:, :c], s[:, c : 2 * c], s[:, 2 * c :]
    # fractional position between the two cell centres that bilinear sampling mixes
    row = (coords[..., 1] + 1) * h / 2 - 0.5
    col = (coords[..., 0] + 1) * w / 2 - 0.5
    tr, tc = row - row.floor(), col - col.floor()
    bias_r = (0.5 * tr * (1 - tr)).unsqueeze(1).to(f.dtype)
    bias_c = (0.5 * tc * (1 - tc)).unsqueeze(1).to(f.dtype)
    return f - bias_r * sxx - bias_c * syy
