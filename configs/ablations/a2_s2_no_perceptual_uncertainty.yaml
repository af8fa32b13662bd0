# Table a2 S2: LA + GA without perceptual uncertainty (plain similarity matrix).
# Same model, training and data as configs/uvilar.yaml (its base) except the switches below.
base: ../uvilar.yaml
model:
  name: uvilar
  config:
    perceptual_uncertainty: false
