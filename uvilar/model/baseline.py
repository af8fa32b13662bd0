"""The comparison baseline: OrienterNet-style exhaustive template matching.

Visual BEV features (the same front end as U-ViLAR, :mod:`uvilar.model.frontend`, so that the
comparison isolates the matching) and a per-cell confidence form a template that is rotated to each of
``num_rotations`` yaws over ±``yaw_range_deg`` and correlated (FFT) with the map features at
every translation of the crop → a score volume [B, R, Hm, Wm], log-softmax over all of it,
trained by the negative log-likelihood of the ground-truth cell (OrienterNet, Sarlin et al.
2023). Cost: B·R·D FFTs of (Hm + T)² with T the template side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uvilar.batch import Batch
from uvilar.errors import UvilarError
from uvilar.model.contract import ModelConfig, Prediction, exporting
from uvilar.model.frontend import BEVConfig, BEVModel
from uvilar.model.layers import PositiveScale
from uvilar.model.registration import entropy
from uvilar.model.warp import crop_cell_index, grid_cell_centers, warp_to_grid


def _dft_matrices(p: int, n: int, k: int, sign: float, rows: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """cos / sin of sign·2π·f·x/p: [k, n] for frequencies f < k and positions x < n (``rows`` [k]:
    these frequencies' indices instead of 0 … k−1; used for the positions of the inverse)."""
    f = torch.arange(k, dtype=torch.float64) if rows is None else rows.double()
    ang = sign * 2 * math.pi * f.view(-1, 1) * torch.arange(n, dtype=torch.float64).view(1, -1) / p
    return ang.cos().float(), ang.sin().float()


def dft_correlation(fm: Tensor, tmpl: Tensor, p: int, half_px: int) -> Tensor:
    """:meth:`TemplateMatching.score_volume`'s FFT correlation as products with DFT matrices (real
    arithmetic only, for an exported graph): fm [B, D, Hm, Hm], tmpl [B, R, D, T, T] → [B, R, Hm, Hm],
    equal to the FFT's up to float rounding. The spectra are p × (p // 2 + 1) (real input: the other
    half is the conjugate), and the inverse is evaluated only at the Hm × Hm lags the volume keeps."""
    hm, t = fm.shape[-1], tmpl.shape[-1]
    k2 = p // 2 + 1

    def spectrum(x: Tensor, n: int) -> tuple[Tensor, Tensor]:  # real x [..., n, n] → (re, im) [..., p, k2]
        cr, sr = _dft_matrices(p, n, p, -1.0)
        cc, sc = _dft_matrices(p, n, k2, -1.0)
        cr, sr, cc, sc = (m.to(x.device) for m in (cr, sr, cc, sc))
        yr, yi = cr @ x, sr @ x  # rows: [..., p, n]
        return yr @ cc.T - yi @ sc.T, yr @ sc.T + yi @ cc.T

    mr, mi = spectrum(fm, hm)  # [B, D, p, k2]
    tr, ti = spectrum(tmpl, t)  # [B, R, D, p, k2]
    gr = torch.einsum("brdij,bdij->brij", tr, mr) + torch.einsum("brdij,bdij->brij", ti, mi)  # conj(T̂)·M̂, Σ_d
    gi = torch.einsum("brdij,bdij->brij", tr, mi) - torch.einsum("brdij,bdij->brij", ti, mr)
    lags = (torch.arange(hm) - half_px) % p  # score(t) = corr[t − half_px] (circular index)
    er, ei = _dft_matrices(p, p, hm, 1.0, rows=lags)  # [Hm, p]
    er2, ei2 = er[:, :k2], ei[:, :k2]
    w = torch.full((k2,), 2.0)  # the conjugate half counts twice, but for the frequencies 0 and p/2
    w[0] = 1.0
    if p % 2 == 0:
        w[-1] = 1.0
    er, ei, er2, ei2, w = (m.to(fm.device) for m in (er, ei, er2, ei2, w))
    wr, wi = er @ gr - ei @ gi, er @ gi + ei @ gr  # rows back to lags: [B, R, Hm, k2]
    return (wr @ (er2 * w).T - wi @ (ei2 * w).T) / (p * p)


@dataclass(frozen=True)
class TemplateMatchingConfig(BEVConfig):
    """The baseline's settings: the front end's (:class:`~uvilar.model.frontend.BEVConfig`, with
    fewer feature channels) and the rotations of the template."""

    dim: int = 32  # matching feature channels
    num_rotations: int = 17  # score-volume memory and FFT cost ∝ num_rotations
    yaw_range_deg: float = 8.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_rotations < 1:
            raise UvilarError(f"TemplateMatchingConfig.num_rotations = {self.num_rotations}: must be ≥ 1")
        if not self.yaw_range_deg >= 0:
            raise UvilarError(f"TemplateMatchingConfig.yaw_range_deg = {self.yaw_range_deg}: must be ≥ 0")


class TemplateMatching(BEVModel):
    config_class = TemplateMatchingConfig
    export_inputs = (
        "images",
        "intrinsics",
        "cam_to_vehicle",
        "camera_valid",
        "map",
        "map_valid",
        "map_resolution_m",
        "search_radius_m",
    )
    config: TemplateMatchingConfig
    confidence: nn.Conv2d  # the template's per-cell weight (the front end's confidence head)
    template_points: Tensor  # [T, T, 2] offsets from the vehicle (m, map axes)
    yaws: Tensor  # [R] template rotations (rad)

    def __init__(self, config: ModelConfig) -> None:
        if not isinstance(config, TemplateMatchingConfig):
            raise UvilarError(f"TemplateMatching needs a TemplateMatchingConfig, got {type(config).__name__}")
        super().__init__(config, confidence=True)
        c = config
        (x0, x1), (y0, y1), r = c.bev_x_range_m, c.bev_y_range_m, c.bev_resolution_m
        self.x_max, self.y_max = x1, y1
        reach = max(math.hypot(a, b) for a in (x0, x1) for b in (y0, y1))
        self.half_px = math.ceil(reach / r)
        t = 2 * self.half_px + 1
        # template cell (a, b) is the offset (a − half_px, b − half_px) px from the vehicle's cell, in the
        # map's heading-up axes: row ↓ = −x, column → = −y
        offsets = grid_cell_centers(t, t, (self.half_px + 0.5) * r, (self.half_px + 0.5) * r, r)
        self.register_buffer("template_points", offsets, persistent=False)
        self.register_buffer(
            "yaws",
            torch.linspace(-math.radians(c.yaw_range_deg), math.radians(c.yaw_range_deg), c.num_rotations),
            persistent=False,
        )
        self.temperature = PositiveScale(20.0)  # learnable in log space, as U-ViLAR's temperatures

    def templates(self, fv: Tensor) -> Tensor:
        """fv [B, D, Hv, Wv] → rotated templates [B, R, D, T, T] (visual frame rotated by each yaw)."""
        b, r = fv.shape[0], self.yaws.numel()
        pts = self.template_points.unsqueeze(0).expand(b * r, -1, -1, -1)
        pose = torch.stack([torch.zeros_like(self.yaws), torch.zeros_like(self.yaws), self.yaws], -1)
        pose = pose.unsqueeze(0).expand(b, -1, -1).reshape(b * r, 1, 1, 3)
        src = fv.unsqueeze(1).expand(-1, r, -1, -1, -1).flatten(0, 1)
        warped = warp_to_grid(src, self.x_max, self.y_max, self.config.bev_resolution_m, pts, pose)
        return warped.view(b, r, *warped.shape[1:])

    def score_volume(self, fv: Tensor, fm: Tensor) -> Tensor:
        """Correlation of the rotated visual template with the map at every cell (FFT).

        fv [B, D, Hv, Wv] (visual BEV), fm [B, D, Hm, Wm] (map BEV) → [B, R, Hm, Wm]: entry
        (k, i, j) scores the vehicle at map cell (i, j)'s centre with yaw ``yaws[k]``.
        """
        hm = fm.shape[-1]
        tmpl = self.templates(fv)  # [B, R, D, T, T]
        p = hm + tmpl.shape[-1]  # zero padding ≥ Hm + T − 1: no circular wrap-around
        if exporting():  # ONNX has no complex tensors: the same correlation as real DFT matrix products
            return dft_correlation(fm.float(), tmpl.float(), p, self.half_px)
        fm_f = torch.fft.rfft2(fm.float(), s=(p, p))  # [B, D, P, P/2+1]
        tm_f = torch.fft.rfft2(tmpl.float(), s=(p, p))
        corr = torch.fft.irfft2((tm_f.conj() * fm_f.unsqueeze(1)).sum(2), s=(p, p))  # [B, R, P, P]
        # score(t) = Σ_a T[a] M[t + a − half_px] = corr[t − half_px] (circular index)
        return torch.roll(corr, shifts=(self.half_px, self.half_px), dims=(-2, -1))[..., :hm, :hm]

    def forward(self, batch: Batch) -> dict[str, Tensor]:
        """→ log_scores [B, R, Hm, Wm] (log-probabilities over rotations × map cells), visible."""
        fv, visible = self.visual_bev(batch)
        b = fv.shape[0]
        hm, _ = self.map_grid(batch)
        conf = torch.sigmoid(self.confidence(fv)) * visible.unsqueeze(1)
        fv = F.normalize(fv, dim=1) * conf
        fm = F.normalize(self.map_bev(batch, hm), dim=1)
        scores = self.score_volume(fv, fm)
        norm = conf.flatten(1).sum(-1).clamp(min=1).view(b, 1, 1, 1)
        scores = self.temperature() * scores / norm
        map_valid = self.map_valid_bev(batch, hm)
        # search only the prior's region (as OrienterNet does with its prior), not the whole crop;
        # a small margin covers offsets drawn along the true heading but expressed in the prior's
        cells = self._cell_poses(hm, scores.device)
        reach = batch["search_radius_m"].to(scores.device).float().view(b, 1, 1) * 1.05 + self.config.bev_resolution_m
        in_region = (cells[..., 0].abs() <= reach) & (cells[..., 1].abs() <= reach)
        scores = scores.masked_fill(~(map_valid & in_region.unsqueeze(1)), -1e4)
        log_scores = torch.log_softmax(scores.flatten(1), -1).view_as(scores)
        return {"log_scores": log_scores, "visible": visible}

    def _cell_poses(self, hm: int, device: torch.device) -> Tensor:
        half = hm * self.config.bev_resolution_m / 2
        return grid_cell_centers(hm, hm, half, half, self.config.bev_resolution_m).to(device)

    def loss(self, batch: Batch, output: dict[str, Tensor]) -> dict[str, Tensor]:
        ls = output["log_scores"]
        b, r, hm, _ = ls.shape
        gt = batch["gt_pose_in_crop"].float()
        res = self.config.bev_resolution_m
        i, j = crop_cell_index(gt[:, 0], gt[:, 1], hm, res)
        step = (self.yaws[-1] - self.yaws[0]) / max(r - 1, 1)
        k = torch.round((gt[:, 2] - self.yaws[0]) / step).long()
        ok = (i >= 0) & (i < hm) & (j >= 0) & (j < hm) & (k >= 0) & (k < r)
        idx = torch.arange(b, device=ls.device)
        nll = -ls[idx, k.clamp(0, r - 1), i.clamp(0, hm - 1), j.clamp(0, hm - 1)]
        total = (nll * ok).sum() / ok.sum().clamp(min=1)
        return {"nll": total, "total": total}

    def predict(self, output: dict[str, Tensor]) -> Prediction:
        ls = output["log_scores"]
        b, r, hm, _ = ls.shape
        prob = ls.exp()
        flat = ls.flatten(1).argmax(-1)
        k, rest = flat // (hm * hm), flat % (hm * hm)
        i, j = rest // hm, rest % hm
        cells = self._cell_poses(hm, ls.device)
        # sub-cell estimate: expectation over a 5×5 window (and all rotations) around the argmax
        w = 2
        ii = (i.view(b, 1) + torch.arange(-w, w + 1, device=ls.device)).clamp(0, hm - 1)
        jj = (j.view(b, 1) + torch.arange(-w, w + 1, device=ls.device)).clamp(0, hm - 1)
        idx = torch.arange(b, device=ls.device).view(b, 1, 1, 1)
        win = prob[idx, torch.arange(r, device=ls.device).view(1, r, 1, 1), ii.view(b, 1, -1, 1), jj.view(b, 1, 1, -1)]
        win = win / win.sum(dim=(1, 2, 3), keepdim=True).clamp(min=1e-12)
        xy = cells[ii.view(b, -1, 1), jj.view(b, 1, -1)]  # [B, 5, 5, 2]
        mean_xy = (win.sum(1).unsqueeze(-1) * xy).sum(dim=(1, 2))
        mean_yaw = (win.sum(dim=(2, 3)) * self.yaws).sum(-1)
        pose = torch.cat([mean_xy, mean_yaw.unsqueeze(-1)], -1)
        px = prob.sum(dim=(1, 3))
        py = prob.sum(dim=(1, 2))
        pyaw = prob.sum(dim=(2, 3))
        centers_x, centers_y = cells[:, 0, 0], cells[0, :, 1]
        sig = []
        for pd, cen, mu in ((px, centers_x, pose[:, 0]), (py, centers_y, pose[:, 1]), (pyaw, self.yaws, pose[:, 2])):
            sig.append(((pd * (cen - mu.unsqueeze(-1)) ** 2).sum(-1)).sqrt())
        unc = torch.stack([entropy(px), entropy(py), entropy(pyaw)], -1)
        del k
        return Prediction(
            pose_in_crop=pose,
            sigma=torch.stack(sig, -1),
            uncertainty=unc,
            extras={"hist_x": px, "hist_y": py, "hist_yaw": pyaw, "visible": output["visible"]},
        )
