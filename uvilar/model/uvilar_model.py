"""U-ViLAR assembled from its parts; every component can be switched off for the ablations.

Paper Table a1: ``association`` (PU-guided association: PU + GA + LA) × ``registration``
(LU-guided registration). Table a2: ``local_association``, ``global_association``,
``perceptual_uncertainty``. Table a3: ``pose_prior`` (PDP). With association off the pose
decoder reads the plain similarity matrix without supervision; with registration off the
coarse pose is the output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uvilar.batch import Batch
from uvilar.errors import UvilarError
from uvilar.model.association import (
    GlobalAssociation,
    LocalAssociation,
    PerceptualUncertainty,
    adaptive_sigma,
    soft_targets,
    support_window,
)
from uvilar.model.backbone import ResNetFPN, load_resnet_weights
from uvilar.model.contract import LocalizationModel, ModelConfig, Prediction
from uvilar.model.fusion import CrossModalFusion
from uvilar.model.map_encoder import MapEncoder
from uvilar.model.registration import Registration, entropy, gaussian_histogram_target
from uvilar.model.view_transform import ViewTransform
from uvilar.model.warp import grid_cell_centers, sample_crop, se2_apply


@dataclass(frozen=True)
class UViLARConfig(ModelConfig):
    # --- image encoder; (2,2,2,2)/64 is torchvision resnet18 (cost ∝ H·W·width²·blocks)
    backbone_blocks: tuple[int, int, int, int] = (2, 2, 2, 2)
    backbone_width: int = 64
    backbone_stride: int = 8  # FPN output stride; 8 → 16×32 features for 128×256 images
    pretrained_backbone: str | None = None  # local torchvision ResNet .pth; nothing is downloaded
    dim: int = 64  # BEV feature channels D (memory of similarity/cost ∝ D)
    # --- visual BEV grid (vehicle frame); Nv = cells, similarity memory ∝ Nv·Nm
    bev_resolution_m: float = 1.0  # also the map-feature resolution
    bev_x_range_m: tuple[float, float] = (0.0, 32.0)  # forward extent (use (-16, 16) for 6 cameras)
    bev_y_range_m: tuple[float, float] = (-16.0, 16.0)
    pillar_heights_m: tuple[float, ...] = (0.0, 0.5, 1.5)  # reference-point heights, vehicle z up
    points_per_pillar: int = 2  # learned offsets per reference point (cost ∝ N·Nv·Z·P)
    view_layers: int = 1
    view_offset_scale: float = 0.05  # max learned offset, in normalized image units
    view_offsets: bool = True
    # --- map encoder; map_resolution_m (m/px of the tile store crops) is filled from the data
    map_resolution_m: float | None = None
    map_width: int = 16  # full-resolution channels (cost ∝ crop_px²·map_width²)
    map_levels: int = 4  # must reach map_res → bev_res (2^(levels−1) ≥ bev_res / map_res)
    # --- fusion (eqs. 1–2); attention memory ∝ (cells)² / kv_stride²
    fusion: bool = True
    fusion_layers: int = 1
    fusion_heads: int = 4
    fusion_kv_stride: int = 2
    fusion_cross_positions: bool = False  # positions in the cross-attention: lets cells copy the map at the prior
    # positions in the map's self-attention: the crop is centred at the prior, so they leak it into the
    # map features (False: the map side of the fusion is permutation-equivariant)
    fusion_map_positions: bool = False
    # --- PU-guided association (Tables a1/a2)
    association: bool = True
    perceptual_uncertainty: bool = True
    global_association: bool = True
    local_association: bool = True
    # None: S = ⟨fv, fm⟩ / √D (eq. 4 as written); a value: cosine similarity × a learned temperature
    # initialised at it (the dot product left P within 2× of uniform after 200 steps)
    ga_cosine_scale: float | None = None
    assoc_sigma_m: float = 1.0  # σ_i = assoc_sigma_m + assoc_sigma_per_m · range_i (eq. 6)
    assoc_sigma_per_m: float = 0.03
    la_anchors_per_side: int = 2  # M = anchors² windows
    la_window_px: int = 8  # H_p = W_p
    la_points: int = 16  # K pairs per window
    la_dim: int = 32
    la_temperature: float = 0.1  # cosine logits / τ; τ = 1 is the paper's literal eq. 8
    # each visible cell's pose vote weighted by exp(−U_P) (False: equal weights; U_P then acts through
    # S_uncert and the loss only)
    pu_vote_weights: bool = True
    # a per-cell confidence sigmoid(1×1 conv of the visual BEV), trained by the pose losses alone
    # (the template-matching baseline's), multiplies each cell's vote and registration-cost weight
    vote_confidence: bool = False
    # cells of the global association and the pose votes, a multiple of bev_resolution_m (both BEVs
    # average-pooled); None: the coarse histogram's bin, so reloc (2 m bins) associates 2 m cells —
    # 16× less similarity memory and vote sampling than at 1 m — and fine (0.5 m bins) keeps 1 m
    assoc_cell_m: float | None = None
    # --- LU-guided registration (Tables a1/a3)
    registration: bool = True
    pose_prior: bool = True
    search_prior: bool = True  # a centred Gaussian of learned widths on the joint pose logits (the GNSS prior)
    pose_range_m: float = 8.0  # histogram half-range of x and y; cover the data's search_radius_m
    pose_range_deg: float = 8.0
    pose_bins_xy: int = 17  # vote memory ∝ Nv·bins_xy²·bins_yaw
    pose_bins_yaw: int = 9
    hist_sigma_bins: float = 1.0  # σ of the Gaussian histogram targets, in bins
    # σ of the joint-volume target in bins (None: hist_sigma_bins) and of the registration-posterior
    # target in candidate steps; 0 = the exact cell (the NLL of the truth, as the baseline is trained).
    # A one-bin Gaussian is as wide as the fine prior's yaw error: the decoder then learnt to return
    # the prior's yaw (joint yaw slope 0.01–0.03 against 0.14 with exact targets, same data and budget)
    joint_sigma_bins: float | None = 0.0
    posterior_sigma_steps: float = 0.0
    cand_xy: int = 7  # H_s = W_s; cost memory ∝ D·Nv·cand_xy²·cand_yaw
    cand_yaw: int = 5  # D_s
    refine_range_m: float | None = None  # Δx = Δy; None: max(1.5 m, two histogram bins)
    refine_range_deg: float | None = None  # Δφ; None: max(3°, two histogram bins)
    vote_scale_init: float = 50.0  # pose-decoder scale on the mean vote log-likelihood (learned)
    cost_scale_init: float = 50.0  # registration scale on the mean feature distance (learned)
    # --- loss weights
    w_pu: float = 0.5
    w_ga: float = 1.0
    w_la: float = 0.5
    w_hist: float = 1.0
    w_coarse: float = 1.0
    w_fine: float = 1.0
    w_posterior: float = 1.0  # cross-entropy of the registration posterior vs a Gaussian at the truth (0 = off)
    w_joint: float = 1.0  # cross-entropy of the joint pose volume vs p_x ⊗ p_y ⊗ p_φ targets (0 = off)
    yaw_weight_m_per_rad: float = 20.0  # ≈ the mean lever arm of the visual cells: 1° costs like 0.35 m

    def __post_init__(self) -> None:
        """Values that would only fail deep inside a forward pass (or give NaN losses) fail here, by name."""
        def bad(name: str, why: str) -> UvilarError:
            return UvilarError(f"UViLARConfig.{name} = {getattr(self, name)!r}: {why}")

        for name in ("hist_sigma_bins", "joint_sigma_bins", "posterior_sigma_steps"):
            v = getattr(self, name)
            if v is not None and not v >= 0:
                raise bad(name, "must be ≥ 0 (0: the exact-cell target)")
        for name in ("refine_range_m", "refine_range_deg", "assoc_cell_m", "ga_cosine_scale"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise bad(name, "must be > 0, or null for the default")
        for name in ("vote_scale_init", "cost_scale_init", "pose_range_m", "pose_range_deg", "bev_resolution_m",
                     "assoc_sigma_m"):
            if not getattr(self, name) > 0:
                raise bad(name, "must be > 0")
        for name in ("cand_xy", "cand_yaw", "pose_bins_xy", "pose_bins_yaw"):
            if getattr(self, name) < 2:
                raise bad(name, "needs at least 2 (bins and candidates span a range)")
        for name in ("w_pu", "w_ga", "w_la", "w_hist", "w_joint", "w_coarse", "w_fine", "w_posterior",
                     "yaw_weight_m_per_rad"):
            if getattr(self, name) < 0:
                raise bad(name, "loss weights must be ≥ 0")

    def refine_window(self) -> tuple[float, float]:
        """(Δ metres, Δ radians) of the refinement window: the configured ranges, or by default
        at least two coarse-histogram bins, so that the refinement can correct a coarse error of
        a bin or two (in ``reloc`` a bin is 2 m / 4°; a fixed ±1.5 m / ±3° could not)."""
        step_xy = 2 * self.pose_range_m / max(self.pose_bins_xy - 1, 1)
        step_deg = 2 * self.pose_range_deg / max(self.pose_bins_yaw - 1, 1)
        rm = self.refine_range_m if self.refine_range_m is not None else max(1.5, 2 * step_xy)
        rd = self.refine_range_deg if self.refine_range_deg is not None else max(3.0, 2 * step_deg)
        return rm, math.radians(rd)

    def assoc_stride(self) -> int:
        """BEV cells per association cell (side): ``assoc_cell_m`` / bev_resolution_m, or by default
        the largest whole number of BEV cells in a coarse-histogram bin (at least 1)."""
        if self.assoc_cell_m is not None:
            k = self.assoc_cell_m / self.bev_resolution_m
            if k < 1 or abs(k - round(k)) > 1e-6:
                raise UvilarError(f"assoc_cell_m {self.assoc_cell_m} must be a whole multiple of bev_resolution_m "
                                  f"{self.bev_resolution_m}")
            return round(k)
        step_xy = 2 * self.pose_range_m / max(self.pose_bins_xy - 1, 1)
        return max(1, math.floor(step_xy / self.bev_resolution_m + 1e-6))


def visible_first(visible: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
    """Indices [B, n] of each sample's visible cells first (n = the largest visible count, at
    least 1; the tail of a sample with fewer is filled with invisible cells, whose weight stays 0)
    and their points [B, n, 2] from ``points`` [N, 2]."""
    n = max(int(visible.sum(-1).max()), 1)
    order = torch.argsort((~visible).to(torch.int8), dim=-1, stable=True)[:, :n]
    return order, points[order]


def pose_l1(pred: Tensor, gt: Tensor, yaw_weight: float) -> Tensor:
    """Mean |Δx| + |Δy| + w·|Δyaw| over the batch (yaw difference wrapped)."""
    dyaw = torch.atan2(torch.sin(pred[:, 2] - gt[:, 2]), torch.cos(pred[:, 2] - gt[:, 2]))
    return (F.smooth_l1_loss(pred[:, :2], gt[:, :2], reduction="none", beta=0.1).sum(-1)
            + yaw_weight * dyaw.abs()).mean()


class UViLAR(LocalizationModel):
    config_class = UViLARConfig
    vis_points: Tensor  # [Nv, 2] visual cell centres (vehicle frame, m)
    assoc_points: Tensor  # [Nv / stride², 2] association cell centres (vehicle frame, m)

    def __init__(self, config: ModelConfig) -> None:
        if not isinstance(config, UViLARConfig):
            raise UvilarError(f"UViLAR needs a UViLARConfig, got {type(config).__name__}")
        if config.in_channels is None:
            raise UvilarError("UViLARConfig.in_channels is unset; it comes from the tile store's class count")
        if config.map_resolution_m is None:
            raise UvilarError("UViLARConfig.map_resolution_m is unset; it comes from the data's map_resolution_m")
        super().__init__(config)
        c = config
        in_channels, map_res = int(config.in_channels), float(config.map_resolution_m)
        self.cfg = c
        (x0, x1), (y0, y1), r = c.bev_x_range_m, c.bev_y_range_m, c.bev_resolution_m
        self.hv, self.wv = round((x1 - x0) / r), round((y1 - y0) / r)
        self.backbone = ResNetFPN(c.backbone_blocks, c.backbone_width, c.dim, c.backbone_stride)
        if c.pretrained_backbone:
            load_resnet_weights(self.backbone.resnet, c.pretrained_backbone)
        self.view = ViewTransform(c.dim, self.hv, self.wv, x1, y1, r, c.pillar_heights_m,
                                  c.points_per_pillar, c.view_layers, c.view_offset_scale, c.view_offsets)
        self.map_encoder = MapEncoder(in_channels, c.dim, c.map_width, c.map_levels,
                                      MapEncoder.level_for(map_res, c.bev_resolution_m))
        self.fusion = (CrossModalFusion(c.dim, c.fusion_heads, c.fusion_layers, c.fusion_kv_stride,
                                        c.fusion_cross_positions, c.fusion_map_positions) if c.fusion else None)
        use_pu = c.association and c.perceptual_uncertainty
        self.pu = PerceptualUncertainty(c.dim, in_channels) if use_pu else None
        self.ga = GlobalAssociation(use_uncertainty=use_pu, cosine_scale=c.ga_cosine_scale)
        self.confidence = nn.Conv2d(c.dim, 1, 1) if c.vote_confidence else None
        self.la = (LocalAssociation(c.dim, c.la_dim, c.la_anchors_per_side, c.la_window_px, c.la_points,
                                    c.la_temperature) if c.association and c.local_association else None)
        refine_m, refine_rad = c.refine_window()
        self.reg = Registration(c.dim, c.pose_bins_xy, c.pose_bins_yaw, c.pose_range_m,
                                math.radians(c.pose_range_deg), c.hist_sigma_bins, c.cand_xy, c.cand_yaw,
                                refine_m, refine_rad, c.registration, c.pose_prior, c.vote_scale_init,
                                c.cost_scale_init, c.search_prior)
        centers = grid_cell_centers(self.hv, self.wv, x1, y1, r)
        self.register_buffer("vis_points", centers.reshape(-1, 2), persistent=False)
        self.stride = c.assoc_stride()
        if self.hv % self.stride or self.wv % self.stride:
            raise UvilarError(f"the visual BEV ({self.hv}×{self.wv} cells) is not a whole number of {self.stride}-cell "
                              "association cells; change bev_*_range_m or assoc_cell_m")
        assoc = grid_cell_centers(self.hv // self.stride, self.wv // self.stride, x1, y1, r * self.stride)
        self.register_buffer("assoc_points", assoc.reshape(-1, 2), persistent=False)
        self.span = max(abs(x0), abs(x1), abs(y0), abs(y1))

    def map_grid(self, batch: Batch) -> tuple[int, Tensor]:
        """Map-feature grid size and resolution (uniform over the batch)."""
        res = batch["map_resolution_m"].float()
        if not torch.allclose(res, res[0].expand_as(res)):
            raise UvilarError(f"map_resolution_m differs within a batch ({res.tolist()}); use one tile store per run")
        if abs(float(res[0]) - float(self.cfg.map_resolution_m or 0)) > 1e-6:
            raise UvilarError(
                f"batch map_resolution_m {float(res[0])} differs from the model's {self.cfg.map_resolution_m}; "
                "evaluate on data from a store with the training resolution"
            )
        s = batch["map"].shape[-1]
        hm_f = s * float(res[0]) / self.cfg.bev_resolution_m
        hm = round(hm_f)
        if abs(hm - hm_f) > 1e-3:
            raise UvilarError(
                f"map crop of {s} px at {float(res[0])} m is not a whole number of {self.cfg.bev_resolution_m} m "
                "BEV cells; choose a crop size that is a multiple of bev_resolution_m"
            )
        return hm, torch.full_like(res, self.cfg.bev_resolution_m)

    def forward(self, batch: Batch) -> dict[str, Tensor]:
        """Returns pose_coarse/pose_fine [B, 3], hist_x/y [B, Nx], hist_yaw [B, Nφ], joint_logits
        [B, Nφ, Nx, Ny], log_assoc [B, Nv/k², Nm/k²] (on association cells of k = stride BEV cells),
        visible [B, Hv, Wv], visible_assoc / map_valid_assoc (association cells), (road_structure,
        uncertainty_field) [B, *, Hv, Wv], posterior [B, Ds, Hs, Ws], candidates [B, Ds, Hs, Ws, 3],
        refine_centre [B, 3] (in training placed with the truth: predict from an eval-mode output),
        stage_pose [B, 4, 3], and the BEV features."""
        images = batch["images"]
        b, n = images.shape[:2]
        feats = self.backbone(images.flatten(0, 1))
        feats = feats.view(b, n, *feats.shape[1:])
        fv0, visible = self.view(feats, batch["intrinsics"], batch["cam_to_vehicle"], batch["camera_valid"],
                                 tuple(images.shape[-2:]))
        hm, bev_res = self.map_grid(batch)
        fm0 = self.map_encoder(batch["map"], hm)
        fv, fm = fv0, fm0
        k = self.stride
        if hm % k:
            raise UvilarError(f"the map BEV ({hm} cells) is not a whole number of {k}-cell association cells; "
                              "choose a crop size that is a multiple of assoc_cell_m")
        if self.fusion is not None:
            # attention on the association cells: with k > 1 the pooled BEVs are fused and the
            # update is added back at full resolution (attention cost ∝ cells², k⁴ less)
            res_k = self.cfg.bev_resolution_m * k
            pos_m = grid_cell_centers(hm // k, hm // k, hm * self.cfg.bev_resolution_m / 2,
                                      hm * self.cfg.bev_resolution_m / 2, res_k).to(fv.device) / self.span
            pos_v = self.assoc_points.view(self.hv // k, self.wv // k, 2) / self.span
            if k == 1:
                fv, fm = self.fusion(fv0, pos_v, fm0, pos_m)
            else:
                fv0_k, fm0_k = F.avg_pool2d(fv0, k), F.avg_pool2d(fm0, k)
                fv_k, fm_k = self.fusion(fv0_k, pos_v, fm0_k, pos_m)
                fv = fv0 + F.interpolate(fv_k - fv0_k, scale_factor=k, mode="nearest")
                fm = fm0 + F.interpolate(fm_k - fm0_k, scale_factor=k, mode="nearest")
        map_valid = F.adaptive_avg_pool2d(batch["map_valid"].float().unsqueeze(1), hm) > 0.5
        out: dict[str, Tensor] = {"visible": visible, "fv0": fv0, "fm0": fm0, "fv": fv, "fm": fm,
                                  "map_valid_bev": map_valid[:, 0]}
        u = None
        if self.pu is not None:
            out["road_structure"], u = self.pu(fv)
            out["uncertainty_field"] = u
        # the association and the votes on cells of `stride` BEV cells (1 = the BEV itself)
        pool = (lambda t: F.avg_pool2d(t, k)) if k > 1 else (lambda t: t)
        fv_a, fm_a, mv_a = pool(fv), pool(fm), pool(map_valid.float()) > 0.5
        vis_a = pool(visible.float().unsqueeze(1))[:, 0] > 0.5
        u_a = pool(u) if u is not None else None
        hm_a, res_a = hm // k, bev_res * k
        out.update(visible_assoc=vis_a, map_valid_assoc=mv_a[:, 0])
        _, log_p = self.ga(fv_a, fm_a, u_a, mv_a.flatten(1))
        out["log_assoc"] = log_p
        weights = visible.flatten(1).float()
        conf = torch.sigmoid(self.confidence(fv)) if self.confidence is not None else None  # [B, 1, Hv, Wv]
        if conf is not None:
            out["vote_confidence"] = conf[:, 0]
        # perceptual uncertainty weighs each cell's vote (exp(−U_P): confident cells count more);
        # in S_uncert the tiled U_P is constant along each row and cancels in the softmax (except
        # where the ReLU clips)
        w_a = vis_a.flatten(1).float()
        vote_w = w_a * torch.exp(-u_a.flatten(1).float()) if u_a is not None and self.cfg.pu_vote_weights else w_a
        if conf is not None:
            vote_w = vote_w * pool(conf).flatten(1).float()
        reg = self.reg
        # only the cells some camera sees vote (a front camera sees about half the BEV): the
        # others' log P is not sampled at all
        keep, pts_a = visible_first(w_a > 0, self.assoc_points)
        votes = reg.decoder.votes(torch.gather(log_p, 1, keep.unsqueeze(-1).expand(-1, -1, log_p.shape[-1])),
                                  hm_a, res_a, pts_a, torch.gather(vote_w, 1, keep), reg.cx, reg.cy, reg.cyaw)
        joint = reg.decoder(votes, reg.cx, reg.cy, reg.cyaw)
        px, py, pyaw = reg.histograms(joint)
        out.update(hist_x=px, hist_y=py, hist_yaw=pyaw, joint_logits=joint)
        coarse = reg.coarse_pose(joint, px, py, pyaw)
        out["pose_coarse"] = coarse
        with torch.no_grad():  # the pose after each stage, for the diagnostics (raw votes → joint → histograms)
            mu_h, _ = reg.hist_moments(px, py, pyaw)
            out["stage_pose"] = torch.stack([reg.joint_mode(votes * 1e3), reg.joint_mode(joint), mu_h,
                                             coarse.detach()], 1)
        if reg.use_refinement:
            centre = (reg.training_centre(coarse, batch["gt_pose_in_crop"].float())
                      if self.training and "gt_pose_in_crop" in batch else coarse)
            out["refine_centre"] = centre
            cand = reg.candidates(centre)
            prior = self.reg.joint_prior(px, py, pyaw, cand)
            keep, pts = visible_first(weights > 0, self.vis_points)
            fv_keep = torch.gather(F.normalize(fv.flatten(2), dim=1), 2, keep.unsqueeze(1).expand(-1, fv.shape[1], -1))
            cost_w = weights * conf.flatten(1).float() if conf is not None else weights
            d_cost = reg.cost(fv_keep, F.normalize(fm, dim=1), pts, torch.gather(cost_w, 1, keep), map_valid.float(),
                              bev_res, cand)
            fine, post, std = reg.refine(d_cost, prior, cand)
            out.update(pose_fine=fine, posterior=post, candidates=cand, posterior_std=std, cost=d_cost)
        return out

    def loss(self, batch: Batch, output: dict[str, Tensor]) -> dict[str, Tensor]:
        c = self.cfg
        gt = batch["gt_pose_in_crop"].float()
        res = batch["map_resolution_m"].float()
        b = gt.shape[0]
        gt_pts = se2_apply(gt.view(b, 1, 3), self.vis_points.unsqueeze(0))  # [B, Nv, 2] in the crop frame
        inside = sample_crop(batch["map_valid"].float().unsqueeze(1), gt_pts.unsqueeze(2), res, mode="nearest")
        valid = output["visible"].flatten(1) & (inside[:, 0, :, 0] > 0.5)
        losses: dict[str, Tensor] = {}
        if self.pu is not None:
            target = sample_crop(batch["map"].float(), gt_pts.view(b, self.hv, self.wv, 2), res)
            losses["pu"] = c.w_pu * PerceptualUncertainty.loss(
                output["road_structure"], target, output["uncertainty_field"], valid.view(b, self.hv, self.wv))
        if c.association and c.global_association:
            # on the association cells (self.stride BEV cells a side)
            res_a = c.bev_resolution_m * self.stride
            hm = output["fm"].shape[-1] // self.stride
            half = hm * res_a / 2
            cells = grid_cell_centers(hm, hm, half, half, res_a).to(gt.device).view(-1, 2)
            gt_a = se2_apply(gt.view(b, 1, 3), self.assoc_points.unsqueeze(0))
            inside_a = sample_crop(batch["map_valid"].float().unsqueeze(1), gt_a.unsqueeze(2), res, mode="nearest")
            valid_a = output["visible_assoc"].flatten(1) & (inside_a[:, 0, :, 0] > 0.5)
            sigma = adaptive_sigma(self.assoc_points, c.assoc_sigma_m, c.assoc_sigma_per_m).clamp(min=0.5 * res_a)
            # the targets are zero beyond 3σ: evaluate eq. 7 on each cell's support window only
            radius = math.ceil(3 * float(sigma.max()) / res_a) + 1
            idx, inside = support_window(gt_a, hm, res_a, radius)
            ok = inside & torch.gather(output["map_valid_assoc"].flatten(1), 1, idx.flatten(1)).view_as(idx)
            g = soft_targets(gt_a, cells[idx], sigma, ok)
            log_p = torch.gather(output["log_assoc"], 2, idx)
            losses["ga"] = c.w_ga * GlobalAssociation.loss(log_p, g, valid_a & (g.sum(-1) > 0))
        if self.la is not None:
            # fm0 is on the BEV grid: sample it at the BEV's resolution, not the crop's
            losses["la"] = c.w_la * self.la.loss(output["fv0"], output["fm0"], gt_pts, valid, torch.full_like(
                res, c.bev_resolution_m))
        reg = self.reg
        tx = gaussian_histogram_target(gt[:, 0], reg.cx, reg.sigma_xy)
        ty = gaussian_histogram_target(gt[:, 1], reg.cy, reg.sigma_xy)
        tyaw = gaussian_histogram_target(gt[:, 2], reg.cyaw, reg.sigma_yaw)
        ce = torch.stack([-(t * torch.log(p.clamp(min=1e-12))).sum(-1).mean()
                          for t, p in ((tx, output["hist_x"]), (ty, output["hist_y"]), (tyaw, output["hist_yaw"]))]).sum()
        losses["hist"] = c.w_hist * ce
        if c.w_joint > 0:  # the joint volume itself, so the yaw–lateral ridge is supervised, not only its marginals
            losses["joint"] = c.w_joint * self.joint_loss(output["joint_logits"], gt)
        losses["coarse"] = c.w_coarse * pose_l1(output["pose_coarse"], gt, c.yaw_weight_m_per_rad)
        if "pose_fine" in output:
            losses["fine"] = c.w_fine * pose_l1(output["pose_fine"], gt, c.yaw_weight_m_per_rad)
            if c.w_posterior > 0:
                losses["posterior"] = c.w_posterior * self.posterior_loss(output["posterior"], output["candidates"], gt)
        losses["total"] = torch.stack(list(losses.values())).sum()
        return losses

    def joint_loss(self, joint_logits: Tensor, gt: Tensor) -> Tensor:
        """Cross-entropy of the joint pose volume [B, Nφ, Nx, Ny] against p_x ⊗ p_y ⊗ p_φ targets at the
        truth ``gt`` [B, 3]: ``joint_sigma_bins`` wide (0: the exact cell's trilinear weights, the
        negative log-likelihood of the true pose; None: the histograms' ``hist_sigma_bins``)."""
        reg, b = self.reg, gt.shape[0]
        sig = self.cfg.hist_sigma_bins if self.cfg.joint_sigma_bins is None else self.cfg.joint_sigma_bins
        tx, ty, tyaw = (gaussian_histogram_target(gt[:, d], centers, sig * step) for d, centers, step
                        in ((0, reg.cx, reg.step_xy), (1, reg.cy, reg.step_xy), (2, reg.cyaw, reg.step_yaw)))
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
        reg = self.reg
        step = torch.stack([(reg.off_xy[-1] - reg.off_xy[0]) / max(reg.off_xy.numel() - 1, 1)] * 2
                           + [(reg.off_yaw[-1] - reg.off_yaw[0]) / max(reg.off_yaw.numel() - 1, 1)])
        d = cand.detach() - gt.view(-1, 1, 1, 1, 3)
        d = torch.cat([d[..., :2], torch.atan2(torch.sin(d[..., 2:]), torch.cos(d[..., 2:]))], -1) / step
        b = post.shape[0]
        sig = self.cfg.posterior_sigma_steps
        if sig == 0:  # the exact cell: trilinear weights of the truth on its 8 neighbouring candidates
            target = (1 - d.abs()).clamp(min=0).prod(-1).reshape(b, -1)
            target = target / target.sum(-1, keepdim=True).clamp(min=1e-12)
        else:
            target = torch.softmax(-0.5 * (d / sig).pow(2).sum(-1).reshape(b, -1), -1)
        inside = (d.abs().amin(dim=(1, 2, 3)) <= 1.0).all(-1)  # nearest candidate within a step per DoF
        ce = -(target * torch.log(post.reshape(b, -1).clamp(min=1e-12))).sum(-1)
        m = inside.to(ce.dtype)
        return (ce * m).sum() / m.sum().clamp(min=1)

    def predict(self, output: dict[str, Tensor]) -> Prediction:
        px, py, pyaw = output["hist_x"], output["hist_y"], output["hist_yaw"]
        unc = torch.stack([entropy(px), entropy(py), entropy(pyaw)], -1)
        if "pose_fine" in output:
            pose = output["pose_fine"]
            sigma = self.reg.mixture_sigma(pose, output["posterior_std"], output["refine_centre"], px, py, pyaw)
        else:
            pose = output["pose_coarse"]
            sigma = self.reg.hist_moments(px, py, pyaw)[1]
        extras: dict[str, Tensor] = {k: output[k] for k in ("hist_x", "hist_y", "hist_yaw", "visible", "pose_coarse",
                                          "uncertainty_field", "road_structure", "posterior")
                  if k in output}
        stages = [output["stage_pose"]] + ([pose.detach().unsqueeze(1)] if "pose_fine" in output else [])
        extras["stage_pose"] = torch.cat(stages, 1)  # [B, S, 3]: votes, joint, histograms, coarse(, fine)
        extras.update(self.association_samples(output))
        return Prediction(pose_in_crop=pose, sigma=sigma, uncertainty=unc, extras=extras)

    def association_samples(self, output: dict[str, Tensor], cells: int = 3) -> dict[str, Tensor]:
        """P of ``cells`` visible association cells (near → far) over the map's association grid,
        for pictures: assoc_maps [B, cells, Hm/k, Wm/k] and assoc_points [B, cells, 2] (visual frame, m)."""
        log_p, vis = output["log_assoc"], output["visible_assoc"].flatten(1)
        hm = output["fm"].shape[-1] // self.stride
        order = torch.argsort(self.assoc_points.norm(dim=-1))  # near → far
        picks = []
        for b in range(log_p.shape[0]):
            seen = order[vis[b, order]]
            if seen.numel() == 0:
                seen = order
            q = torch.linspace(0.15, 0.85, cells, device=seen.device)
            picks.append(seen[(q * (seen.numel() - 1)).round().long()])
        idx = torch.stack(picks)
        maps = torch.gather(log_p, 1, idx.unsqueeze(-1).expand(-1, -1, log_p.shape[-1])).exp()
        return {"assoc_maps": maps.view(-1, cells, hm, hm), "assoc_points": self.assoc_points[idx]}

    def describe(self) -> dict[str, Any]:
        """Grid sizes for logs and the benchmark."""
        return {"visual_bev": (self.hv, self.wv), "pose_bins": (self.cfg.pose_bins_xy, self.cfg.pose_bins_yaw)}
