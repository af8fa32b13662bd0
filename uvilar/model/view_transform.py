"""Image features → visual BEV grid, BEVFormer-style spatial cross-attention in pure PyTorch.

Each BEV cell owns a learned query. Its pillar of 3D reference points (the cell centre at
``pillar_heights_m``) is projected into every valid camera with the sample's own intrinsics
and ``cam_to_vehicle``; around each projection the query predicts ``points_per_pillar``
learned offsets and attention weights, image features are sampled there with
``F.grid_sample`` (the deformable sampling, no custom op) and averaged over the cameras that
see the cell. Cost: B·N·(H_bev·W_bev)·(Z·P)·D samples per layer.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uvilar.model.contract import exporting
from uvilar.model.warp import grid_cell_centers


def rigid_inverse(t: Tensor) -> Tensor:
    """Inverse of rigid transforms [..., 4, 4] ([R | t] → [Rᵀ | −Rᵀt]); the exported graph's stand-in
    for ``torch.linalg.inv`` (ONNX has no matrix inverse), equal to it up to float rounding."""
    rot_t = t[..., :3, :3].transpose(-1, -2)
    trans = -(rot_t @ t[..., :3, 3:])
    top = torch.cat([rot_t, trans], -1)
    bottom = torch.zeros_like(t[..., 3:, :])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], -2)


class SpatialCrossAttention(nn.Module):
    def __init__(self, dim: int, num_heights: int, points_per_pillar: int, offset_scale: float) -> None:
        super().__init__()
        self.num_heights, self.points = num_heights, points_per_pillar
        self.offset_scale = offset_scale
        self.offsets = nn.Linear(dim, num_heights * points_per_pillar * 2)
        self.weights = nn.Linear(dim, num_heights * points_per_pillar)
        self.out = nn.Linear(dim, dim)
        nn.init.zeros_(self.offsets.weight)
        # start the offsets spread around the reference point, like BEVFormer's init
        with torch.no_grad():
            ang = torch.linspace(0, 2 * torch.pi, points_per_pillar + 1)[:-1]
            ring = torch.stack([ang.cos(), ang.sin()], -1) * 0.5
            self.offsets.bias.copy_(ring.repeat(num_heights, 1).flatten())

    def forward(self, query: Tensor, values: Tensor, ref_norm: Tensor, ref_valid: Tensor) -> Tensor:
        """query [B, Q, D]; values [B, N, D, h, w]; ref_norm [B, N, Q, Z, 2] grid_sample coords;
        ref_valid [B, N, Q, Z] → [B, Q, D]."""
        b, n, d, h, w = values.shape
        q, z, p = query.shape[1], self.num_heights, self.points
        off = torch.tanh(self.offsets(query)).view(b, 1, q, z, p, 2) * self.offset_scale
        locs = ref_norm.unsqueeze(4) + off  # [B, N, Q, Z, P, 2]
        attn = self.weights(query).view(b, 1, q, z * p)
        mask = ref_valid.unsqueeze(-1).expand(b, n, q, z, p).reshape(b, n, q, z * p)
        # finite mask + explicit zeroing: an all-masked row must not give NaN gradients
        attn = torch.softmax(attn.expand(b, n, q, z * p).masked_fill(~mask, -1e4), dim=-1) * mask
        sampled = F.grid_sample(
            values.reshape(b * n, d, h, w),
            locs.reshape(b * n, q, z * p, 2).to(values.dtype),
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        ).view(b, n, d, q, z * p)
        per_cam = torch.einsum("bndqk,bnqk->bnqd", sampled, attn.to(sampled.dtype))
        hits = mask.any(-1)  # [B, N, Q]
        count = hits.sum(1).clamp(min=1).unsqueeze(-1).to(per_cam.dtype)
        result: Tensor = self.out(per_cam.sum(1) / count)
        return result


class ViewTransform(nn.Module):
    """Visual BEV grid of ``height × width`` cells at ``resolution_m``, row 0 at ``x_max_m``."""

    def __init__(
        self,
        dim: int,
        height: int,
        width: int,
        x_max_m: float,
        y_max_m: float,
        resolution_m: float,
        pillar_heights_m: tuple[float, ...],
        points_per_pillar: int,
        num_layers: int,
        offset_scale: float,
        use_offsets: bool = True,
    ) -> None:
        super().__init__()
        self.height, self.width = height, width
        centers = grid_cell_centers(height, width, x_max_m, y_max_m, resolution_m)
        z = torch.tensor(pillar_heights_m, dtype=torch.float32)
        ref = torch.cat(
            [
                centers.unsqueeze(2).expand(height, width, len(z), 2),
                z.view(1, 1, -1, 1).expand(height, width, len(z), 1),
            ],
            dim=-1,
        )
        self.register_buffer("ref_points", ref.reshape(height * width, len(z), 3), persistent=False)
        span = max(abs(x_max_m), abs(y_max_m), resolution_m)
        self.register_buffer("pos_xy", centers.reshape(-1, 2) / span, persistent=False)
        self.query = nn.Parameter(torch.randn(height * width, dim) * 0.02)
        self.pos = nn.Linear(2, dim)
        self.value = nn.Conv2d(dim, dim, 1)
        self.layers = nn.ModuleList(
            [
                SpatialCrossAttention(dim, len(z), points_per_pillar, offset_scale if use_offsets else 0.0)
                for _ in range(num_layers)
            ]
        )
        self.norms = nn.ModuleList([nn.LayerNorm(dim) for _ in range(2 * num_layers)])
        self.ffns = nn.ModuleList(
            [
                nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(inplace=True), nn.Linear(2 * dim, dim))
                for _ in range(num_layers)
            ]
        )

    def project(
        self, intrinsics: Tensor, cam_to_vehicle: Tensor, camera_valid: Tensor, image_hw: tuple[int, int]
    ) -> tuple[Tensor, Tensor]:
        """Reference points → grid_sample coords [B, N, Q, Z, 2] and validity [B, N, Q, Z]."""
        c2v = cam_to_vehicle.float()
        vehicle_to_cam = rigid_inverse(c2v) if exporting() else torch.linalg.inv(c2v)
        pts = self.ref_points  # [Q, Z, 3]
        cam = torch.einsum("bnij,qzj->bnqzi", vehicle_to_cam[..., :3, :3], pts) + vehicle_to_cam[..., None, None, :3, 3]
        depth = cam[..., 2]
        pix = torch.einsum("bnij,bnqzj->bnqzi", intrinsics.float(), cam)
        uv = pix[..., :2] / depth.clamp(min=1e-3).unsqueeze(-1)
        h, w = image_hw
        # OpenCV intrinsics put pixel centres at integers; grid_sample(align_corners=False) at +0.5
        norm = torch.stack([2 * (uv[..., 0] + 0.5) / w - 1, 2 * (uv[..., 1] + 0.5) / h - 1], dim=-1)
        valid = (depth > 0.1) & (norm.abs() <= 1).all(-1) & camera_valid[:, :, None, None]
        return norm, valid

    def forward(
        self,
        feats: Tensor,
        intrinsics: Tensor,
        cam_to_vehicle: Tensor,
        camera_valid: Tensor,
        image_hw: tuple[int, int],
    ) -> tuple[Tensor, Tensor]:
        """feats [B, N, D, h, w] → (BEV features [B, D, H, W], visible [B, H, W] bool)."""
        b, n, d, fh, fw = feats.shape
        ref_norm, ref_valid = self.project(intrinsics, cam_to_vehicle, camera_valid, image_hw)
        values = self.value(feats.reshape(b * n, d, fh, fw)).view(b, n, d, fh, fw)
        q = (self.query + self.pos(self.pos_xy)).unsqueeze(0).expand(b, -1, -1)
        for k, (layer, ffn) in enumerate(zip(self.layers, self.ffns, strict=True)):
            q = self.norms[2 * k](q + layer(q, values, ref_norm, ref_valid))
            q = self.norms[2 * k + 1](q + ffn(q))
        visible = ref_valid.any(-1).any(1).view(b, self.height, self.width)
        return q.transpose(1, 2).reshape(b, d, self.height, self.width), visible
