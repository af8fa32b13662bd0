# Table a1 S4: neither PU-guided association nor LU-guided registration.
# Same model, training and data as configs/uvilar.yaml (its base) except the switches below.
base: ../uvilar.yaml
model:
  name: uvilar
  config:
    association: false
    registration: false
