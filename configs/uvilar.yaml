# U-ViLAR, monocular, mid-sized: a workstation GPU or a patient CPU. The paper-sized configs are
# configs/paper/ (README "Paper-scale configs"); the CPU budget is configs/demo/.
# How the settings scale (B = batch, Nv = visual BEV cells, Nm = map BEV cells):
#   data.image_size         backbone time ∝ H·W·cameras
#   bev_*_range_m / bev_resolution_m   Nv = (range / res)²; view transform ∝ Nv·pillars·points
#   map crop (set's crop_size_m) / bev_resolution_m   Nm = (crop / res)²
#   similarity matrix & soft targets   memory ∝ B·Nv·Nm   (32×32 × 120×120 cells ≈ 15 M floats/sample)
#   fusion attention        memory ∝ cells² / fusion_kv_stride²
#   pose decoder votes      ∝ B·Nv·pose_bins_xy²·pose_bins_yaw (one yaw bin at a time)
#   registration cost       memory ∝ B·dim·Nv·cand_xy²·cand_yaw (one yaw candidate at a time)
model:
  name: uvilar
  config:
    backbone_blocks: [2, 2, 2, 2]   # torchvision resnet18 layout: pretrained_backbone can load its .pth
    backbone_width: 64
    pretrained_backbone: null       # e.g. /path/resnet18-f37072fd.pth (local file, nothing is downloaded)
    dim: 64
    bev_resolution_m: 1.0
    bev_x_range_m: [0.0, 32.0]
    bev_y_range_m: [-16.0, 16.0]
    pose_range_m: 8.0               # must cover the set's search_radius_m (fine preset: 2 m)
    pose_range_deg: 8.0
    cand_xy: 7
    cand_yaw: 5
    registration_cost: per_cell     # eqs. 12–13 as written (README "The paper and this code")
    registration_gamma: scene       # eq. 14's γ from the scene's entropies
train:
  epochs: 20
  batch_size: 2                     # B; similarity, vote and cost memory ∝ B (≈ 2.5 GB peak at B = 2 on CPU)
  optimizer: adamw
  lr: 3.0e-4
  weight_decay: 0.01
  lr_schedule: cosine
  warmup_steps: 200
  grad_clip_norm: 5.0
  amp: true                         # mixed precision on CUDA only
  checkpoint_every_steps: 200
data:
  image_size: [128, 256]
  map_resolution_m: 0.5             # crops at 0.5 m/px; null = the store's 0.25 m (4× map-encoder cost)
  max_cameras: 1                    # the front camera
  train_augment: true
