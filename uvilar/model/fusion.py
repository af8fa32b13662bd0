"""Cross-modal fusion by alternating self- and cross-attention (paper eqs. 1–2).

    F'_v = CA(SA(F_v), SA(F_m))        F'_m = CA(SA(F_m), SA(F_v))

Attention over all BEV cells is quadratic: a 64×64 map grid alone is 16.8 M scores per
head. Keys and values are therefore average-pooled by ``kv_stride`` (spatial-reduction
attention): memory scales as (H·W)² / kv_stride² per head; queries stay at full resolution.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def sine_embedding(xy: Tensor, dim: int) -> Tensor:
    """Metric positions [..., 2] (normalized to ~[-1, 1]) → sinusoidal embedding [..., dim]."""
    n = dim // 4
    freq = torch.exp(torch.arange(n, dtype=xy.dtype, device=xy.device) * (math.log(100.0) / max(n, 1)))
    ang = xy.unsqueeze(-1) * freq * math.pi  # [..., 2, n]
    emb = torch.cat([ang.sin(), ang.cos()], dim=-1).flatten(-2)
    return F.pad(emb, (0, dim - emb.shape[-1]))


class Attention(nn.Module):
    """Pre-norm multi-head attention + FFN with pooled keys/values."""

    def __init__(self, dim: int, heads: int, kv_stride: int) -> None:
        super().__init__()
        self.kv_stride = kv_stride
        self.norm_q, self.norm_kv, self.norm_ff = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(inplace=True), nn.Linear(2 * dim, dim))

    def forward(self, x: Tensor, x_pos: Tensor, ctx: Tensor, ctx_pos: Tensor) -> Tensor:
        """x [B, D, H, W] (queries), ctx [B, D, h, w] (keys/values), pos like them → [B, D, H, W]."""
        b, d, h, w = x.shape
        if self.kv_stride > 1:
            ctx = F.avg_pool2d(ctx, self.kv_stride, ceil_mode=True)
            ctx_pos = F.avg_pool2d(ctx_pos, self.kv_stride, ceil_mode=True)
        q = x.flatten(2).transpose(1, 2)
        kv = ctx.flatten(2).transpose(1, 2)
        qn = self.norm_q(q) + x_pos.flatten(2).transpose(1, 2)
        kvn = self.norm_kv(kv) + ctx_pos.flatten(2).transpose(1, 2)
        q = q + self.attn(qn, kvn, self.norm_kv(kv), need_weights=False)[0]
        q = q + self.ffn(self.norm_ff(q))
        result: Tensor = q.transpose(1, 2).reshape(b, d, h, w)
        return result


class CrossModalFusion(nn.Module):
    """Alternating self- and cross-attention between the visual and the map BEV.

    Positions enter the self-attention only. Visual cells (vehicle frame) and map cells (crop
    frame) share metric coordinates that coincide at the prior pose, so with positions in the
    cross-attention a visual cell can find "the map cell where I would be if the prior were
    right" and copy it: the association then rewards the prior, and the camera barely matters
    (measured: lateral MAE 0.51 m with images vs 0.58 m with grey images). Without them the
    cross-attention exchanges content (what kind of place this is), not the prior's alignment.
    ``cross_positions=True`` restores positions in the cross-attention (for comparison).

    The map side has no positions at all by default (``map_positions=False``): positions in the
    map's self-attention put "where in the crop am I" into the map features, the crop is centred
    at the prior, and the content-only cross-attention could still match a visual cell's
    vehicle-frame position with the map cell at that position under the prior — the same shortcut
    one step removed. Without them the map side is permutation-equivariant: the fused features
    depend on what the map shows, not on where the prior put it (the map encoder's convolutions
    give each cell its local context). The visual side keeps its positions: a cell's range and
    bearing in the vehicle frame are what the camera knows.
    """

    def __init__(
        self,
        dim: int,
        heads: int,
        layers: int,
        kv_stride: int,
        cross_positions: bool = False,
        map_positions: bool = False,
    ) -> None:
        super().__init__()
        self.dim = dim
        self.cross_positions = cross_positions
        self.map_positions = map_positions
        # per layer: SA over visual, SA over map, CA visual→map, CA map→visual
        self.blocks = nn.ModuleList([Attention(dim, heads, kv_stride) for _ in range(4 * layers)])

    def forward(self, fv: Tensor, pos_v: Tensor, fm: Tensor, pos_m: Tensor) -> tuple[Tensor, Tensor]:
        """fv [B, D, Hv, Wv], fm [B, D, Hm, Wm]; pos_* metric positions [H, W, 2] (normalized)."""
        ev = sine_embedding(pos_v, self.dim).permute(2, 0, 1).unsqueeze(0).expand(fv.shape[0], -1, -1, -1)
        em = sine_embedding(pos_m, self.dim).permute(2, 0, 1).unsqueeze(0).expand(fm.shape[0], -1, -1, -1)
        if not self.map_positions:
            em = torch.zeros_like(em)
        for k in range(0, len(self.blocks), 4):
            sa_v, sa_m, ca_v, ca_m = self.blocks[k : k + 4]
            sv = sa_v(fv, ev, fv, ev)
            sm = sa_m(fm, em, fm, em)
            if self.cross_positions:
                fv, fm = ca_v(sv, ev, sm, em), ca_m(sm, em, sv, ev)
            else:
                zv, zm = torch.zeros_like(ev), torch.zeros_like(em)
                fv, fm = ca_v(sv, zv, sm, zm), ca_m(sm, zm, sv, zv)
        return fv, fm

    def pooled(self, fv: Tensor, pos_v: Tensor, fm: Tensor, pos_m: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """The fusion on cells of k × k BEV cells: both BEVs average-pooled by ``k``, fused, and the
        update added back at full resolution (attention cost ∝ cells², k⁴ less than at k = 1).
        ``pos_*`` are the pooled cells' positions; k = 1 is :meth:`forward`."""
        if k == 1:
            fused: tuple[Tensor, Tensor] = self(fv, pos_v, fm, pos_m)
            return fused
        fv_k, fm_k = F.avg_pool2d(fv, k), F.avg_pool2d(fm, k)
        fv_f, fm_f = self(fv_k, pos_v, fm_k, pos_m)
        return (
            fv + F.interpolate(fv_f - fv_k, scale_factor=k, mode="nearest"),
            fm + F.interpolate(fm_f - fm_k, scale_factor=k, mode="nearest"),
        )
