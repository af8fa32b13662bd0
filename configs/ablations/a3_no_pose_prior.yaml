# Table a3 w/o PDP: registration without the pose-distribution prior (no λ, γ terms).
# Same model, training and data as configs/uvilar.yaml (its base) except the switches below.
base: ../uvilar.yaml
model:
  name: uvilar
  config:
    pose_prior: false
