"""U-ViLAR assembled from its parts (the paper's Figure 2); every part can be switched off.

Paper Table a1: ``association`` (PU-guided association: PU + GA + LA) × ``registration``
(LU-guided registration). Table a2: ``local_association``, ``global_association``,
``perceptual_uncertainty``. Table a3: ``pose_prior`` (PDP). With association off the pose
decoder reads the plain similarity matrix without supervision; with registration off the
coarse pose is the output. :mod:`uvilar.model` maps each section and equation to its module.
"""

from __future__ import annotations

import logging
import math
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
    association_rows,
)
from uvilar.model.contract import EXPORT_CHECK, ModelConfig, Prediction, exporting
from uvilar.model.frontend import BEVModel
from uvilar.model.fusion import CrossModalFusion
from uvilar.model.registration import FeatureEvidence, Registration, VoteEvidence, entropy
from uvilar.model.uvilar_config import UViLARConfig
from uvilar.model.warp import grid_cell_centers, sample_crop, se2_apply

logger = logging.getLogger(__name__)

__all__ = ["UViLAR", "UViLARConfig"]


class UViLAR(BEVModel):
    config_class = UViLARConfig
    export_inputs = ("images", "intrinsics", "cam_to_vehicle", "camera_valid", "map", "map_valid", "map_resolution_m")
    config: UViLARConfig
    vis_points: Tensor  # [Nv, 2] visual cell centres (vehicle frame, m)
    assoc_points: Tensor  # [Nv / stride², 2] association cell centres (vehicle frame, m)

    def __init__(self, config: ModelConfig) -> None:
        if not isinstance(config, UViLARConfig):
            raise UvilarError(f"UViLAR needs a UViLARConfig, got {type(config).__name__}")
        super().__init__(config)
        c = config
        in_channels = int(c.in_channels or 0)
        (x0, x1), (y0, y1), r = c.bev_x_range_m, c.bev_y_range_m, c.bev_resolution_m
        self.fusion = (
            CrossModalFusion(
                c.dim,
                c.fusion_heads,
                c.fusion_layers,
                c.fusion_kv_stride,
                c.fusion_cross_positions,
                c.fusion_map_positions,
            )
            if c.fusion
            else None
        )
        use_pu = c.association and c.perceptual_uncertainty
        self.pu = PerceptualUncertainty(c.dim, in_channels) if use_pu else None
        self.ga = GlobalAssociation(use_uncertainty=use_pu, cosine_scale=c.ga_cosine_scale, scaled_dot=c.ga_scaled_dot)
        self.confidence = nn.Conv2d(c.dim, 1, 1) if c.vote_confidence else None
        self.la = (
            LocalAssociation(c.dim, c.la_dim, c.la_anchors_per_side, c.la_window_px, c.la_points, c.la_temperature)
            if c.association and c.local_association
            else None
        )
        refine_m, refine_rad = c.refine_window()
        self.reg = Registration(
            c.dim,
            bins_xy=c.pose_bins_xy,
            bins_yaw=c.pose_bins_yaw,
            range_m=c.pose_range_m,
            range_rad=math.radians(c.pose_range_deg),
            hist_sigma_bins=c.hist_sigma_bins,
            cand_xy=c.cand_xy,
            cand_yaw=c.cand_yaw,
            refine_m=refine_m,
            refine_rad=refine_rad,
            use_refinement=c.registration,
            use_prior=c.pose_prior,
            vote_scale_init=c.vote_scale_init,
            cost_scale_init=c.cost_scale_init,
            search_prior=c.search_prior,
            joint_sigma_bins=c.joint_sigma_bins,
            posterior_sigma_steps=c.posterior_sigma_steps,
            yaw_weight_m_per_rad=c.yaw_weight_m_per_rad,
            cost_mode=c.registration_cost,
            gamma_mode=c.registration_gamma,
            cell_hidden=c.cell_hidden,
            coarse_regressor=c.coarse_regressor,
            vote_debias=c.vote_sampling == "quadratic",
            train_centre=c.refine_train_centre,
            sigma_mode=c.sigma_estimate,
        )
        self.register_buffer(
            "vis_points", grid_cell_centers(self.hv, self.wv, x1, y1, r).reshape(-1, 2), persistent=False
        )
        self.stride = c.assoc_stride()
        if self.hv % self.stride or self.wv % self.stride:
            raise UvilarError(
                f"the visual BEV ({self.hv}×{self.wv} cells) is not a whole number of {self.stride}-cell "
                "association cells; change bev_*_range_m or assoc_cell_m"
            )
        assoc = grid_cell_centers(self.hv // self.stride, self.wv // self.stride, x1, y1, r * self.stride)
        self.register_buffer("assoc_points", assoc.reshape(-1, 2), persistent=False)
        self.span = max(abs(x0), abs(x1), abs(y0), abs(y1))
        self._warned_dead_association = False

    def forward(self, batch: Batch) -> dict[str, Tensor]:
        """Returns pose_coarse/pose_fine [B, 3], hist_x/y [B, Nx], hist_yaw [B, Nφ], joint_logits
        [B, Nφ, Nx, Ny], log_assoc [B, Nv/k², Nm/k²] (on association cells of k = stride BEV cells),
        visible [B, Hv, Wv], visible_assoc / map_valid_assoc (association cells), (road_structure,
        uncertainty_field) [B, *, Hv, Wv], posterior [B, Ds, Hs, Ws], candidates [B, Ds, Hs, Ws, 3],
        refine_centre [B, 3] (in training placed with the truth: predict from an eval-mode output),
        stage_pose [B, 4, 3], and the BEV features."""
        fv0, visible = self.visual_bev(batch)  # §3.1: image features lifted to the BEV
        hm, bev_res = self.map_grid(batch)
        fm0 = self.map_bev(batch, hm)
        k = self.stride
        if hm % k:
            raise UvilarError(
                f"the map BEV ({hm} cells) is not a whole number of {k}-cell association cells; "
                "choose a crop size that is a multiple of assoc_cell_m"
            )
        fv, fm = self.fuse(fv0, fm0, hm)  # eqs. 1–2
        map_valid = self.map_valid_bev(batch, hm)
        out: dict[str, Tensor] = {
            "visible": visible,
            "fv0": fv0,
            "fm0": fm0,
            "fv": fv,
            "fm": fm,
            "map_valid_bev": map_valid[:, 0],
        }
        u = None
        if self.pu is not None:  # eq. 3
            out["road_structure"], u = self.pu(fv)
            out["uncertainty_field"] = u
        # eqs. 4–5 on association cells of k BEV cells (k = 1: the BEV itself)
        pool = (lambda t: F.avg_pool2d(t, k)) if k > 1 else (lambda t: t)
        mv_a = pool(map_valid.float()) > 0.5
        vis_a = pool(visible.float().unsqueeze(1))[:, 0] > 0.5
        u_a = pool(u) if u is not None else None
        keep = self.export_keep() if exporting() else None
        if keep is None:
            _, out["log_assoc"] = self.ga(pool(fv), pool(fm), u_a, mv_a.flatten(1))
        else:  # an exported graph: the association rows of the kept cells only (rows are independent)
            ai = keep[1]
            fv_k = pool(fv).flatten(2)[:, :, ai].unsqueeze(2)
            u_k = u_a.flatten(2)[:, :, ai].unsqueeze(2) if u_a is not None else None
            _, out["log_assoc"] = self.ga(fv_k, pool(fm), u_k, mv_a.flatten(1))
        out.update(visible_assoc=vis_a, map_valid_assoc=mv_a[:, 0])
        # each visible cell's vote is weighted by exp(−U_P) (confident cells count more): in S_uncert the
        # tiled U_P is constant along each row and cancels in the softmax (except where the ReLU clips)
        vote_w = vis_a.flatten(1).float()
        if u_a is not None and self.config.pu_vote_weights:
            vote_w = vote_w * torch.exp(-u_a.flatten(1).float())
        cost_w = visible.flatten(1).float()
        if self.confidence is not None:
            conf = torch.sigmoid(self.confidence(fv))  # [B, 1, Hv, Wv]
            out["vote_confidence"] = conf[:, 0]
            vote_w, cost_w = vote_w * pool(conf).flatten(1).float(), cost_w * conf.flatten(1).float()
        if keep is None:
            votes = VoteEvidence(out["log_assoc"], self.assoc_points, vote_w, hm // k, bev_res * k)
            features = FeatureEvidence(fv, fm, self.vis_points, cost_w, map_valid.float(), bev_res, u)
        else:  # the kept cells (export_keep), their sizes fixed; the frame's other seen cells are counted
            vi, ai = keep
            r = self.config.bev_resolution_m
            votes = VoteEvidence(out["log_assoc"], self.assoc_points[ai], vote_w[:, ai], hm // k, bev_res * k, r * k)
            fv_k = fv.flatten(2)[:, :, vi].unsqueeze(2)
            u_k = u.flatten(2)[:, :, vi].unsqueeze(2) if u is not None else None
            features = FeatureEvidence(fv_k, fm, self.vis_points[vi], cost_w[:, vi], map_valid.float(), bev_res, u_k, r)
            cells = self.export_cells if self.export_cells is not None else torch.ones(self.hv * self.wv).bool()
            out[EXPORT_CHECK] = (visible.flatten(1) & ~cells.to(visible.device)).sum(-1)
        gt = batch["gt_pose_in_crop"].float() if self.training and "gt_pose_in_crop" in batch else None
        out.update(self.reg(votes, features, gt))  # §3.3, eqs. 10–14
        return out

    def _warn_if_association_died(self, output: dict[str, Tensor], rows: int = 64) -> None:
        """One warning per model when every seen association row (of the first ``rows``) is exactly uniform
        over the valid map cells: every similarity is under eq. 5's ReLU, so P carries nothing and no gradient
        reaches S again (eq. 4 as written lost it in 10–21 steps at the CPU benchmark's sizes)."""
        with torch.no_grad():
            lp = output["log_assoc"][:, :rows].float()
            seen = output["visible_assoc"].flatten(1)[:, :rows]
            valid = output["map_valid_assoc"].flatten(1).unsqueeze(1)
            if not bool(seen.any()) or not bool(valid.any()):
                return
            spread = lp.masked_fill(~valid, -math.inf).amax(-1) - lp.masked_fill(~valid, math.inf).amin(-1)
            if bool((spread[seen] < 1e-6).all()):
                self._warned_dead_association = True
                logger.warning(
                    "U-ViLAR's global association is exactly uniform: every similarity is under eq. 5's ReLU, "
                    "so the association carries nothing and cannot recover (eq. 7 stays at log(map cells)); "
                    'restart with ga_scaled_dot: true (or ga_cosine_scale), see docs/model.md "eq. 4"'
                )

    def export_keep(self) -> tuple[Tensor, Tensor]:
        """In an exported graph, the visual cells the matching keeps and the association cells they
        cover (more than half of a cell's BEV cells kept, the rule of ``visible_assoc``, so that a
        seen association cell is kept wherever its seen BEV cells are) → (indices [Nv'], [Na']); all
        cells without :meth:`~uvilar.model.frontend.BEVModel.set_export_cells`."""
        dev = self.vis_points.device
        if self.export_cells is None or self.export_cell_index is None:
            return torch.arange(self.hv * self.wv, device=dev), torch.arange(self.assoc_points.shape[0], device=dev)
        k = self.stride
        mask = self.export_cells.float().view(1, 1, self.hv, self.wv)
        assoc = (F.avg_pool2d(mask, k) if k > 1 else mask).flatten() > 0.5
        return self.export_cell_index.to(dev), torch.nonzero(assoc)[:, 0].to(dev)

    def fuse(self, fv0: Tensor, fm0: Tensor, hm: int) -> tuple[Tensor, Tensor]:
        """Cross-modal fusion (eqs. 1–2) on the association cells (:meth:`CrossModalFusion.pooled`)."""
        if self.fusion is None:
            return fv0, fm0
        k, res = self.stride, self.config.bev_resolution_m
        half = hm * res / 2
        pos_m = grid_cell_centers(hm // k, hm // k, half, half, res * k).to(fv0.device) / self.span
        pos_v = self.assoc_points.view(self.hv // k, self.wv // k, 2) / self.span
        return self.fusion.pooled(fv0, pos_v, fm0, pos_m, k)

    def loss(self, batch: Batch, output: dict[str, Tensor]) -> dict[str, Tensor]:
        """§3.2's terms (pu: eq. 3, ga: eq. 7, la: eq. 9) and §3.3's (:meth:`Registration.loss`), weighted,
        and their sum ``total``."""
        c = self.config
        gt = batch["gt_pose_in_crop"].float()
        res = batch["map_resolution_m"].float()
        b = gt.shape[0]
        crop_valid = batch["map_valid"].float().unsqueeze(1)
        gt_pts = se2_apply(gt.view(b, 1, 3), self.vis_points.unsqueeze(0))  # [B, Nv, 2] in the crop frame
        inside = sample_crop(crop_valid, gt_pts.unsqueeze(2), res, mode="nearest")
        valid = output["visible"].flatten(1) & (inside[:, 0, :, 0] > 0.5)
        losses: dict[str, Tensor] = {}
        if self.pu is not None:
            target = sample_crop(batch["map"].float(), gt_pts.view(b, self.hv, self.wv, 2), res)
            losses["pu"] = c.w_pu * PerceptualUncertainty.loss(
                output["road_structure"], target, output["uncertainty_field"], valid.view(b, self.hv, self.wv)
            )
        if c.association and c.global_association and not self._warned_dead_association:
            self._warn_if_association_died(output)
        if c.association and c.global_association:  # on the association cells (stride BEV cells a side)
            res_a = c.bev_resolution_m * self.stride
            gt_a = se2_apply(gt.view(b, 1, 3), self.assoc_points.unsqueeze(0))
            inside_a = sample_crop(crop_valid, gt_a.unsqueeze(2), res, mode="nearest")
            sigma = adaptive_sigma(self.assoc_points, c.assoc_sigma_m, c.assoc_sigma_per_m).clamp(min=0.5 * res_a)
            losses["ga"] = c.w_ga * GlobalAssociation.loss_at_truth(
                output["log_assoc"],
                gt_a,
                output["fm"].shape[-1] // self.stride,
                res_a,
                sigma,
                output["visible_assoc"].flatten(1) & (inside_a[:, 0, :, 0] > 0.5),
                output["map_valid_assoc"].flatten(1),
            )
        if self.la is not None:  # fm0 is on the BEV grid: sampled at the BEV's resolution, not the crop's
            losses["la"] = c.w_la * self.la.loss(
                output["fv0"], output["fm0"], gt_pts, valid, torch.full_like(res, c.bev_resolution_m)
            )
        losses.update(
            self.reg.loss(
                output,
                gt,
                {
                    "hist": c.w_hist,
                    "joint": c.w_joint,
                    "coarse": c.w_coarse,
                    "fine": c.w_fine,
                    "posterior": c.w_posterior,
                },
            )
        )
        losses["total"] = torch.stack(list(losses.values())).sum()
        return losses

    def predict(self, output: dict[str, Tensor]) -> Prediction:
        """The fine pose (or the coarse one with the refinement off), σ per DoF and the entropies of
        eq. 10; extras for the pictures: the histograms, fields, posterior, poses per stage and a
        few association rows."""
        px, py, pyaw = output["hist_x"], output["hist_y"], output["hist_yaw"]
        pose, sigma = self.reg.estimate(output)
        unc = torch.stack([entropy(px), entropy(py), entropy(pyaw)], -1)
        extras: dict[str, Tensor] = {
            k: output[k]
            for k in (
                "hist_x",
                "hist_y",
                "hist_yaw",
                "visible",
                "pose_coarse",
                "uncertainty_field",
                "road_structure",
                "posterior",
            )
            if k in output
        }
        stages = [output["stage_pose"]] + ([pose.detach().unsqueeze(1)] if "pose_fine" in output else [])
        extras["stage_pose"] = torch.cat(stages, 1)  # [B, S, 3]: votes, joint, histograms, coarse(, fine)
        if not exporting():  # pictures only; an exported graph keeps the rows of its cells (export_keep)
            extras.update(
                association_rows(
                    output["log_assoc"],
                    output["visible_assoc"],
                    self.assoc_points,
                    output["fm"].shape[-1] // self.stride,
                )
            )
        return Prediction(pose_in_crop=pose, sigma=sigma, uncertainty=unc, extras=extras)

    def describe(self) -> dict[str, Any]:
        """Grid sizes for logs and the benchmark."""
        return {"visual_bev": (self.hv, self.wv), "pose_bins": (self.config.pose_bins_xy, self.config.pose_bins_yaw)}
