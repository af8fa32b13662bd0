"""Localization-uncertainty-guided registration (paper §3.3, eqs. 10–14).

1. Pose decoder: the association P = softmax(S_uncert) votes for vehicle poses — for a
   pose bin (x, y, φ) each visible visual cell i reads log P at its implied map position
   (x, y) + R(φ)·p_i — and convolutions turn the vote volume into joint logits whose
   marginals are the per-DoF histograms p_x, p_y, p_φ (Gaussian-smoothed targets).
   Memory: B·Nv·N_φ·N_x·N_y samples, computed one yaw bin at a time.
2. Entropies U_d (eq. 10); coarse pose = the joint mode + the MLP on the concatenated histograms
   (a residual bounded to one bin); the joint prior
   p_x ⊗ p_y ⊗ p_φ (eq. 11), evaluated at every candidate by linear interpolation per axis
   (exactly the trilinear interpolation of the rank-1 joint).
3. Candidates (H_s × W_s × D_s) around the coarse pose; per candidate the map features are
   warped into the candidate's vehicle frame (the SE(2) warp T_θ of eq. 12, taken on the
   visual cells so only Nv samples are needed) and compared with the visual features (L2):
   D_cost(cell, candidate). ``cost_mode="per_cell"`` (eq. 13 as written): D_fused = D_cost +
   λ·repeat(unsqueeze(P_uncert)) per cell, a per-cell 1×1 network on D_fused and per-cell weights
   from the visual features and U_P aggregate the cells (:class:`CellAggregation`), 3-D
   convolutions over the candidates → C. ``cost_mode="mean"``: the weighted mean of D_cost over
   the cells first, + λ·prior, then the convolutions. softmax(C + γ·prior) and the expectation
   over candidates → fine pose (eq. 14); γ one learned scalar or predicted from the histograms'
   entropies U_d (``gamma_mode="scene"``, :class:`SceneGamma`). Memory: B·D·Nv·(H_s·W_s) floats
   per yaw candidate, B·Nv·H_s·W_s·D_s·hidden for the per-cell network.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor, nn

from uvilar.model.association import support_window
from uvilar.model.contract import exporting
from uvilar.model.layers import PositiveScale
from uvilar.model.warp import (
    crop_cell_index,
    curvature_stack,
    points_to_grid_coords,
    sample_crop,
    sample_curvature_stack,
    se2_apply,
)


def gaussian_histogram_target(value: Tensor, centers: Tensor, sigma: float) -> Tensor:
    """Normalized targets: value [B], uniform bin centres [N] → [B, N] (sums to 1).

    ``sigma`` > 0: a Gaussian of that width. ``sigma`` = 0: the exact-cell target — the value's
    linear-interpolation weights on its two neighbouring bins, so that the cross-entropy is the
    negative log-likelihood of the truth itself (the template-matching baseline's loss), not of a
    blurred version: a Gaussian one bin wide is as wide as the fine prior's yaw error and rewards a
    histogram centred at the prior almost as much as one centred at the truth."""
    v = value.clamp(centers[0], centers[-1]).unsqueeze(-1)
    if sigma == 0:
        step = (centers[-1] - centers[0]) / max(centers.numel() - 1, 1)
        return (1 - ((centers - v) / step).abs()).clamp(min=0)
    g = torch.exp(-0.5 * ((centers - v) / sigma) ** 2)
    return g / g.sum(-1, keepdim=True)


def entropy(p: Tensor) -> Tensor:
    """Shannon entropy (nats) along the last axis (eq. 10): [..., N] → [...]."""
    return -(p * torch.log(p.clamp(min=1e-12))).sum(-1)


def interp_hist(p: Tensor, centers: Tensor, values: Tensor) -> Tensor:
    """Linearly interpolate histograms p [B, N] (uniform bins) at values [B, M] → [B, M]; 0 outside."""
    n = centers.numel()
    step = (centers[-1] - centers[0]) / max(n - 1, 1)
    pos = (values - centers[0]) / step
    lo = pos.floor().long()
    frac = pos - lo.to(pos.dtype)
    pad = F.pad(p, (1, 1))  # index 0 and n+1 are zero
    lo_i = (lo + 1).clamp(0, n + 1)
    hi_i = (lo + 2).clamp(0, n + 1)
    return torch.gather(pad, 1, lo_i) * (1 - frac) + torch.gather(pad, 1, hi_i) * frac


def vote_window_radius(points_m: Tensor, reach_m: float, reach_rad: float, resolution_m: float) -> int:
    """Half-size r (cells) of the map window that holds every position a visual cell can vote from.

    A cell at p (vehicle frame) lands at t + R(φ)·p with |t_x|, |t_y| ≤ ``reach_m`` and
    |φ| ≤ ``reach_rad``: at most √2·reach + 2·|p|·sin(reach_rad/2) from p. Three more cells cover
    the cell that holds p itself, the bilinear neighbours and the neighbours of those (the second
    differences of :func:`~uvilar.model.warp.sample_grid_quadratic`).
    """
    disp = math.sqrt(2) * reach_m + 2 * float(points_m.norm(dim=-1).max()) * math.sin(min(reach_rad, math.pi) / 2)
    return math.ceil(disp / resolution_m) + 3


# separable_vote_weights: the largest cost of the separable votes, in multiply-adds per bilinear tap of
# the sampled form (a grid_sample tap costs onnxruntime ~20 multiply-adds of a MatMul; the demo models
# need 7.5), and the largest number of entries of its interpolation matrices (~64 MB of float32)
SEPARABLE_VOTE_COST = 16.0
SEPARABLE_VOTE_FLOATS = 16_000_000


def separable_vote_weights(
    points_m: Tensor,
    cx: Tensor,
    cy: Tensor,
    cyaw: Tensor,
    map_hw: int,
    resolution_m: float,
    radius: int | None,
    debias: bool = True,
) -> tuple[NDArray[np.int64], NDArray[np.float32], NDArray[np.float32]] | None:
    """The constants of :meth:`PoseDecoder.votes_export` (an exported graph's cells and bins are fixed).

    Cell i votes for pose bin (φ, x, y) with its log P at the map position R(φ)·p_i + (x, y): a
    continuous map row that depends on (i, φ, x) only and a column that depends on (i, φ, y) only.
    Bilinear sampling there is r·P·cᵀ with r, c the rows' and columns' tent weights, and the
    curvature correction of :func:`~uvilar.model.warp.sample_curvature_stack` (the bilinear samples
    of the second differences along rows and columns, times t(1 − t)/2) is r·P·(b_c·c·D)ᵀ and
    (b_r·r·D)·P·cᵀ with D the second-difference matrix, so the debiased sample is
    r·P·(c − b_c·c·D)ᵀ − (b_r·r·D)·P·cᵀ: two separable terms (S = 2; S = 1 without ``debias``).
    Each cell reads a Wr × Wc window of map cells that holds every tap of its bins (as few as they
    need); the field is 0 outside the map and, with ``radius``, outside the ±radius window of
    :meth:`PoseDecoder.votes` around the cell's own map cell (there the weights are 0).

    points_m [Nv, 2] (m, vehicle frame), bin centres cx [Nx], cy [Ny], cyaw [Nφ] → (index [Nv, Wr, Wc]:
    the map cell (row·map_hw + column) each window entry reads, clamped into the map; rows
    [Nφ, S·Nx, Nv·Wr]: term s's row weights of bin (φ, x) on cell i's window row; cols
    [Nφ, Nv, Wc, S·Ny]: its column weights of window column → bin (φ, y)). The votes of cell i are
    Σ_s rows_s · window_i · cols_s, computed in float64 and stored as float32. None where the two
    products would take more than :data:`SEPARABLE_VOTE_COST` multiply-adds per bilinear tap of the
    sampled form, or the matrices more than :data:`SEPARABLE_VOTE_FLOATS` entries (a wide search: the
    windows grow with the search range, the taps do not)."""
    p = points_m.detach().double().cpu().numpy()
    xs, ys = (t.detach().double().cpu().numpy() for t in (cx, cy))
    yaw = cyaw.detach().double().cpu().numpy()
    cos, sin = np.cos(yaw)[None], np.sin(yaw)[None]
    rot_x = cos * p[:, :1] - sin * p[:, 1:]  # [Nv, Nφ]
    rot_y = sin * p[:, :1] + cos * p[:, 1:]
    # continuous map row / column (cell centres at integers) of every bin's position
    pos_r = map_hw / 2 - (rot_x[:, :, None] + xs[None, None]) / resolution_m - 0.5  # [Nv, Nφ, Nx]
    pos_c = map_hw / 2 - (rot_y[:, :, None] + ys[None, None]) / resolution_m - 0.5  # [Nv, Nφ, Ny]
    i0, j0 = (t.cpu().numpy() for t in crop_cell_index(points_m[:, 0], points_m[:, 1], map_hw, resolution_m))
    ext = 1 if debias else 0  # the second differences read one more cell each side

    def tent(d: NDArray[np.float64]) -> NDArray[np.float64]:
        out: NDArray[np.float64] = np.clip(1.0 - np.abs(d), 0.0, None)
        return out

    def axis(
        pos: NDArray[np.float64], own: NDArray[np.int64]
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        # [Nv]: the first and last cell a bin's taps read, inside the map (and the ±radius window)
        lo = np.maximum(np.floor(pos).min(axis=(1, 2)).astype(np.int64) - ext, 0)
        hi = np.minimum(np.floor(pos).max(axis=(1, 2)).astype(np.int64) + 1 + ext, map_hw - 1)
        if radius is not None:
            lo, hi = np.maximum(lo, own - radius), np.minimum(hi, own + radius)
        width = max(int((hi - lo).max()) + 1, 1)
        cell = lo[:, None] + np.arange(width)  # [Nv, W]
        valid = (cell >= 0) & (cell < map_hw)
        if radius is not None:
            valid &= np.abs(cell - own[:, None]) <= radius
        d = cell[:, None, None, :] - pos[..., None]  # [Nv, Nφ, N, W]
        frac = pos - np.floor(pos)
        plain = tent(d) * valid[:, None, None, :]
        curv = (0.5 * frac * (1 - frac))[..., None] * (tent(d - 1) - 2 * tent(d) + tent(d + 1))
        return np.clip(cell, 0, map_hw - 1), plain, curv * valid[:, None, None, :]

    nv, nyaw, nx = pos_r.shape
    ny, terms = pos_c.shape[-1], 2 if debias else 1
    ext_r = int(np.ptp(np.floor(pos_r), axis=(1, 2)).max()) + 2 + 2 * ext  # the widths before clipping
    ext_c = int(np.ptp(np.floor(pos_c), axis=(1, 2)).max()) + 2 + 2 * ext
    macs = nyaw * nv * ext_r * ext_c * terms * ny + nyaw * terms * nx * terms * ny * nv * ext_r
    floats = nyaw * terms * nv * (nx * ext_r + ext_c * ny)
    if macs > SEPARABLE_VOTE_COST * nv * nyaw * nx * ny * 4 * (1 + 2 * ext) or floats > SEPARABLE_VOTE_FLOATS:
        return None
    cell_r, r_plain, r_curv = axis(pos_r, i0)
    cell_c, c_plain, c_curv = axis(pos_c, j0)
    index = cell_r[:, :, None] * map_hw + cell_c[:, None, :]
    r_terms = [r_plain, r_curv] if debias else [r_plain]  # [Nv, Nφ, Nx, Wr] each
    c_terms = [c_plain - c_curv, c_plain] if debias else [c_plain]  # [Nv, Nφ, Ny, Wc] each
    rows = np.concatenate([r.transpose(1, 2, 0, 3).reshape(nyaw, nx, -1) for r in r_terms], axis=1)
    cols = np.concatenate([c.transpose(1, 0, 3, 2) for c in c_terms], axis=-1)
    return index, rows.astype(np.float32), np.ascontiguousarray(cols, dtype=np.float32)


class PoseDecoder(nn.Module):
    """Votes of the visual cells for vehicle poses → joint pose logits (the decoder of eq. 10's histograms).

    The joint logits are ``s · votes`` plus a residual from a small 3-D convolution over
    (yaw, x, y) with replicate padding and a near-zero initial last layer. A 3-D convolution is
    translation-equivariant in pose, so the residual can sharpen or smooth the evidence but not
    learn where poses usually are (a 2-D convolution with yaw bins as channels learned the
    population's yaw distribution and threw the per-frame yaw evidence away). ``s`` starts at
    ``scale_init``: the votes are a *mean* log-likelihood over the visible cells, in which a 1°
    yaw error at 22 m range costs ≈ 0.03 nats, so a unit scale left the yaw logits flat.
    """

    def __init__(
        self,
        bins_yaw: int,
        hidden: int = 8,
        scale_init: float = 50.0,
        prior_init: tuple[float, float, float] | None = None,
    ) -> None:
        super().__init__()
        # the search prior: a centred Gaussian over (x, y, φ) with learned widths (None: off)
        self.prior_sd = nn.ModuleList([PositiveScale(v) for v in prior_init]) if prior_init is not None else None
        last = nn.Conv3d(hidden, 1, 3, 1, 1, padding_mode="replicate", bias=False)
        nn.init.normal_(last.weight, std=1e-3)  # ≈ 0: starts as the scaled votes, yet trains
        self.net = nn.Sequential(
            nn.Conv3d(1, hidden, 3, 1, 1, padding_mode="replicate"),
            nn.ReLU(inplace=True),
            nn.Conv3d(hidden, hidden, 3, 1, 1, padding_mode="replicate"),
            nn.ReLU(inplace=True),
            last,
        )
        self.scale = PositiveScale(scale_init)

    def votes(
        self,
        log_p: Tensor,
        map_hw: int,
        map_resolution_m: Tensor,
        vis_points_m: Tensor,
        weights: Tensor,
        cx: Tensor,
        cy: Tensor,
        cyaw: Tensor,
        window: bool = True,
        debias: bool = True,
    ) -> Tensor:
        """log_p [B, Nv, Nm]; vis_points_m [Nv, 2] or per sample [B, Nv, 2]; weights [B, Nv] (≥ 0)
        → weighted mean log-likelihood [B, Nφ, Nx, Ny].

        A visual cell i can only vote from map cells within reach of where it lies at pose 0
        (|t| ≤ the x/y range, |φ| ≤ the yaw range), so each cell's log P is first cut to that
        window (:func:`vote_window_radius`); the result equals sampling the whole map, but the
        sampling and its backward pass touch (2r+1)² cells per visual cell instead of Nm (≈ 8×
        fewer for the ``fine`` ranges). ``window=False`` (or a window as large as the map) samples
        the whole map. log P is sampled with :func:`~uvilar.model.warp.sample_grid_quadratic`: plain bilinear
        sampling (``debias=False``) pulls the votes to the lattice of the prior (its yaw, whole-cell shifts).
        """
        b, nv, _ = log_p.shape
        lp = (log_p.float() + math.log(map_hw * map_hw)).clamp(min=-10.0)  # log(P·Nm): 0 = uniform
        reach = float(max(cx.abs().max(), cy.abs().max()))
        radius = vote_window_radius(vis_points_m, reach, float(cyaw.abs().max()), float(map_resolution_m.min()))
        res = map_resolution_m.repeat_interleave(nv)
        if window and 2 * radius + 1 < map_hw:
            pts0 = vis_points_m.expand(b, -1, -1)
            idx, inside = support_window(pts0, map_hw, map_resolution_m.view(b, 1), radius)
            lp = (torch.gather(lp, 2, idx) * inside).view(b * nv, 1, 2 * radius + 1, -1)
            # the window's top-left corner in the crop frame: cell (i0 − r, j0 − r)'s NW corner
            res_b = map_resolution_m.view(b, 1)
            i0, j0 = crop_cell_index(pts0[..., 0], pts0[..., 1], map_hw, res_b)
            x_max = ((map_hw / 2 - i0 + radius) * res_b).flatten()
            y_max = ((map_hw / 2 - j0 + radius) * res_b).flatten()
        else:
            lp = lp.view(b * nv, 1, map_hw, map_hw)
            x_max = y_max = res * map_hw / 2
        stack = curvature_stack(lp)  # once for all yaw bins
        grid_xy = torch.stack(torch.meshgrid(cx, cy, indexing="ij"), -1)  # [Nx, Ny, 2]
        wn = weights / weights.sum(-1, keepdim=True).clamp(min=1e-6)
        out = []
        for yaw in cyaw:  # one yaw bin at a time bounds the memory to B·Nv·Nx·Ny
            c, s = torch.cos(yaw), torch.sin(yaw)
            p = vis_points_m.expand(b, -1, -1)
            rot = torch.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], -1)  # [B, Nv, 2]
            pts = (grid_xy.view(1, 1, *grid_xy.shape) + rot.view(b, nv, 1, 1, 2)).reshape(b * nv, *grid_xy.shape)
            v = sample_curvature_stack(stack, pts, x_max, y_max, res, debias)[:, 0].view(b, nv, *grid_xy.shape[:2])
            out.append(torch.einsum("bvxy,bv->bxy", v, wn))
        return torch.stack(out, dim=1)

    def votes_export(
        self,
        log_p: Tensor,
        map_hw: int,
        resolution_m: float,
        vis_points_m: Tensor,
        weights: Tensor,
        cx: Tensor,
        cy: Tensor,
        cyaw: Tensor,
        debias: bool = True,
    ) -> Tensor:
        """:meth:`votes` in an exported graph, whose cells (``vis_points_m`` [Nv, 2], the rows of log_p
        [B, Nv, Nm]), cell size and pose bins are fixed, so that every sampling position is a constant:
        the debiased bilinear sampling of each cell's log P at its (yaw, x, y) bins is separable
        (:func:`separable_vote_weights`), and the votes are one gather of each cell's rows × columns
        window at constant indices and two matrix products with constant interpolation matrices (the
        first over the window's columns, the second over the cells and the window's rows, which also
        sums the cells) — no grid_sample. Where those matrices would cost more than sampling (wide
        searches, :func:`separable_vote_weights` returns None), :meth:`votes_export_sampled`. The same
        votes as :meth:`votes` up to float rounding → [B, Nφ, Nx, Ny]."""
        b, nv, nm = log_p.shape
        nyaw, nx, ny = cyaw.numel(), cx.numel(), cy.numel()
        res = float(resolution_m)
        reach = float(max(cx.abs().max(), cy.abs().max()))
        radius = vote_window_radius(vis_points_m, reach, float(cyaw.abs().max()), res)
        weights_sep = separable_vote_weights(
            vis_points_m, cx, cy, cyaw, map_hw, res, radius if 2 * radius + 1 < map_hw else None, debias
        )
        if weights_sep is None:  # a search so wide that the interpolation matrices would outweigh sampling
            return self.votes_export_sampled(log_p, map_hw, resolution_m, vis_points_m, weights, cx, cy, cyaw, debias)
        dev = log_p.device
        index, rows, cols = (torch.from_numpy(a).to(dev) for a in weights_sep)
        _, wr, wc = index.shape
        flat = (index + (torch.arange(nv, device=dev) * nm).view(nv, 1, 1)).flatten()
        lp = log_p.float().reshape(b, nv * nm)[:, flat].view(b, nv, wr, wc)
        wn = weights.float() / weights.float().sum(-1, keepdim=True).clamp(min=1e-6)
        q = (lp + math.log(map_hw * map_hw)).clamp(min=-10.0) * wn.view(b, nv, 1, 1)
        t = torch.matmul(q.unsqueeze(1), cols)  # [B, Nφ, Nv, Wr, S·Ny]: each cell's window rows at the y bins
        s = rows.shape[1] // nx
        m = torch.matmul(rows, t.reshape(b, nyaw, nv * wr, s * ny))  # [B, Nφ, S·Nx, S·Ny], summed over cells
        if s == 1:
            return m
        return m[:, :, :nx, :ny] - m[:, :, nx:, ny:]

    def votes_export_sampled(
        self,
        log_p: Tensor,
        map_hw: int,
        resolution_m: float,
        vis_points_m: Tensor,
        weights: Tensor,
        cx: Tensor,
        cy: Tensor,
        cyaw: Tensor,
        debias: bool = True,
    ) -> Tensor:
        """:meth:`votes_export`'s form where the separable one would be too large (wide searches): each
        cell's window is one gather at constant indices, the sampling positions are separable (row:
        cell, yaw, x; column: cell, yaw, y), so the grid and the curvature correction are built from
        small constants, all yaw bins are sampled by one grid_sample, and the weighted mean over cells
        is a matrix product → [B, Nφ, Nx, Ny]."""
        b, nv, nm = log_p.shape
        nyaw, nx, ny = cyaw.numel(), cx.numel(), cy.numel()
        res = float(resolution_m)
        reach = float(max(cx.abs().max(), cy.abs().max()))
        radius = vote_window_radius(vis_points_m, reach, float(cyaw.abs().max()), res)
        shift = math.log(map_hw * map_hw)
        if 2 * radius + 1 < map_hw:
            idx, inside = support_window(vis_points_m.unsqueeze(0), map_hw, res, radius)  # [1, Nv, K]
            flat = idx[0] + (torch.arange(nv, device=idx.device) * nm).unsqueeze(-1)
            lp = log_p.float().reshape(b, nv * nm)[:, flat.flatten()].view(b, nv, -1)
            lp = (lp + shift).clamp(min=-10.0) * inside[0]
            side = 2 * radius + 1
            i0, j0 = crop_cell_index(vis_points_m[:, 0], vis_points_m[:, 1], map_hw, res)
            x_max = (map_hw / 2 - i0 + radius) * res  # [Nv]: each window's extent in the crop frame
            y_max = (map_hw / 2 - j0 + radius) * res
        else:
            lp = (log_p.float() + shift).clamp(min=-10.0)
            side = map_hw
            x_max = y_max = torch.full((nv,), res * map_hw / 2, device=log_p.device)
        stack = curvature_stack(lp.view(b * nv, 1, side, side))  # [B·Nv, 3, side + 4, side + 4]
        h = side + 4
        c, s = torch.cos(cyaw), torch.sin(cyaw)
        px, py = vis_points_m[:, :1], vis_points_m[:, 1:]
        rot_x, rot_y = c * px - s * py, s * px + c * py  # [Nv, Nφ]
        # continuous pixel rows / columns of the stack (edges at integers) of the pose bin's position
        row = ((x_max + 2 * res).view(nv, 1, 1) - (rot_x.unsqueeze(-1) + cx.view(1, 1, nx))) / res  # [Nv, Nφ, Nx]
        col = ((y_max + 2 * res).view(nv, 1, 1) - (rot_y.unsqueeze(-1) + cy.view(1, 1, ny))) / res  # [Nv, Nφ, Ny]
        # broadcast over the batch first, so that the full grid is computed per run, not stored
        row_b = (2.0 * row / h - 1.0).unsqueeze(0).expand(b, -1, -1, -1).unsqueeze(-1).expand(-1, -1, -1, -1, ny)
        col_b = (2.0 * col / h - 1.0).unsqueeze(0).expand(b, -1, -1, -1).unsqueeze(-2).expand(-1, -1, -1, nx, -1)
        grid = torch.stack([col_b, row_b], -1).reshape(b * nv, nyaw * nx, ny, 2)
        if debias:
            smp = F.grid_sample(stack, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
            smp = smp.view(b, nv, 3, nyaw, nx, ny)
            tr, tc = row - 0.5 - (row - 0.5).floor(), col - 0.5 - (col - 0.5).floor()
            bias_r = (0.5 * tr * (1 - tr)).view(1, nv, nyaw, nx, 1)
            bias_c = (0.5 * tc * (1 - tc)).view(1, nv, nyaw, 1, ny)
            v = smp[:, :, 0] - bias_r * smp[:, :, 1] - bias_c * smp[:, :, 2]
        else:
            v = F.grid_sample(stack[:, :1], grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        wn = weights / weights.sum(-1, keepdim=True).clamp(min=1e-6)
        return torch.matmul(wn.unsqueeze(1), v.reshape(b, nv, -1)).view(b, nyaw, nx, ny)

    def forward(
        self, votes: Tensor, cx: Tensor | None = None, cy: Tensor | None = None, cyaw: Tensor | None = None
    ) -> Tensor:
        """votes [B, Nφ, Nx, Ny] (bin centres cx [Nx], cy [Ny], cyaw [Nφ]) → joint logits [B, Nφ, Nx, Ny].

        With the search prior on, its log-density −½ Σ_d (c_d / s_d)² is added: the truth lies
        near the prior (GNSS), and where the images say little the joint falls back to it instead
        of jumping to the noisiest vote. Its widths s_d are learned, so they match the data's
        noise; the residual convolution, being equivariant, cannot learn that."""
        z = self.scale() * votes
        z = z - z.flatten(1).amax(-1).view(-1, 1, 1, 1).detach()
        out = z + self.net(z.clamp(min=-30.0).unsqueeze(1) / 10.0)[:, 0]
        if self.prior_sd is not None and cx is not None and cy is not None and cyaw is not None:
            sx, sy, syaw = (m() for m in self.prior_sd)
            out = out - 0.5 * (
                (cyaw / syaw).pow(2).view(1, -1, 1, 1)
                + (cx / sx).pow(2).view(1, 1, -1, 1)
                + (cy / sy).pow(2).view(1, 1, 1, -1)
            )
        result: Tensor = out
        return result


def _extend(centers: Tensor) -> Tensor:
    """Uniform bin centres [N] with one more centre on each side → [N + 2]."""
    step = centers[1] - centers[0] if centers.numel() > 1 else centers.new_tensor(1.0)
    return torch.cat([centers[:1] - step, centers, centers[-1:] + step])


def warped_distances(
    fv: Tensor, fm: Tensor, map_valid: Tensor, points: Tensor, resolution_m: Tensor | float
) -> tuple[Tensor, Tensor]:
    """|normalize(bilinear fm at points) − fv| per point, computed from inner products instead of the
    D sampled channels, and map_valid at the nearest cell (the exported graph's form of
    :meth:`Registration.cell_costs`; equal to it up to float rounding): fv [B, D, Nv] (unit or zero),
    fm [B, D, H, W] (unit or zero per cell), map_valid [B, 1, H, W], points [B, Nv, C, 2] (each cell's
    C candidate positions, metres in the crop frame of fm, cell ``resolution_m``) → (distances
    [B, Nv, C], inside [B, Nv, C] float).

    With w = Σ_t α_t m_t (the bilinear taps t of a point, α_t = 0 outside the grid),
    ⟨w, f⟩ = Σ_t α_t ⟨m_t, f⟩ reads four entries of the similarities of f with every map cell, and
    |w|² = Σ_{t,t'} α_t α_t' ⟨m_t, m_t'⟩ ten entries of the Gram maps of neighbouring cells; then
    |w/|w| − f|² = |w|²/n² − 2⟨w, f⟩/n + |f|² with n = max(|w|, 1e-12) (F.normalize's eps). Every tap
    is one gather at the point's index (cell-major, so no transposes), and inside is a gather at the
    rounded position (grid_sample's nearest mode: half to even, 0 outside)."""
    b, _, h, w = fm.shape
    _, nv, c, _ = points.shape
    half = resolution_m * h / 2.0
    coords = points_to_grid_coords(points, h, w, half, half, resolution_m)  # grid_sample's, align_corners=False
    ix = ((coords[..., 0] + 1) * w - 1) / 2  # continuous column, pixel centres at integers
    iy = ((coords[..., 1] + 1) * h - 1) / 2
    x0, y0 = ix.floor(), iy.floor()
    fx, fy = ix - x0, iy - y0

    def tap_weights(lo: Tensor, frac: Tensor, n: int) -> tuple[Tensor, Tensor]:
        return (1 - frac) * ((lo >= 0) & (lo <= n - 1)), frac * ((lo >= -1) & (lo <= n - 2))

    wx0, wx1 = tap_weights(x0, fx, w)
    wy0, wy1 = tap_weights(y0, fy, h)
    a00, a01, a10, a11 = wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1  # row offset, column offset
    # the taps' top-left cell on the grid padded by one zero cell a side (outside: weights 0, any index)
    hp, wp = h + 2, w + 2
    base = ((y0 + 1).clamp(0, hp - 2) * wp + (x0 + 1).clamp(0, wp - 2)).long()  # [B, Nv, C]
    flat = base.view(b, nv * c)
    mp = F.pad(fm, (1, 1, 1, 1))

    def gram(a: Tensor, bb: Tensor) -> Tensor:
        return (a * bb).sum(1)

    g0 = gram(mp, mp)  # [B, hp, wp]
    hor = F.pad(gram(mp[..., :, :-1], mp[..., :, 1:]), (0, 1))  # ⟨m[r, c], m[r, c+1]⟩
    ver = F.pad(gram(mp[..., :-1, :], mp[..., 1:, :]), (0, 0, 0, 1))  # ⟨m[r, c], m[r+1, c]⟩
    dia = F.pad(gram(mp[..., :-1, :-1], mp[..., 1:, 1:]), (0, 1, 0, 1))  # ⟨m[r, c], m[r+1, c+1]⟩
    anti = F.pad(gram(mp[..., :-1, 1:], mp[..., 1:, :-1]), (0, 1, 0, 1))  # ⟨m[r, c+1], m[r+1, c]⟩

    def shifted(m: Tensor, dr: int, dc: int) -> Tensor:  # m'[r, c] = m[r + dr, c + dc] (0 past the edge)
        return F.pad(m[..., dr:, dc:], (0, dc, 0, dr))

    def at(m: Tensor) -> Tensor:  # a [B, hp, wp] map at every point's top-left tap → [B, Nv, C]
        return torch.gather(m.flatten(1), 1, flat).view(b, nv, c)

    w2 = (
        a00 * a00 * at(g0)
        + a01 * a01 * at(shifted(g0, 0, 1))
        + a10 * a10 * at(shifted(g0, 1, 0))
        + a11 * a11 * at(shifted(g0, 1, 1))
        + 2 * a00 * a01 * at(hor)
        + 2 * a10 * a11 * at(shifted(hor, 1, 0))
        + 2 * a00 * a10 * at(ver)
        + 2 * a01 * a11 * at(shifted(ver, 0, 1))
        + 2 * a00 * a11 * at(dia)
        + 2 * a01 * a10 * at(anti)
    )  # |w|²
    sim = torch.matmul(fv.transpose(1, 2), mp.flatten(2))  # ⟨f_i, m_cell⟩ [B, Nv, hp·wp]
    wf = (
        a00 * torch.gather(sim, 2, base)
        + a01 * torch.gather(sim, 2, base + 1)
        + a10 * torch.gather(sim, 2, base + wp)
        + a11 * torch.gather(sim, 2, base + (wp + 1))
    )  # ⟨w, f⟩
    n = w2.clamp(min=0).sqrt().clamp(min=1e-12)
    f2 = fv.pow(2).sum(1).unsqueeze(-1)  # [B, Nv, 1]
    d2 = (w2 / (n * n) - 2 * wf / n + f2).clamp(min=0)
    near = ((iy.round() + 1).clamp(0, hp - 1) * wp + (ix.round() + 1).clamp(0, wp - 1)).long().view(b, nv * c)
    inside = torch.gather(F.pad(map_valid.float(), (1, 1, 1, 1)).flatten(1), 1, near).view(b, nv, c)
    return d2.add(1e-8).sqrt(), inside


def visible_first(visible: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
    """Indices [B, n] of each sample's visible cells first (n = the largest visible count, at
    least 1; the tail of a sample with fewer is filled with invisible cells, whose weight stays 0)
    and their points [B, n, 2] from ``points`` [N, 2]. In an exported graph (:func:`exporting`), whose
    shapes cannot depend on the data, every cell in order (n = N; the invisible ones weigh 0 there too)."""
    if exporting():
        order = torch.arange(visible.shape[-1], device=visible.device).expand(visible.shape[0], -1)
        return order, points[order]
    n = max(int(visible.sum(-1).max()), 1)
    order = torch.argsort((~visible).to(torch.int8), dim=-1, stable=True)[:, :n]
    return order, points[order]


def pose_l1(pred: Tensor, gt: Tensor, yaw_weight: float) -> Tensor:
    """Mean |Δx| + |Δy| + w·|Δyaw| over the batch (yaw difference wrapped; smooth L1 on x, y)."""
    dyaw = torch.atan2(torch.sin(pred[:, 2] - gt[:, 2]), torch.cos(pred[:, 2] - gt[:, 2]))
    return (
        F.smooth_l1_loss(pred[:, :2], gt[:, :2], reduction="none", beta=0.1).sum(-1) + yaw_weight * dyaw.abs()
    ).mean()


class VoteEvidence(NamedTuple):
    """What the pose decoder reads: the association on its cells (§3.2's output)."""

    log_assoc: Tensor  # [B, Na, Nm] log P of each visual association cell over the map's cells
    points_m: Tensor  # [Na, 2] the visual association cells' centres (vehicle frame)
    weights: Tensor  # [B, Na] ≥ 0: each cell's vote weight (0: not seen)
    map_hw: int  # the map association grid is map_hw × map_hw cells
    resolution_m: Tensor  # [B] the map association cells' size
    cell_m: float | None = None  # that size where it is fixed (an exported graph: :meth:`PoseDecoder.votes_export`)


class FeatureEvidence(NamedTuple):
    """What the refinement compares: the fused BEVs on their own cells."""

    fv: Tensor  # [B, D, Hv, Wv] visual BEV features
    fm: Tensor  # [B, D, Hm, Wm] map BEV features
    points_m: Tensor  # [Nv, 2] the visual cells' centres (vehicle frame)
    weights: Tensor  # [B, Nv] ≥ 0: each cell's cost weight (0: not seen)
    map_valid: Tensor  # [B, 1, Hm, Wm] float: map cells inside the store
    resolution_m: Tensor  # [B] the map cells' size
    uncertainty: Tensor | None = None  # [B, 1, Hv, Wv] U_P of the visual cells (per-cell cost weights)
    cell_m: float | None = None  # the map cells' size where it is fixed (an exported graph)


class CellAggregation(nn.Module):
    """Eq. 13's "convolutional processing of D_fused" before the 3-D convolution over candidates:
    D_fused [B, Ds, Hs·Ws, Nv] (kept per visual cell) → [B, Ds, Hs·Ws].

    Each cell's fused cost passes a per-cell 1×1 network (shared over cells and candidates; it can
    saturate the cost of a cell that matches nowhere, a robust kernel), and the cells are summed
    with weights predicted per cell from its visual feature and U_P (``ctx`` [B, D + 1, Nv]; a 1×1
    convolution, softmax-free: w = visible · exp(logit), normalized over the cells inside the map).
    Both start exactly as the identity and uniform weights, i.e. as the weighted mean of ``cost_mode="mean"``,
    and learn which cells to count (lane markings and kerbs far ahead carry the heading)."""

    def __init__(self, ctx_channels: int, hidden: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.cost_in = nn.Linear(2, hidden)  # [D_fused, U_P] of one cell at one candidate
        self.cost_out = nn.Linear(hidden, 1)
        # exactly zero: neighbouring candidates' mean costs differ by ~0.01, so even a 1e-3 init
        # perturbed the yaw read-out (slope 0.58 instead of > 0.8 on perfect features)
        nn.init.zeros_(self.cost_out.weight)
        nn.init.zeros_(self.cost_out.bias)
        self.weight_net = nn.Sequential(
            nn.Conv1d(ctx_channels, hidden, 1), nn.ReLU(inplace=True), nn.Conv1d(hidden, 1, 1)
        )
        last = self.weight_net[2]
        assert isinstance(last, nn.Conv1d)
        nn.init.zeros_(last.weight)
        if last.bias is not None:
            nn.init.zeros_(last.bias)

    def cell_weights(self, ctx: Tensor, visible_w: Tensor) -> Tensor:
        """ctx [B, D + 1, Nv], visible_w [B, Nv] ≥ 0 → per-cell weights [B, Nv] (0 where not seen)."""
        logit: Tensor = self.weight_net(ctx.float())[:, 0].clamp(-10.0, 10.0)
        return visible_w.float() * torch.exp(logit)

    def forward(self, d_fused: Tensor, inside: Tensor, weights: Tensor, u: Tensor) -> Tensor:
        """d_fused [B, Ds, C, Nv], inside [B, Ds, C, Nv] (the warped cell lies in the map), weights
        [B, Nv] (:meth:`cell_weights`), u [B, Nv] (U_P; zeros without PU) → [B, Ds, C]."""
        ds = d_fused.shape[1]
        out = []
        w_in, b_in = self.cost_in.weight, self.cost_in.bias  # [h, 2], [h]
        for k in range(ds):  # chunk over yaw candidates: B·C·Nv·hidden floats at a time
            d = d_fused[:, k]
            u_term = (u.float().unsqueeze(-1) * w_in[:, 1] + b_in).unsqueeze(1)  # [B, 1, Nv, h]
            hid = F.relu(d.unsqueeze(-1) * w_in[:, 0] + u_term)
            score = d + self.cost_out(hid)[..., 0]
            w = weights.unsqueeze(1) * inside[:, k]
            out.append((score * w).sum(-1) / w.sum(-1).clamp(min=1e-6))
        return torch.stack(out, 1)


class SceneGamma(nn.Module):
    """γ of eq. 14 predicted per sample from the scene's localization uncertainty: the three
    histograms' entropies U_d (eq. 10), each divided by log N_d (1 = uniform), → a small MLP →
    softplus. Starts near 1 (the global scalar's initial value) and varies with the input."""

    def __init__(self, hidden: int = 16) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1))
        last = self.net[2]
        assert isinstance(last, nn.Linear)
        nn.init.normal_(last.weight, std=0.1)
        nn.init.constant_(last.bias, math.log(math.e - 1.0))  # softplus⁻¹(1)

    def forward(self, entropies: Tensor, bins: Tensor) -> Tensor:
        """entropies [B, 3] (nats), bins [3] (N_x, N_y, N_φ) → γ [B] > 0."""
        gamma: Tensor = F.softplus(self.net(entropies.float() / torch.log(bins.float()))[:, 0])
        return gamma


class Registration(nn.Module):
    """§3.3 (eqs. 10–14): votes → joint pose logits → histograms → coarse pose → candidates →
    cost volume → fine pose; :meth:`forward` runs it, :meth:`loss` supervises it and
    :meth:`sigma` reads the two-stage estimate's per-DoF standard deviation."""

    cx: Tensor
    cy: Tensor
    cyaw: Tensor
    off_xy: Tensor
    off_yaw: Tensor

    def __init__(
        self,
        dim: int,
        *,
        bins_xy: int,
        bins_yaw: int,
        range_m: float,
        range_rad: float,
        hist_sigma_bins: float,
        cand_xy: int,
        cand_yaw: int,
        refine_m: float,
        refine_rad: float,
        use_refinement: bool,
        use_prior: bool,
        vote_scale_init: float = 50.0,
        cost_scale_init: float = 50.0,
        search_prior: bool = True,
        joint_sigma_bins: float | None = 0.0,
        posterior_sigma_steps: float = 0.0,
        yaw_weight_m_per_rad: float = 20.0,
        cost_mode: str = "mean",
        gamma_mode: str = "global",
        cell_hidden: int = 16,
        coarse_regressor: str = "mode_residual",
        vote_debias: bool = True,
        train_centre: str = "mixed",
        sigma_mode: str = "mixture",
    ) -> None:
        """Histograms of ``bins_xy`` × ``bins_xy`` × ``bins_yaw`` bins over ±``range_m`` / ±``range_rad``
        (targets ``hist_sigma_bins`` wide); ``cand_xy`` × ``cand_xy`` × ``cand_yaw`` candidates over
        ±``refine_m`` / ±``refine_rad`` around the coarse pose (``use_refinement``), the joint prior
        in eqs. 13–14 (``use_prior``) and the GNSS search prior in the decoder (``search_prior``).
        ``joint_sigma_bins`` / ``posterior_sigma_steps`` / ``yaw_weight_m_per_rad`` shape the
        losses (:meth:`loss`). ``cost_mode`` "per_cell" | "mean" (eq. 13 per cell, or the mean over cells
        first), ``gamma_mode`` "scene" | "global" (γ of eq. 14), ``coarse_regressor`` "mode_residual" |
        "mlp" (:meth:`coarse_pose`), ``vote_debias`` (quadratic or plain bilinear vote sampling),
        ``train_centre`` "mixed" | "coarse" (:meth:`training_centre`), ``sigma_mode`` "mixture" |
        "posterior" (:meth:`estimate`)."""
        super().__init__()
        for name, value, allowed in (
            ("cost_mode", cost_mode, ("per_cell", "mean")),
            ("gamma_mode", gamma_mode, ("scene", "global")),
            ("coarse_regressor", coarse_regressor, ("mode_residual", "mlp")),
            ("train_centre", train_centre, ("mixed", "coarse")),
            ("sigma_mode", sigma_mode, ("mixture", "posterior")),
        ):
            if value not in allowed:
                raise ValueError(f"Registration {name}={value!r}: choose one of {', '.join(allowed)}")
        self.cost_mode, self.gamma_mode, self.coarse_regressor = cost_mode, gamma_mode, coarse_regressor
        self.vote_debias, self.train_centre, self.sigma_mode = vote_debias, train_centre, sigma_mode
        self.range_m, self.range_rad = range_m, range_rad
        self.register_buffer("cx", torch.linspace(-range_m, range_m, bins_xy), persistent=False)
        self.register_buffer("cy", torch.linspace(-range_m, range_m, bins_xy), persistent=False)
        self.register_buffer("cyaw", torch.linspace(-range_rad, range_rad, bins_yaw), persistent=False)
        self.step_xy = 2 * range_m / max(bins_xy - 1, 1)
        self.step_yaw = 2 * range_rad / max(bins_yaw - 1, 1)
        self.sigma_xy = hist_sigma_bins * self.step_xy
        self.sigma_yaw = hist_sigma_bins * self.step_yaw
        # the search prior's widths start at the histogram half-range (nearly flat over the box)
        self.decoder = PoseDecoder(
            bins_yaw, scale_init=vote_scale_init, prior_init=(range_m, range_m, range_rad) if search_prior else None
        )
        nin = 2 * bins_xy + bins_yaw
        self.coarse_mlp = nn.Sequential(nn.Linear(nin, 128), nn.ReLU(inplace=True), nn.Linear(128, 3))
        # small (not zero) init: starts at the joint mode yet passes gradients to layer 0
        last = self.coarse_mlp[2]
        assert isinstance(last, nn.Linear)
        nn.init.normal_(last.weight, std=1e-3)
        nn.init.zeros_(last.bias)
        self.use_refinement, self.use_prior = use_refinement, use_prior
        self.hist_sigma_bins = hist_sigma_bins
        self.joint_sigma_bins = hist_sigma_bins if joint_sigma_bins is None else joint_sigma_bins
        self.posterior_sigma_steps, self.yaw_weight = posterior_sigma_steps, yaw_weight_m_per_rad
        self.refine_m, self.refine_rad = refine_m, refine_rad
        self.register_buffer("off_xy", torch.linspace(-refine_m, refine_m, cand_xy), persistent=False)
        self.register_buffer("off_yaw", torch.linspace(-refine_rad, refine_rad, cand_yaw), persistent=False)
        self.lam = nn.Parameter(torch.tensor(-0.1))  # λ of eq. 13 (prior lowers the cost)
        # γ of eq. 14: one scalar, or predicted from the entropies U_d
        self.gamma: PositiveScale | SceneGamma = SceneGamma() if gamma_mode == "scene" else PositiveScale(1.0)
        self.cells = CellAggregation(dim + 1, cell_hidden) if cost_mode == "per_cell" else None
        # the cost is a mean distance of unit vectors: candidates one step apart differ by ~0.01
        self.cost_scale = PositiveScale(cost_scale_init)
        # replicate padding: zero padding would let the convolution prefer the window's centre
        # (the coarse pose) whatever the costs say
        self.cost_net = nn.Sequential(
            nn.Conv3d(1, 8, 3, 1, 1, padding_mode="replicate"),
            nn.ReLU(inplace=True),
            nn.Conv3d(8, 1, 3, 1, 1, padding_mode="replicate"),
        )

    def histograms(self, joint_logits: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Joint logits [B, Nφ, Nx, Ny] → marginal distributions p_x [B, Nx], p_y, p_φ."""
        px = torch.softmax(joint_logits.logsumexp(dim=(1, 3)), -1)
        py = torch.softmax(joint_logits.logsumexp(dim=(1, 2)), -1)
        pyaw = torch.softmax(joint_logits.logsumexp(dim=(2, 3)), -1)
        return px, py, pyaw

    def joint_mode(self, joint_logits: Tensor) -> Tensor:
        """The mode of the joint pose distribution, refined by the expectation over its 3×3×3
        neighbourhood → (x, y, φ) [B, 3].

        Yaw and lateral offset trade off (1.5° at 22 m moves a cell ≈ 0.5 m sideways), so the
        joint posterior is a slanted ridge; the marginal means and the expectation over a whole
        box both fall back to the box centre (the prior). The joint mode does not.
        """
        b, _, nx, ny = joint_logits.shape
        # exact ties (flat evidence) go to the bin nearest the prior, not to index 0 (a box corner)
        d2 = (
            (self.cyaw / self.step_yaw).pow(2).view(-1, 1, 1)
            + (self.cx / self.step_xy).pow(2).view(1, -1, 1)
            + (self.cy / self.step_xy).pow(2).view(1, 1, -1)
        )
        flat = (joint_logits.detach() - 1e-6 * d2).flatten(1).argmax(-1)
        k, i, j = flat // (nx * ny), (flat // ny) % nx, flat % ny
        rel = joint_logits - joint_logits.flatten(1).amax(-1).view(-1, 1, 1, 1).detach()  # the padding stays below
        pad = F.pad(rel, (1, 1, 1, 1, 1, 1), value=-1e4)
        d = torch.arange(-1, 2, device=joint_logits.device)
        kk = (k + 1).view(b, 1, 1, 1) + d.view(1, 3, 1, 1)
        ii = (i + 1).view(b, 1, 1, 1) + d.view(1, 1, 3, 1)
        jj = (j + 1).view(b, 1, 1, 1) + d.view(1, 1, 1, 3)
        win = pad[torch.arange(b, device=pad.device).view(b, 1, 1, 1), kk, ii, jj]  # [B, 3, 3, 3]
        w = torch.softmax(win.flatten(1), -1).view(b, 3, 3, 3)
        yaw = (w.sum((2, 3)) * _extend(self.cyaw)[kk[:, :, 0, 0]]).sum(-1)
        x = (w.sum((1, 3)) * _extend(self.cx)[ii[:, 0, :, 0]]).sum(-1)
        y = (w.sum((1, 2)) * _extend(self.cy)[jj[:, 0, 0, :]]).sum(-1)
        return torch.stack([x, y, yaw], -1)

    def coarse_pose(self, joint_logits: Tensor, px: Tensor, py: Tensor, pyaw: Tensor) -> Tensor:
        """Joint mode + the MLP on [p_x, p_y, p_φ] → (x_c, y_c, φ_c) [B, 3].

        The MLP (the paper's regressor on the histograms) adds a residual of at most one bin per
        DoF: unbounded, it learnt the population's pose distribution instead of the evidence.
        ``coarse_regressor="mlp"`` is the paper's literal design: the MLP on the concatenated
        histograms regresses the pose itself (its outputs in units of the histogram half-ranges)."""
        hist = torch.cat([px, py, pyaw], -1)
        if self.coarse_regressor == "mlp":
            span = torch.tensor([self.range_m, self.range_m, self.range_rad], device=px.device, dtype=px.dtype)
            coarse: Tensor = span * self.coarse_mlp(hist)
            return coarse
        step = torch.tensor([self.step_xy, self.step_xy, self.step_yaw], device=px.device, dtype=px.dtype)
        return self.joint_mode(joint_logits) + step * torch.tanh(self.coarse_mlp(hist))

    def candidates(self, centre: Tensor) -> Tensor:
        """Candidate poses [B, Ds, Hs, Ws, 3] around ``centre`` [B, 3] (the coarse pose)."""
        yaw, x, y = torch.meshgrid(self.off_yaw, self.off_xy, self.off_xy, indexing="ij")
        off = torch.stack([x, y, yaw], -1)
        return centre.view(-1, 1, 1, 1, 3) + off.unsqueeze(0)

    def training_centre(self, coarse: Tensor, gt: Tensor) -> Tensor:
        """Where the candidates go during training: the coarse pose where it lies well inside the
        refinement window of the truth; elsewhere the truth plus a uniform offset of up to half the
        window. Early in training (and always in ``reloc``) the coarse pose is far from the truth,
        so a window around it would hold no target and the refinement would never be trained.
        ``train_centre="coarse"``: always the coarse pose, as at inference."""
        if self.train_centre == "coarse":
            return coarse.detach()
        lim = torch.tensor([self.refine_m, self.refine_m, self.refine_rad], device=coarse.device, dtype=coarse.dtype)
        off = coarse.detach() - gt
        off = torch.cat([off[:, :2], torch.atan2(torch.sin(off[:, 2:]), torch.cos(off[:, 2:]))], -1)
        far = (off.abs() > 0.75 * lim).any(-1, keepdim=True)
        jitter = (torch.rand_like(gt) * 2 - 1) * 0.5 * lim
        return torch.where(far, gt + jitter, coarse)

    def joint_prior(self, px: Tensor, py: Tensor, pyaw: Tensor, cand: Tensor) -> Tensor:
        """p_x ⊗ p_y ⊗ p_φ at the candidates, renormalized over them and scaled so that a
        uniform prior is 1 everywhere → [B, Ds, Hs, Ws]."""
        b = cand.shape[0]
        flat = cand.reshape(b, -1, 3)
        pr = (
            interp_hist(px, self.cx, flat[..., 0])
            * interp_hist(py, self.cy, flat[..., 1])
            * interp_hist(pyaw, self.cyaw, flat[..., 2])
        )
        pr = pr / pr.sum(-1, keepdim=True).clamp(min=1e-20) * pr.shape[-1]
        return pr.view(cand.shape[:-1])

    def cell_costs(
        self, fv: Tensor, fm: Tensor, vis_points_m: Tensor, map_valid: Tensor, map_resolution_m: Tensor, cand: Tensor
    ) -> tuple[Tensor, Tensor]:
        """D_cost of eq. 12 per visual cell and candidate: the L2 distance of each visual cell's
        feature to the map feature where the candidate puts it → (dist [B, Ds, Hs·Ws, Nv], inside
        [B, Ds, Hs·Ws, Nv] float: the warped cell lies inside the store).

        fv [B, D, Nv] and fm [B, D, Hm, Wm] unit-normalized; vis_points_m [Nv, 2] or [B, Nv, 2];
        map_valid [B, 1, Hm, Wm]. The warped map features are normalized again: bilinear mixing
        shortens unit vectors between cell centres, which made candidates on the map lattice (the
        prior's yaw) look closer."""
        b, ds, hs, ws, _ = cand.shape
        if exporting():  # every candidate at once, without sampling the D channels (warped_distances)
            nv = vis_points_m.shape[-2]
            pts = se2_apply(cand.reshape(b, 1, ds * hs * ws, 3), vis_points_m.view(-1, nv, 1, 2))  # [B, Nv, C, 2]
            dist, inside = warped_distances(fv.float(), fm.float(), map_valid, pts, map_resolution_m)
            return (
                dist.transpose(1, 2).reshape(b, ds, hs * ws, nv),
                inside.transpose(1, 2).reshape(b, ds, hs * ws, nv),
            )
        dists, insides = [], []
        for k in range(ds):  # chunk over yaw candidates
            c = cand[:, k].reshape(b, hs * ws, 1, 3)
            pts = se2_apply(c, vis_points_m.view(-1, 1, vis_points_m.shape[-2], 2))  # [B, Hs·Ws, Nv, 2]
            warped = F.normalize(sample_crop(fm, pts, map_resolution_m).float(), dim=1)  # [B, D, Hs·Ws, Nv]
            insides.append(sample_crop(map_valid, pts, map_resolution_m, mode="nearest")[:, 0])
            # in float32: the 1e-8 that keeps sqrt differentiable at 0 underflows in fp16
            dists.append((warped - fv.float().unsqueeze(2)).pow(2).sum(1).add(1e-8).sqrt())
        return torch.stack(dists, 1), torch.stack(insides, 1)

    def cost(
        self,
        fv: Tensor,
        fm: Tensor,
        vis_points_m: Tensor,
        weights: Tensor,
        map_valid: Tensor,
        map_resolution_m: Tensor,
        cand: Tensor,
    ) -> Tensor:
        """The weighted mean over cells of :meth:`cell_costs` (``cost_mode="mean"``) → [B, Ds, Hs, Ws];
        weights [B, Nv]."""
        b, ds, hs, ws, _ = cand.shape
        dist, inside = self.cell_costs(fv, fm, vis_points_m, map_valid, map_resolution_m, cand)
        w = weights.float().view(b, 1, 1, -1) * inside
        return ((dist * w).sum(-1) / w.sum(-1).clamp(min=1e-6)).view(b, ds, hs, ws)

    def fused_cost(
        self,
        fv: Tensor,
        fm: Tensor,
        vis_points_m: Tensor,
        weights: Tensor,
        map_valid: Tensor,
        map_resolution_m: Tensor,
        cand: Tensor,
        prior: Tensor,
        u: Tensor | None = None,
    ) -> Tensor:
        """D_fused of eq. 13, aggregated over the cells → [B, Ds, Hs, Ws] (before the 3-D convolution).

        ``per_cell``: λ·repeat(unsqueeze(P_uncert)) is added to every cell's D_cost and
        :class:`CellAggregation` reduces the cells (weights from the visual features ``fv`` and
        U_P ``u`` [B, Nv]); ``mean``: :meth:`cost` + λ·P_uncert. Without the pose prior
        (``use_prior``) λ·P_uncert is left out."""
        b, ds, hs, ws, _ = cand.shape
        if self.cells is None:
            d = self.cost(fv, fm, vis_points_m, weights, map_valid, map_resolution_m, cand)
            return d + self.lam * prior if self.use_prior else d
        dist, inside = self.cell_costs(fv, fm, vis_points_m, map_valid, map_resolution_m, cand)
        if self.use_prior:  # repeat(unsqueeze(P_uncert)): the same prior value on every cell
            dist = dist + self.lam * prior.reshape(b, ds, hs * ws, 1)
        u_cells = u.float() if u is not None else torch.zeros_like(weights, dtype=torch.float32)
        ctx = torch.cat([fv.float(), u_cells.unsqueeze(1)], 1)
        w = self.cells.cell_weights(ctx, weights)
        agg: Tensor = self.cells(dist, inside, w, u_cells)
        return agg.view(b, ds, hs, ws)

    def scene_gamma(self, px: Tensor, py: Tensor, pyaw: Tensor) -> Tensor:
        """γ [B] of eq. 14: the learned scalar for every sample, or :class:`SceneGamma` of the entropies."""
        if isinstance(self.gamma, SceneGamma):
            u = torch.stack([entropy(px), entropy(py), entropy(pyaw)], -1)
            bins = torch.tensor([px.shape[-1], py.shape[-1], pyaw.shape[-1]], device=px.device)
            gamma: Tensor = self.gamma(u, bins)
            return gamma
        scalar: Tensor = self.gamma()
        return scalar.expand(px.shape[0])

    def refine(
        self, d_fused: Tensor, prior: Tensor, cand: Tensor, gamma: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The convolutions over the candidates and eq. 14: D_fused [B, Ds, Hs, Ws] (:meth:`fused_cost`)
        → (fine pose [B, 3], posterior [B, Ds, Hs, Ws], posterior std [B, 3]); ``gamma`` [B] (None:
        the learned scalar)."""
        c = -self.cost_scale() * d_fused + self.cost_net(d_fused.unsqueeze(1))[:, 0]
        if gamma is None:
            gamma = self.gamma().expand(c.shape[0]) if isinstance(self.gamma, PositiveScale) else c.new_ones(c.shape[0])
        logits = (c + gamma.view(-1, 1, 1, 1) * prior if self.use_prior else c).float()
        b = logits.shape[0]
        post = torch.softmax(logits.reshape(b, -1), -1)
        flat = cand.reshape(b, -1, 3)
        mean = (post.unsqueeze(-1) * flat).sum(1)
        std = ((post.unsqueeze(-1) * (flat - mean.unsqueeze(1)) ** 2).sum(1)).add(1e-12).sqrt()
        return mean, post.view_as(logits), std

    def hist_moments(self, px: Tensor, py: Tensor, pyaw: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and standard deviation of the marginal histograms → ([B, 3], [B, 3])."""
        mus, sds = [], []
        for p, centers in ((px, self.cx), (py, self.cy), (pyaw, self.cyaw)):
            mu = (p * centers).sum(-1)
            mus.append(mu)
            sds.append((p * (centers - mu.unsqueeze(-1)) ** 2).sum(-1).add(1e-12).sqrt())
        return torch.stack(mus, -1), torch.stack(sds, -1)

    def mixture_sigma(
        self, fine: Tensor, post_std: Tensor, centre: Tensor, px: Tensor, py: Tensor, pyaw: Tensor
    ) -> Tensor:
        """Per-DoF σ [B, 3] of the two-stage estimate, as the standard deviation of a mixture.

        With probability ``q`` (the histogram mass inside the refinement window around
        ``centre``) the truth is in the window and the fine posterior describes it; otherwise it
        is somewhere the coarse histogram puts it. σ² = q·σ_post² + (1 − q)·σ_hist² +
        q(1 − q)·(μ_fine − μ_hist)². The posterior alone is capped by its window (±refine range),
        so it could not say "I am lost" when the coarse stage is.
        """
        mu_h, sd_h = self.hist_moments(px, py, pyaw)
        qs = []
        for d, (p, centers) in enumerate(((px, self.cx), (py, self.cy), (pyaw, self.cyaw))):
            half = (self.refine_rad if d == 2 else self.refine_m) + 0.5 * (self.step_yaw if d == 2 else self.step_xy)
            qs.append((p * ((centers - centre[:, d : d + 1]).abs() <= half)).sum(-1))
        q = torch.stack(qs, -1).clamp(0, 1)
        var = q * post_std**2 + (1 - q) * sd_h**2 + q * (1 - q) * (fine - mu_h) ** 2
        return var.add(1e-12).sqrt()

    def forward(
        self, votes: VoteEvidence, features: FeatureEvidence | None = None, gt: Tensor | None = None
    ) -> dict[str, Tensor]:
        """The pose from the association → hist_x/y [B, Nx], hist_yaw [B, Nφ], joint_logits
        [B, Nφ, Nx, Ny], pose_coarse [B, 3], stage_pose [B, 4, 3] (votes, joint, histograms, coarse;
        no gradient), and with the refinement on (``features`` given) refine_centre [B, 3],
        candidates [B, Ds, Hs, Ws, 3], cost, posterior [B, Ds, Hs, Ws], posterior_std [B, 3],
        pose_fine [B, 3]. ``gt`` [B, 3] (training only) places the candidate window
        (:meth:`training_centre`)."""
        # only the cells some camera sees vote (a front camera sees about half the BEV): the
        # others' log P is not sampled at all
        log_p = votes.log_assoc
        if exporting():  # the cells are fixed (UViLAR.forward keeps those its cameras can see): no selection
            cell_m = votes.cell_m if votes.cell_m is not None else float(votes.resolution_m[0])
            v = self.decoder.votes_export(
                log_p,
                votes.map_hw,
                cell_m,
                votes.points_m,
                votes.weights,
                self.cx,
                self.cy,
                self.cyaw,
                debias=self.vote_debias,
            )
        else:
            keep, pts = visible_first(votes.weights > 0, votes.points_m)
            v = self.decoder.votes(
                torch.gather(log_p, 1, keep.unsqueeze(-1).expand(-1, -1, log_p.shape[-1])),
                votes.map_hw,
                votes.resolution_m,
                pts,
                torch.gather(votes.weights, 1, keep),
                self.cx,
                self.cy,
                self.cyaw,
                debias=self.vote_debias,
            )
        joint = self.decoder(v, self.cx, self.cy, self.cyaw)
        px, py, pyaw = self.histograms(joint)
        coarse = self.coarse_pose(joint, px, py, pyaw)
        out = {"hist_x": px, "hist_y": py, "hist_yaw": pyaw, "joint_logits": joint, "pose_coarse": coarse}
        with torch.no_grad():  # the pose after each stage, for the diagnostics (raw votes → joint → histograms)
            mu_h, _ = self.hist_moments(px, py, pyaw)
            out["stage_pose"] = torch.stack(
                [self.joint_mode(v * 1e3), self.joint_mode(joint), mu_h, coarse.detach()], 1
            )
        if not self.use_refinement or features is None:
            return out
        centre = self.training_centre(coarse, gt) if gt is not None else coarse
        cand = self.candidates(centre)
        prior = self.joint_prior(px, py, pyaw, cand)
        f = features
        if exporting():  # fixed cells, as for the votes
            fv_keep, pts, w_keep = F.normalize(f.fv.flatten(2), dim=1), f.points_m, f.weights
            u_keep = f.uncertainty.flatten(1) if f.uncertainty is not None else None
            res_keep: Tensor | float = f.cell_m if f.cell_m is not None else f.resolution_m
        else:
            keep, pts = visible_first(f.weights > 0, f.points_m)
            fv_keep = torch.gather(
                F.normalize(f.fv.flatten(2), dim=1), 2, keep.unsqueeze(1).expand(-1, f.fv.shape[1], -1)
            )
            u_keep = torch.gather(f.uncertainty.flatten(1), 1, keep) if f.uncertainty is not None else None
            w_keep, res_keep = torch.gather(f.weights, 1, keep), f.resolution_m
        d_fused = self.fused_cost(
            fv_keep,
            F.normalize(f.fm, dim=1),
            pts,
            w_keep,
            f.map_valid,
            res_keep,  # type: ignore[arg-type]
            cand,
            prior,
            u_keep,
        )
        gamma = self.scene_gamma(px, py, pyaw)
        fine, post, std = self.refine(d_fused, prior, cand, gamma)
        out.update(
            refine_centre=centre,
            candidates=cand,
            cost=d_fused,
            pose_fine=fine,
            posterior=post,
            posterior_std=std,
            gamma=gamma,
        )
        return out

    def loss(self, output: dict[str, Tensor], gt: Tensor, weights: dict[str, float]) -> dict[str, Tensor]:
        """The registration's weighted loss terms against the true pose ``gt`` [B, 3]: ``hist``
        (the three histograms' cross-entropies, eq. 10's targets), ``joint`` (:meth:`joint_loss`),
        ``coarse`` and ``fine`` (:func:`pose_l1`), ``posterior`` (:meth:`posterior_loss`).
        ``weights`` holds one weight per term; ``joint`` and ``posterior`` are skipped at weight 0."""
        tx = gaussian_histogram_target(gt[:, 0], self.cx, self.sigma_xy)
        ty = gaussian_histogram_target(gt[:, 1], self.cy, self.sigma_xy)
        tyaw = gaussian_histogram_target(gt[:, 2], self.cyaw, self.sigma_yaw)
        ce = torch.stack(
            [
                -(t * torch.log(p.clamp(min=1e-12))).sum(-1).mean()
                for t, p in ((tx, output["hist_x"]), (ty, output["hist_y"]), (tyaw, output["hist_yaw"]))
            ]
        ).sum()
        losses = {"hist": weights["hist"] * ce}
        if (
            weights["joint"] > 0
        ):  # the joint volume itself, so the yaw–lateral ridge is supervised, not only its marginals
            losses["joint"] = weights["joint"] * self.joint_loss(output["joint_logits"], gt)
        losses["coarse"] = weights["coarse"] * pose_l1(output["pose_coarse"], gt, self.yaw_weight)
        if "pose_fine" in output:
            losses["fine"] = weights["fine"] * pose_l1(output["pose_fine"], gt, self.yaw_weight)
            if weights["posterior"] > 0:
                losses["posterior"] = weights["posterior"] * self.posterior_loss(
                    output["posterior"], output["candidates"], gt
                )
        return losses

    def joint_loss(self, joint_logits: Tensor, gt: Tensor) -> Tensor:
        """Cross-entropy of the joint pose volume [B, Nφ, Nx, Ny] against p_x ⊗ p_y ⊗ p_φ targets at the
        truth ``gt`` [B, 3]: ``joint_sigma_bins`` wide (0: the exact cell's trilinear weights, the
        negative log-likelihood of the true pose)."""
        b, sig = gt.shape[0], self.joint_sigma_bins
        tx, ty, tyaw = (
            gaussian_histogram_target(gt[:, d], centers, sig * step)
            for d, centers, step in (
                (0, self.cx, self.step_xy),
                (1, self.cy, self.step_xy),
                (2, self.cyaw, self.step_yaw),
            )
        )
        target = tyaw.view(b, -1, 1, 1) * tx.view(b, 1, -1, 1) * ty.view(b, 1, 1, -1)
        log_joint = torch.log_softmax(joint_logits.flatten(1).float(), -1)
        return -(target.flatten(1) * log_joint).sum(-1).mean()

    def posterior_loss(self, post: Tensor, cand: Tensor, gt: Tensor) -> Tensor:
        """Cross-entropy of the candidate posterior [B, Ds, Hs, Ws] (eq. 14's softmax) against a
        Gaussian at the true pose, σ = ``posterior_sigma_steps`` candidate steps per DoF (0: the
        trilinear weights of the exact cell), normalized over the candidates.

        The expectation loss alone (``fine``) passes a weak gradient while the posterior is flat
        (the softmax-weighted mean then sits near the coarse pose whatever the costs); this term
        trains the cost volume to peak at the truth, as the histogram targets train the pose
        decoder. Samples whose truth lies more than a step
        outside the candidate window carry no target (the coarse stage must bring it closer).
        """
        step = torch.stack(
            [(self.off_xy[-1] - self.off_xy[0]) / max(self.off_xy.numel() - 1, 1)] * 2
            + [(self.off_yaw[-1] - self.off_yaw[0]) / max(self.off_yaw.numel() - 1, 1)]
        )
        d = cand.detach() - gt.view(-1, 1, 1, 1, 3)
        d = torch.cat([d[..., :2], torch.atan2(torch.sin(d[..., 2:]), torch.cos(d[..., 2:]))], -1) / step
        b = post.shape[0]
        sig = self.posterior_sigma_steps
        if sig == 0:  # the exact cell: trilinear weights of the truth on its 8 neighbouring candidates
            target = (1 - d.abs()).clamp(min=0).prod(-1).reshape(b, -1)
            target = target / target.sum(-1, keepdim=True).clamp(min=1e-12)
        else:
            target = torch.softmax(-0.5 * (d / sig).pow(2).sum(-1).reshape(b, -1), -1)
        inside = (d.abs().amin(dim=(1, 2, 3)) <= 1.0).all(-1)  # nearest candidate within a step per DoF
        ce = -(target * torch.log(post.reshape(b, -1).clamp(min=1e-12))).sum(-1)
        m = inside.to(ce.dtype)
        return (ce * m).sum() / m.sum().clamp(min=1)

    def estimate(self, output: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The output's pose [B, 3] and per-DoF σ [B, 3]: the fine pose with the two-stage
        :meth:`mixture_sigma` where the refinement ran, else the coarse pose with the histograms' σ."""
        px, py, pyaw = output["hist_x"], output["hist_y"], output["hist_yaw"]
        if "pose_fine" in output:
            pose = output["pose_fine"]
            if self.sigma_mode == "posterior":
                return pose, output["posterior_std"]
            return pose, self.mixture_sigma(pose, output["posterior_std"], output["refine_centre"], px, py, pyaw)
        return output["pose_coarse"], self.hist_moments(px, py, pyaw)[1]
