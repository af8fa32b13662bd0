# U-ViLAR as the paper describes it: the shared base of configs/paper/*.yaml (each setting adds its
# sizes: images, cameras, backbone, BEV, pose ranges, association cells). These are the paper-faithful
# switches of UViLARConfig (uvilar/model/uvilar_config.py); configs/uvilar.yaml keeps this repository's
# own choices (scaled dot product, τ = 0.1, joint / posterior losses, search prior, quadratic sampling, …).
model:
  name: uvilar
  config:
    fusion: true                    # eqs. 1–2: alternating self- / cross-attention
    # eq. 4 as written: S = ⟨fv, fm⟩ (no 1/√D). At the CPU benchmark's sizes this with the fusion lost the
    # association in its first 10–21 steps on every seed (every similarity under eq. 5's ReLU: P uniform, no
    # gradient back; docs/model.md "eq. 4"); `ga_scaled_dot: true` kept it alive. Watch eq. 7 (`ga` in the
    # training log): pinned at log(map cells) means dead.
    ga_scaled_dot: false
    la_temperature: 1.0             # eq. 8 as written (the paper has no τ)
    pu_vote_weights: false          # U_P acts through S_uncert (eq. 5) and the loss (eq. 3) only
    search_prior: false             # no learned GNSS prior on the joint pose logits (not in the paper)
    coarse_regressor: mlp           # §3.3: the MLP on the concatenated histograms gives the coarse pose
    vote_sampling: bilinear         # plain bilinear sampling of log P
    registration_cost: per_cell     # eqs. 12–13: D_cost per visual cell, λ·P_uncert added to every cell
    registration_gamma: scene       # eq. 14: γ predicted from the histogram entropies U_d (eq. 10)
    w_joint: 0.0                    # the paper states only the histogram and pose objectives:
    w_posterior: 0.0                # no joint-volume or registration-posterior cross-entropy
# The paper gives no optimizer or schedule. BEVFormer's (AdamW, lr 2e-4, weight decay 0.01, cosine,
# 24 epochs); the warmup in steps, not epochs. Batch per GPU: see each setting.
train:
  optimizer: adamw
  lr: 2.0e-4
  weight_decay: 0.01
  lr_schedule: cosine
  warmup_steps: 500
  epochs: 24
  grad_clip_norm: 35.0              # BEVFormer's max_norm
  amp: true                         # CUDA only
  checkpoint_every_steps: 1000
data:
  map_resolution_m: 0.25            # §3.1: maps rasterized at 25 cm/pixel (the tile store's resolution)
  train_augment: true
