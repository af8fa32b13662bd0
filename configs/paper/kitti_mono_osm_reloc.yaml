# The paper's relocalization on KITTI with OpenStreetMap (§4, Table 2 "Ours-S"):
#   KITTI, the left colour camera, an OSM navigation map rasterized at 0.25 m; priors within ±30 m / ±30°
#   (the paper's reloc noise; the OrienterNet / Shi et al. split draws ±20 m / ±10°, inside it);
#   a 128 m × 128 m search area. Prepare the set with
#     uvilar datasets prepare kitti --root KITTI_RAW --drive ... --store karlsruhe.zarr --noise reloc \
#         --crop-size-m 128 --out SET   (test sets: --split-file test1_files.txt --crop-size-m 128)
#   (crop_size_m = 128 is the data's).
# Sizes the paper does not state are literature values (named per line).
base: _paper_model.yaml
model:
  name: uvilar
  config:
    # ResNet-34 (OrienterNet: ResNet-101; the deepest trunk uvilar/model/backbone.py builds);
    # pretrained_backbone: /path/resnet34-b627a593.pth
    backbone_blocks: [3, 4, 6, 3]
    backbone_width: 64
    pretrained_backbone: null
    dim: 128                        # OrienterNet's latent_dim 128
    # OrienterNet's BEV: 32 m ahead (z_max), ±32 m across (x_max), 0.5 m cells → 64 × 128 cells
    bev_resolution_m: 0.5
    bev_x_range_m: [0.0, 32.0]
    bev_y_range_m: [-32.0, 32.0]
    # histograms over ±32 m / ±32° (cover ±30 m / ±30°; OrienterNet's KITTI max_init_error is 32 m)
    # in 2 m / 4° bins; refinement window ±4 m / ±8°
    pose_range_m: 32.0
    pose_range_deg: 32.0
    pose_bins_xy: 33
    pose_bins_yaw: 17
    # Association cells: 1 m, half the 2 m coarse bin: 32 × 64 visual × 128 × 128 map cells, 34 M
    # scores a sample; its batch-1 training step takes 3.7 GB here (2.7 GB at 2 m; the configs/paper/
    # rule: the finest cell that fits in ~8 GB; benchmarks/bench_scale.py): fp32 0.7 GB + 3.0 GB a
    # sample, a batch of 21 on an 80 GB GPU with 20 % kept free. On an 80 GB GPU, assoc_cell_m: 0.5
    # (the BEV's resolution, 0.54 G scores a sample) costs ~18.6 GB a sample: a batch of 3
    # (benchmarks/results/scale/results.md, extrapolated from the 1 m and 2 m steps).
    assoc_cell_m: 1.0
train:
  batch_size: 8                     # per GPU (OrienterNet trains KITTI at 9 a GPU); at most 21 on 80 GB
data:
  image_size: [160, 448]            # OrienterNet's KITTI input: resize_image [448, 160] at a 256 px focal length
  max_cameras: 1
