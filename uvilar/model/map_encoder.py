"""Map encoder: a U-Net over the multi-channel map crop, output at the BEV resolution.

The crop arrives at the store's resolution (e.g. 0.25 m/px); the encoder runs
``levels`` stride-2 stages and decodes back (with skips) only down to the level nearest
the BEV resolution, so thin classes (lane lines) are seen at full resolution but the
features cost only (S·res_map / res_bev)² cells downstream.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uvilar.errors import UvilarError


def conv_block(in_ch: int, out_ch: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False),
        nn.BatchNorm2d(out_ch),
        nn.ReLU(inplace=True),
        nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False),
        nn.BatchNorm2d(out_ch),
        nn.ReLU(inplace=True),
    )


class MapEncoder(nn.Module):
    """U-Net: ``levels`` encoder stages; decodes (with skips) up to ``out_level`` = log2(res_bev / res_map)."""

    def __init__(self, in_channels: int, dim: int, width: int, levels: int, out_level: int) -> None:
        super().__init__()
        if not 0 <= out_level < levels:
            raise UvilarError(
                f"BEV/map resolution ratio 2^{out_level} needs map_levels ≥ {out_level + 1}, got {levels}; "
                "raise map_levels or choose a finer bev_resolution_m"
            )
        chans = [min(width * 2**k, 4 * dim) for k in range(levels)]
        self.down = nn.ModuleList(
            [conv_block(in_channels, chans[0])]
            + [conv_block(chans[k - 1], chans[k], stride=2) for k in range(1, levels)]
        )
        # up[k] fuses level k+1 into level k, for k = levels-2 … out_level
        self.up = nn.ModuleDict(
            {str(k): conv_block(chans[k + 1] + chans[k], chans[k]) for k in range(out_level, levels - 1)}
        )
        self.head = nn.Conv2d(chans[out_level], dim, 1)
        self.levels, self.out_level = levels, out_level

    @staticmethod
    def level_for(map_resolution_m: float, bev_resolution_m: float) -> int:
        """Decoder level whose stride best matches the BEV resolution."""
        return max(0, round(math.log2(bev_resolution_m / map_resolution_m)))

    def forward(self, crop: Tensor, out_size: int) -> Tensor:
        """crop [B, C, S, S] → features [B, dim, out_size, out_size] (out_size = S·res_map/res_bev)."""
        skips = []
        x = crop
        for block in self.down:
            x = block(x)
            skips.append(x)
        for k in range(self.levels - 2, self.out_level - 1, -1):
            x = F.interpolate(x, size=skips[k].shape[-2:], mode="bilinear", align_corners=False)
            x = self.up[str(k)](torch.cat([x, skips[k]], dim=1))
        x = self.head(x)
        if x.shape[-1] != out_size:  # non-power-of-two ratios: resample to the exact BEV grid
            x = (
                F.adaptive_avg_pool2d(x, out_size)
                if x.shape[-1] > out_size
                else F.interpolate(x, size=(out_size, out_size), mode="bilinear", align_corners=False)
            )
        return x
