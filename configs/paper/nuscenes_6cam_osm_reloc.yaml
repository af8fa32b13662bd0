# The paper's relocalization on nuScenes with OpenStreetMap (§4, Table 3 "Ours-M"):
#   nuScenes, six cameras, an OSM navigation map rasterized at 0.25 m; priors within ±30 m / ±30°;
#   a 128 m × 128 m search area. Prepare the set with
#     uvilar datasets prepare nuscenes --dataroot DATAROOT --version v1.0-trainval --cameras all \
#         --store LOCATION=OSM_STORE.zarr ... --noise reloc --crop-size-m 128 --out SET
#   (crop_size_m = 128 is the data's).
# Sizes the paper does not state are literature values (named per line).
base: _paper_model.yaml
model:
  name: uvilar
  config:
    # ResNet-34 (see nuscenes_6cam_hdmap_fine.yaml); pretrained_backbone: /path/resnet34-b627a593.pth
    backbone_blocks: [3, 4, 6, 3]
    backbone_width: 64
    pretrained_backbone: null
    dim: 128                        # OrienterNet's latent_dim 128
    # OrienterNet's BEV reach of 32 m (z_max = x_max = 32 m, 0.5 m cells), all around for six cameras:
    # 64 m × 64 m → 128 × 128 cells
    bev_resolution_m: 0.5
    bev_x_range_m: [-32.0, 32.0]
    bev_y_range_m: [-32.0, 32.0]
    # histograms over ±32 m / ±32° (cover the ±30 m / ±30° noise) in 2 m / 4° bins, as configs/uvilar_reloc.yaml;
    # refinement window two bins (±4 m / ±8°)
    pose_range_m: 32.0
    pose_range_deg: 32.0
    pose_bins_xy: 33
    pose_bins_yaw: 17
    # Association cells: the coarse bin, 2 m (the default for 2 m bins): 32 × 32 visual × 64 × 64 map
    # cells, 4.2 M scores a sample. Its batch-1 training step takes 8.1 GB here (fp32: 0.7 GB + 7.4 GB a
    # sample, more than the fine config's 4.5 GB: 2.3× its visual cells, 128 × 128; an 80 GB GPU with 20 % kept free
    # fits a batch of 8). Memory ∝ B·Nv·Nm: at 1 m (16×) the batch-1 step took 10.6 GB, more than the ~8 GB
    # configs/paper/ allows itself on this shared 24 GB machine (benchmarks/bench_scale.py). On an 80 GB
    # GPU, assoc_cell_m: 0.5 (the BEV's resolution, 256× the 2 m similarity, 1.1 G scores a sample) costs
    # ~50 GB a sample: a batch of 1 (benchmarks/results/scale/results.md, extrapolated from 2 m and 1 m).
    assoc_cell_m: 2.0
train:
  batch_size: 8                     # per GPU; bench_scale: at most 8 on 80 GB at 2 m cells
data:
  image_size: [256, 704]            # BEVDet / BEVDepth / BEVFusion's nuScenes input
  max_cameras: null
