# Table a2 S3: GA + PU without local association.
# Same model, training and data as configs/uvilar.yaml (its base) except the switches below.
base: ../uvilar.yaml
model:
  name: uvilar
  config:
    local_association: false
