"""Perceptual-uncertainty-guided association (paper §3.2, eqs. 3–9).

* :class:`PerceptualUncertainty` — road-structure prediction F and uncertainty field U_P on
  the fused visual BEV, heteroscedastic loss ``exp(-U_P)·|F − F̂|₁ + 2·U_P`` (eq. 3) against
  F̂ = the map crop resampled at the ground-truth pose onto the visual BEV grid.
* :class:`GlobalAssociation` — similarity matrix S [B, Nv, Nm] (eq. 4), concatenated with the
  tiled U_P, 1×1 conv + ReLU → S_uncert; softmax over map cells (eq. 5); cross-entropy against
  truncated-Gaussian soft targets (eqs. 6–7, :func:`soft_targets`). Memory: B·Nv·Nm floats
  per copy (a 32×32 visual × 64×64 map grid is 4.2 M per sample).
* :class:`LocalAssociation` — M anchor windows, K ground-truth point pairs each, train-only
  encoders, cosine similarity K×K and symmetric cross-entropy (eqs. 8–9).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uvilar.model.contract import exporting
from uvilar.model.layers import PositiveScale
from uvilar.model.warp import crop_cell_index, grid_cell_centers, sample_crop

NEG = -1e4  # masked logit; finite so that fp16 autocast stays finite
U_MAX = 6.0  # bound of the perceptual-uncertainty log-scale


def soft_targets(points_m: Tensor, cells_m: Tensor, sigma_m: Tensor, valid_cells: Tensor | None = None) -> Tensor:
    """Normalized truncated-Gaussian association targets G̃ (eq. 6).

    points_m [B, Nv, 2]: where each visual cell truly lies in the map frame; cells_m: the map
    cell centres, all of them [Nm, 2] or a window per visual cell [B, Nv, K, 2]; sigma_m [Nv]:
    adaptive σ_i; valid_cells [B, Nm] or [B, Nv, K] bool. Returns [B, Nv, Nm or K]:
    G = exp(−d²/2σ²) for d ≤ 3σ else 0, each row normalized to sum 1 (rows whose truncated
    support holds no valid cell stay all-zero).
    """
    cells = cells_m.view(1, 1, -1, 2) if cells_m.dim() == 2 else cells_m
    d2 = (points_m.unsqueeze(-2) - cells).pow(2).sum(-1)
    s2 = sigma_m.pow(2).view(1, -1, 1)
    g = torch.exp(-d2 / (2 * s2)) * (d2 <= 9 * s2)
    if valid_cells is not None:
        g = g * (valid_cells.unsqueeze(1) if valid_cells.dim() == 2 else valid_cells)
    return g / g.sum(-1, keepdim=True).clamp(min=1e-12)


def support_window(
    points_m: Tensor, size_px: int, resolution_m: float | Tensor, radius_px: int
) -> tuple[Tensor, Tensor]:
    """Map cells around each point: the (2r+1)² cells centred on the cell that holds it.

    points_m [B, Nv, 2] in a square crop grid of ``size_px`` cells → (flat cell indices
    [B, Nv, K] (clamped into the grid), inside [B, Nv, K] bool); ``resolution_m`` a float or
    broadcastable against points_m[..., 0] (e.g. [B, 1]). With r ≥ 3σ/res + 1 the window
    holds the whole truncated-Gaussian support, so windowed targets equal the dense ones at a
    fraction of the B·Nv·Nm memory.
    """
    i, j = crop_cell_index(points_m[..., 0], points_m[..., 1], size_px, resolution_m)
    off = torch.arange(-radius_px, radius_px + 1, device=points_m.device)
    n = off.numel()
    ii = (i[..., None, None] + off.view(-1, 1)).expand(*i.shape, n, n)
    jj = (j[..., None, None] + off.view(1, -1)).expand(*j.shape, n, n)
    inside = (ii >= 0) & (ii < size_px) & (jj >= 0) & (jj < size_px)
    idx = ii.clamp(0, size_px - 1) * size_px + jj.clamp(0, size_px - 1)
    return idx.flatten(-2), inside.flatten(-2)


def _einsum_bdi_bdj(a: Tensor, b: Tensor) -> Tensor:
    """[B, D, I] × [B, D, J] → [B, I, J] (the similarity of eq. 4)."""
    return torch.einsum("bdi,bdj->bij", a, b)


def adaptive_sigma(points_vehicle_m: Tensor, sigma_m: float, sigma_per_m: float) -> Tensor:
    """σ_i = sigma_m + sigma_per_m · range_i: far cells are less precisely placed by the view transform."""
    result: Tensor = sigma_m + sigma_per_m * points_vehicle_m.norm(dim=-1)
    return result


def association_rows(
    log_p: Tensor, visible: Tensor, points_m: Tensor, map_hw: int, cells: int = 3
) -> dict[str, Tensor]:
    """P of ``cells`` visible association cells (near → far) over the map's association grid, for
    pictures. log_p [B, Nv, Nm] with Nm = map_hw², visible [B, Hv, Wv] (or [B, Nv]) bool, points_m
    [Nv, 2] → assoc_maps [B, cells, map_hw, map_hw] and assoc_points [B, cells, 2] (vehicle frame, m)."""
    vis = visible.flatten(1)
    order = torch.argsort(points_m.norm(dim=-1))  # near → far
    picks = []
    for b in range(log_p.shape[0]):
        seen = order[vis[b, order]]
        if seen.numel() == 0:
            seen = order
        q = torch.linspace(0.15, 0.85, cells, device=seen.device)
        picks.append(seen[(q * (seen.numel() - 1)).round().long()])
    idx = torch.stack(picks)
    maps = torch.gather(log_p, 1, idx.unsqueeze(-1).expand(-1, -1, log_p.shape[-1])).exp()
    return {"assoc_maps": maps.view(-1, cells, map_hw, map_hw), "assoc_points": points_m[idx]}


class PerceptualUncertainty(nn.Module):
    def __init__(self, dim: int, map_channels: int) -> None:
        super().__init__()
        self.seg = nn.Sequential(nn.Conv2d(dim, dim, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(dim, map_channels, 1))
        self.unc = nn.Sequential(nn.Conv2d(dim, dim // 2, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(dim // 2, 1, 1))

    def forward(self, fv: Tensor) -> tuple[Tensor, Tensor]:
        """fv [B, D, Hv, Wv] → (road structure in [0, 1] [B, C, Hv, Wv], U_P [B, 1, Hv, Wv]).

        U_P is a log-scale, softly bounded to (−U_MAX, U_MAX): eq. 3 drives it to log(|F − F̂|/2),
        which diverges (and overflows exp(−U)) where the prediction becomes exact."""
        return torch.sigmoid(self.seg(fv)), U_MAX * torch.tanh(self.unc(fv) / U_MAX)

    @staticmethod
    def loss(pred: Tensor, target: Tensor, u: Tensor, mask: Tensor) -> Tensor:
        """Eq. 3, averaged over cells where ``mask`` [B, Hv, Wv]; L1 averaged over channels."""
        l1 = (pred - target).abs().mean(1)
        per_cell = torch.exp(-u[:, 0]) * l1 + 2 * u[:, 0]
        m = mask.to(per_cell.dtype)
        return (per_cell * m).sum() / m.sum().clamp(min=1)


class GlobalAssociation(nn.Module):
    """``cosine_scale`` None: the scaled dot product S = ⟨fv, fm⟩ / √D (``scaled_dot``), or eq. 4 as
    written, S = ⟨fv, fm⟩ (``scaled_dot=False``). A value: S = cos(fv, fm) · s with a
    learned temperature s initialised at it. With the dot product the logits of a 1 m association
    row spread by ≈ 0.12 (|fv| ≈ √D after the view transform's LayerNorm, |fm| ≈ 1.7): after 200
    steps P peaked at 2× the uniform and eq. 7 stayed at log Nm (8.65 vs 8.76 nats), so the
    association supervised nothing."""

    def __init__(self, use_uncertainty: bool, cosine_scale: float | None = None, scaled_dot: bool = True) -> None:
        super().__init__()
        self.use_uncertainty, self.scaled_dot = use_uncertainty, scaled_dot
        self.scale = PositiveScale(cosine_scale) if cosine_scale is not None else None
        # the "lightweight CNN" on the 2-channel [S, U_tile] matrix: a 1×1 conv + ReLU
        self.mix = nn.Conv2d(2, 1, 1) if use_uncertainty else None
        if self.mix is not None and self.mix.bias is not None:
            with torch.no_grad():
                self.mix.weight.copy_(torch.tensor([1.0, -0.1]).view(1, 2, 1, 1))
                self.mix.bias.fill_(2.0)  # keeps most similarities on the positive side of the ReLU

    def forward(self, fv: Tensor, fm: Tensor, u: Tensor | None, map_valid: Tensor) -> tuple[Tensor, Tensor]:
        """fv [B, D, Hv, Wv], fm [B, D, Hm, Wm], u [B, 1, Hv, Wv], map_valid [B, Nm] →
        (S_uncert [B, Nv, Nm], log P [B, Nv, Nm])."""
        d = fv.shape[1]
        # an exported graph: the same product as a MatMul (onnxruntime's Einsum is several times slower)
        product = (lambda a, b: torch.matmul(a.transpose(1, 2), b)) if exporting() else _einsum_bdi_bdj
        if self.scale is not None:
            s = product(F.normalize(fv.flatten(2), dim=1), F.normalize(fm.flatten(2), dim=1))
            s = s * self.scale()
        else:
            s = product(fv.flatten(2), fm.flatten(2))
            if self.scaled_dot:
                s = s / math.sqrt(d)
        if self.mix is not None and u is not None:
            # the 1×1 conv over the channel stack [S, tile(U_P)], evaluated by broadcasting so
            # that neither the tiled field nor the 2-channel stack (2·B·Nv·Nm floats) is built
            w = self.mix.weight.view(2)
            bias = self.mix.bias if self.mix.bias is not None else torch.zeros(1, device=s.device)
            s = F.relu(s * w[0] + (u.flatten(1) * w[1] + bias).unsqueeze(-1))
        if exporting():  # the same values (s > NEG always) as one Min against a [B, 1, Nm] row: onnxruntime's
            # Where over the [B, Nv, Nm] product was twice as slow (8–10 % of the exported U-ViLAR's time)
            cap = torch.where(map_valid, torch.full_like(map_valid, float("inf"), dtype=s.dtype), NEG)
            logits = torch.minimum(s, cap.unsqueeze(1))
        else:
            logits = s.masked_fill(~map_valid.unsqueeze(1), NEG)
        return s, torch.log_softmax(logits.float(), dim=-1)

    @staticmethod
    def loss(log_p: Tensor, target: Tensor, row_valid: Tensor) -> Tensor:
        """Eq. 7, averaged over visual cells with a target (row_valid [B, Nv])."""
        ce = -(target * log_p).sum(-1)
        m = row_valid.to(ce.dtype)
        return (ce * m).sum() / m.sum().clamp(min=1)

    @staticmethod
    def loss_at_truth(
        log_p: Tensor,
        gt_points_m: Tensor,
        map_hw: int,
        cell_m: float,
        sigma_m: Tensor,
        row_valid: Tensor,
        map_valid: Tensor,
    ) -> Tensor:
        """Eq. 7 against eq. 6's targets at the truth, on each visual cell's support window.

        log_p [B, Nv, Nm] on a map grid of ``map_hw`` × ``map_hw`` cells of ``cell_m``;
        gt_points_m [B, Nv, 2]: where each visual cell truly lies in the crop frame; sigma_m [Nv]
        (eq. 6's adaptive σ); row_valid [B, Nv] and map_valid [B, Nm] bool. The targets are zero
        beyond 3σ, so only the (2r + 1)² cells of :func:`support_window` are evaluated (the same
        loss as over all Nm cells, at a fraction of the memory)."""
        half = map_hw * cell_m / 2
        cells = grid_cell_centers(map_hw, map_hw, half, half, cell_m).to(log_p.device).view(-1, 2)
        radius = math.ceil(3 * float(sigma_m.max()) / cell_m) + 1
        idx, inside = support_window(gt_points_m, map_hw, cell_m, radius)
        ok = inside & torch.gather(map_valid, 1, idx.flatten(1)).view_as(idx)
        g = soft_targets(gt_points_m, cells[idx], sigma_m, ok)
        return GlobalAssociation.loss(torch.gather(log_p, 2, idx), g, row_valid & (g.sum(-1) > 0))


class LocalAssociation(nn.Module):
    """Train-only encoders and the contrastive loss over anchor windows (eqs. 8–9)."""

    def __init__(
        self, dim: int, out_dim: int, anchors_per_side: int, window_px: int, points: int, temperature: float
    ) -> None:
        super().__init__()
        self.enc_v = nn.Sequential(nn.Conv2d(dim, dim, 1), nn.ReLU(inplace=True), nn.Conv2d(dim, out_dim, 1))
        self.enc_m = nn.Sequential(nn.Conv2d(dim, dim, 1), nn.ReLU(inplace=True), nn.Conv2d(dim, out_dim, 1))
        self.anchors_per_side, self.window_px, self.points = anchors_per_side, window_px, points
        self.temperature = temperature

    def sample_indices(self, height: int, width: int, device: torch.device) -> Tensor:
        """K cell indices in each of M = anchors² windows centred on a uniform anchor grid → [M, K]."""
        a, w = self.anchors_per_side, min(self.window_px, height, width)
        ci = ((torch.arange(a, device=device) + 0.5) * height / a).long()
        cj = ((torch.arange(a, device=device) + 0.5) * width / a).long()
        i0 = (ci - w // 2).clamp(0, height - w)
        j0 = (cj - w // 2).clamp(0, width - w)
        # K distinct cells per window (drawn without replacement: a repeated cell would be its own
        # negative in the K×K contrastive matrix)
        k = min(self.points, w * w)
        flat = torch.rand(a, a, w * w, device=device).argsort(-1)[..., :k]
        di, dj = flat // w, flat % w
        rows = i0.view(a, 1, 1) + di
        cols = j0.view(1, a, 1) + dj
        return (rows * width + cols).view(a * a, k)

    def loss(self, fv: Tensor, fm: Tensor, gt_points_m: Tensor, valid: Tensor, map_resolution_m: Tensor) -> Tensor:
        """fv [B, D, Hv, Wv] / fm [B, D, Hm, Wm]: pre-fusion BEV features; gt_points_m [B, Nv, 2]:
        each visual cell's true position in the map crop frame; valid [B, Nv]: visible and inside
        the map; ``map_resolution_m``: the resolution of ``fm`` (the BEV's, not the crop's).
        Returns the mean symmetric cross-entropy over valid points."""
        b, _, h, w = fv.shape
        idx = self.sample_indices(h, w, fv.device)  # [M, K]
        m, k = idx.shape
        ev = self.enc_v(fv).flatten(2)  # [B, E, Nv]
        vis = ev[:, :, idx.flatten()].view(b, -1, m, k)
        pts = gt_points_m[:, idx.flatten()].view(b, m, k, 2)
        em = sample_crop(self.enc_m(fm), pts, map_resolution_m)  # [B, E, M, K]
        sim = torch.einsum("bemi,bemj->bmij", F.normalize(vis, dim=1), F.normalize(em, dim=1)) / self.temperature
        ok = valid[:, idx.flatten()].view(b, m, k)
        pair = ok.unsqueeze(-1) & ok.unsqueeze(-2)
        sim = sim.masked_fill(~pair, NEG)
        diag = torch.arange(k, device=fv.device)
        ce_rows = -torch.log_softmax(sim, -1)[..., diag, diag]
        ce_cols = -torch.log_softmax(sim, -2)[..., diag, diag]
        mask = ok.to(sim.dtype)
        return 0.5 * ((ce_rows + ce_cols) * mask).sum() / mask.sum().clamp(min=1)
