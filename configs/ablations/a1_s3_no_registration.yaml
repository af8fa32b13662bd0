# Table a1 S3: PU-guided association without LU-guided registration (coarse pose is the output).
# Same model, training and data as configs/uvilar.yaml (its base) except the switches below.
base: ../uvilar.yaml
model:
  name: uvilar
  config:
    registration: false
