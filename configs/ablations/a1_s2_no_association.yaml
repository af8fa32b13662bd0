# Table a1 S2: LU-guided registration without PU-guided association (no PU, GA or LA).
# The paper ran Tables a1–a3 "using multi-view images" on nuScenes with its HD map: the same model,
# training and data as configs/paper/nuscenes_6cam_hdmap_fine.yaml (its base) except the switches below.
# (benchmarks/bench_accuracy.py reads only the switches of model.config, at its own demo size.)
base: ../paper/nuscenes_6cam_hdmap_fine.yaml
model:
  name: uvilar
  config:
    association: false
