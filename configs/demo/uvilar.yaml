# U-ViLAR at the demo's budget (scripts/demo.sh, benchmarks/bench_accuracy.py): a quarter-width ResNet,
# smaller BEV features and images, so that training from scratch takes minutes on a 2-core CPU.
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
    # At a few hundred CPU steps (benchmarks/results/accuracy/heading-experiments.md, same data):
    # the pose terms dominate the loss (v3) — the association terms shape the features but, weighted
    # as in the paper, slowed the pose; and the fusion (without positions in the cross-attention)
    # still costs lateral and heading at this budget (200 steps: 0.41 m / 0.98° with, 0.33 m / 0.92°
    # without), so it is off here. configs/uvilar.yaml keeps the paper's full model.
    fusion: false
    # the weighted mean over cells and one γ (the earlier registration; per_cell / scene are
    # configs/uvilar.yaml's and configs/paper/'s). At the CPU budget the per-cell cost trains worse:
    # 100 steps, 3 seeds, held-out Bayreuth (benchmarks/results/accuracy/seeds/results.md) lateral
    # MAE 0.90 ± 0.21 m vs 0.67 ± 0.26 m with the mean, orientation 1.05° vs 1.00°
    registration_cost: mean
    registration_gamma: global
    w_joint: 5.0
    w_posterior: 3.0
    w_ga: 0.2
    w_la: 0.1
    w_pu: 0.1
train:
  batch_size: 4
  lr: 1.0e-3
  warmup_steps: 20
  checkpoint_every_steps: 50
data:
  image_size: [96, 192]
  map_resolution_m: 1.0             # 64 m crops at 1 m/px: a quarter of the map-encoder cost
