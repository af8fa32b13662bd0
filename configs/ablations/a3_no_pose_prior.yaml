# Table a3 w/o PDP: registration without the pose-distribution prior (no λ, γ terms).
# The paper ran Tables a1–a3 "using multi-view images" on nuScenes with its HD map: the same model,
# training and data as configs/paper/nuscenes_6cam_hdmap_fine.yaml (its base) except the switches below.
# (benchmarks/bench_accuracy.py reads only the switches of model.config, at its own demo size.)
base: ../paper/nuscenes_6cam_hdmap_fine.yaml
model:
  name: uvilar
  config:
    pose_prior: false
