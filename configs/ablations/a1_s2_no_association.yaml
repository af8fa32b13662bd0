# Table a1 S2: LU-guided registration without PU-guided association (no PU, GA or LA).
# Same model, training and data as configs/uvilar.yaml (its base) except the switches below.
base: ../uvilar.yaml
model:
  name: uvilar
  config:
    association: false
