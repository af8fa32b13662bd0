# The template-matching baseline at the demo's budget: the same backbone and data as
# configs/demo/uvilar.yaml, so the two are trained and compared like for like.
base: ../baseline.yaml
model:
  name: template-matching
  config:
    backbone_blocks: [1, 1, 1, 1]
    backbone_width: 32
    dim: 32
    yaw_range_deg: 4.0
    num_rotations: 9
train:
  batch_size: 4
  lr: 1.0e-3
  warmup_steps: 20
  checkpoint_every_steps: 50
data:
  image_size: [96, 192]
  map_resolution_m: 1.0             # 64 m crops at 1 m/px: a quarter of the map-encoder cost
