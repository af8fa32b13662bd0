# OrienterNet-style exhaustive template matching (the comparison baseline).
# Cost: FFT correlation ∝ B·num_rotations·dim·(Hm + T)² (T = template side ≈ 2·BEV reach / res).
model:
  name: template-matching
  config:
    backbone_blocks: [2, 2, 2, 2]
    backbone_width: 64
    dim: 32
    bev_resolution_m: 1.0
    bev_x_range_m: [0.0, 32.0]
    bev_y_range_m: [-16.0, 16.0]
    num_rotations: 17
    yaw_range_deg: 8.0              # cover the set's search_yaw_deg
train:
  epochs: 20
  batch_size: 2
  lr: 3.0e-4
  warmup_steps: 200
data:
  image_size: [128, 256]
  map_resolution_m: 0.5
  max_cameras: 1
