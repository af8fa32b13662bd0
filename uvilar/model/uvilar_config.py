"""U-ViLAR's configuration: the front end's fields (:class:`~uvilar.model.frontend.BEVConfig`)
and one block per part of the paper, each of which can be switched off for the ablations."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from uvilar.errors import UvilarError
from uvilar.model.frontend import BEVConfig


@dataclass(frozen=True)
class UViLARConfig(BEVConfig):
    """U-ViLAR's settings: the front end's (:class:`~uvilar.model.frontend.BEVConfig`), then one
    block per paper part; every part can be switched off for the ablations (Tables a1–a3)."""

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
    # with ga_cosine_scale null: True = the scaled dot product ⟨fv, fm⟩ / √D, False = eq. 4 literally ⟨fv, fm⟩
    ga_scaled_dot: bool = True
    assoc_sigma_m: float = 1.0  # σ_i = assoc_sigma_m + assoc_sigma_per_m · range_i (eq. 6)
    assoc_sigma_per_m: float = 0.03
    la_anchors_per_side: int = 2  # M = anchors² windows
    la_window_px: int = 8  # H_p = W_p
    la_points: int = 16  # K pairs per window
    la_dim: int = 32
    la_temperature: float = 0.1  # cosine logits / τ; τ = 1 is eq. 8 as written (the paper has no τ)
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
    # log P sampled with its bilinear curvature bias removed ("quadratic") or plainly ("bilinear")
    vote_sampling: Literal["quadratic", "bilinear"] = "quadratic"
    # the coarse pose: the joint mode + the histogram MLP bounded to one bin ("mode_residual"), or the
    # paper's MLP on the concatenated histograms alone, unbounded ("mlp")
    coarse_regressor: Literal["mode_residual", "mlp"] = "mode_residual"
    # eqs. 12–13: "per_cell" keeps D_cost per visual cell, adds λ·P_uncert to every cell (repeat ∘ unsqueeze),
    # and a learned aggregation (per-cell weights from the visual features and U_P, a per-cell 1×1 network
    # on D_fused) feeds the 3-D convolution; "mean": the weighted mean over cells first (the earlier design,
    # the default so that checkpoints written before load; configs/uvilar.yaml and configs/paper/ say per_cell)
    registration_cost: Literal["per_cell", "mean"] = "mean"
    cell_hidden: int = 16  # width of the per-cell networks of registration_cost: per_cell
    # γ of eq. 14: "scene" = predicted from the histogram entropies U_d (eq. 10) by a small MLP, "global" = one scalar
    registration_gamma: Literal["scene", "global"] = "global"
    # where the candidates go in training: "mixed" = the coarse pose, or the truth + jitter where the coarse
    # pose is far; "coarse" = always the coarse pose (as at inference)
    refine_train_centre: Literal["mixed", "coarse"] = "mixed"
    # σ per DoF: "mixture" of the fine posterior and the coarse histogram, or the fine posterior's std alone
    sigma_estimate: Literal["mixture", "posterior"] = "mixture"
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
        super().__post_init__()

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
        for name in (
            "vote_scale_init",
            "cost_scale_init",
            "pose_range_m",
            "pose_range_deg",
            "assoc_sigma_m",
            "la_temperature",
        ):
            if not getattr(self, name) > 0:
                raise bad(name, "must be > 0")
        for name in ("cand_xy", "cand_yaw", "pose_bins_xy", "pose_bins_yaw"):
            if getattr(self, name) < 2:
                raise bad(name, "needs at least 2 (bins and candidates span a range)")
        for name in (
            "cell_hidden",
            "fusion_layers",
            "fusion_heads",
            "fusion_kv_stride",
            "la_anchors_per_side",
            "la_window_px",
            "la_points",
            "la_dim",
        ):
            if getattr(self, name) < 1:
                raise bad(name, "must be ≥ 1")
        if self.fusion and self.dim % self.fusion_heads:
            raise bad("fusion_heads", f"must divide dim ({self.dim})")
        for name in (
            "w_pu",
            "w_ga",
            "w_la",
            "w_hist",
            "w_joint",
            "w_coarse",
            "w_fine",
            "w_posterior",
            "yaw_weight_m_per_rad",
        ):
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
                raise UvilarError(
                    f"assoc_cell_m {self.assoc_cell_m} must be a whole multiple of bev_resolution_m "
                    f"{self.bev_resolution_m}"
                )
            return round(k)
        step_xy = 2 * self.pose_range_m / max(self.pose_bins_xy - 1, 1)
        return max(1, math.floor(step_xy / self.bev_resolution_m + 1e-6))
