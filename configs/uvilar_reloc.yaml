# U-ViLAR for relocalization on navigation maps (the paper's OSM / `reloc` setting): priors up to
# ±30 m / ±30° (`--noise reloc`, or KITTI with the OrienterNet / Shi et al. split: ±20 m / ±10°).
# The pose histograms cover ±32 m / ±32° in 2 m / 4° bins; association and votes run on 2 m cells
# (assoc_cell_m: null = one bin), the refinement window is two bins (±4 m / ±8°).
base: uvilar.yaml
model:
  name: uvilar
  config:
    pose_range_m: 32.0
    pose_range_deg: 32.0
    pose_bins_xy: 33
    pose_bins_yaw: 17
