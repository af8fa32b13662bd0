# U-ViLAR with six surround cameras (nuScenes), CPU-sized: smaller images, a vehicle-centred BEV.
model:
  name: uvilar
  config:
    backbone_blocks: [2, 2, 2, 2]
    backbone_width: 64
    dim: 64
    bev_resolution_m: 1.0
    bev_x_range_m: [-16.0, 16.0]    # surround view: the vehicle at the BEV centre
    bev_y_range_m: [-16.0, 16.0]
    pose_range_m: 8.0
    pose_range_deg: 8.0
    registration_cost: per_cell     # eqs. 12–13 as written (README "The paper and this code")
    registration_gamma: scene
train:
  epochs: 20
  batch_size: 2
  lr: 3.0e-4
  warmup_steps: 200
data:
  image_size: [96, 160]             # ×6 cameras
  map_resolution_m: 0.5
  max_cameras: null
