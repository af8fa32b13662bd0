# U-ViLAR at the demo's budget (scripts/demo.sh): a quarter-width ResNet, smaller BEV features
# and images, so that training from scratch takes minutes on a 2-core CPU. Same model otherwise.
base: ../uvilar.yaml
model:
  name: uvilar
  config:
    backbone_blocks: [1, 1, 1, 1]
    backbone_width: 32
    dim: 32
    la_dim: 16
    pose_range_m: 4.0               # covers the fine preset's ±2 m
    pose_range_deg: 4.0
train:
  batch_size: 4
  lr: 1.0e-3
  warmup_steps: 20
  checkpoint_every_steps: 50
data:
  image_size: [96, 192]
  map_resolution_m: 1.0             # 64 m crops at 1 m/px: a quarter of the map-encoder cost
