"""The localization models: U-ViLAR (the paper) and the template-matching baseline, as plugins.

Where each part of the paper lives (section and equation numbers of U-ViLAR, Figure 2 is
:mod:`~uvilar.model.uvilar_model`):

=====================================  ===========================  ==========================================
paper                                  module                       what
=====================================  ===========================  ==========================================
§3.1 BEV feature extraction            :mod:`.backbone`             ResNet + FPN image encoder
                                       :mod:`.view_transform`       image features → visual BEV (pillars,
                                                                    deformable spatial cross-attention)
                                       :mod:`.map_encoder`          U-Net on the rasterized map crop
                                       :mod:`.frontend`             the three above, shared by both models
§3.1 fusion, eqs. 1–2                  :mod:`.fusion`               alternating self-/cross-attention
§3.2 PU-guided association, eq. 3      :mod:`.association`          :class:`PerceptualUncertainty` (U_P)
  eqs. 4–7 (global association)                                     :class:`GlobalAssociation`, soft targets
  eqs. 8–9 (local association)                                      :class:`LocalAssociation`
§3.3 LU-guided registration, eq. 10    :mod:`.registration`         :class:`PoseDecoder` (votes → joint →
                                                                    histograms), entropies U_d
  eq. 11 (pose prior)                                               :meth:`Registration.joint_prior`
  eqs. 12–14 (cost volume, fine pose)                               :meth:`Registration.cost` / ``refine``
the model (Figure 2), its losses       :mod:`.uvilar_model`         :class:`UViLAR` (forward, loss, predict)
its settings, the ablation switches    :mod:`.uvilar_config`        :class:`UViLARConfig` (Tables a1–a3)
the baseline (OrienterNet-style)       :mod:`.baseline`             exhaustive rotated-template matching
=====================================  ===========================  ==========================================

Shared pieces: :mod:`.warp` (SE(2) warps of BEV grids in the crop conventions), :mod:`.layers`
(:class:`PositiveScale`), :mod:`.diagnostics` (correction slopes per stage). The plugin API —
what ``uvilar train | infer | evaluate`` need of a model — is :mod:`.contract`; plugins are found
by entry point (group ``uvilar.models``) in :mod:`.registry`.

This package imports nothing itself: ``import uvilar.model.registry`` does not build torch modules.
"""
