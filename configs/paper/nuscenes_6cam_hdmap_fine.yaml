# The paper's fine-grained localization (§4, Table 1 "Ours-M"; also the base of the ablations, Tables
# a1–a3, which the paper ran "using multi-view images" on nuScenes with its HD map):
#   nuScenes, six cameras, its HD map (expansion v1.3) rasterized at 0.25 m; priors within ±2 m / ±2°;
#   a 120 m × 120 m search region around the prior. Prepare the set with
#     uvilar datasets prepare nuscenes --dataroot DATAROOT --version v1.0-trainval --cameras all \
#         --store LOCATION=stores/nuscenes/LOCATION.zarr ... --noise fine --crop-size-m 120 --out SET
#   (crop_size_m = 120 is the data's; the model reads the crop's size from each batch).
# Sizes the paper does not state are literature values (named per line). Memory at these sizes and the
# largest batch for an 80 GB GPU: benchmarks/results/scale/results.md (benchmarks/bench_scale.py).
base: _paper_model.yaml
model:
  name: uvilar
  config:
    # ResNet-34 (the deepest BasicBlock trunk uvilar/model/backbone.py builds; BEVDet/BEVFormer use
    # ResNet-50/101, OrienterNet ResNet-101). ImageNet weights: a local torchvision file,
    # pretrained_backbone: /path/resnet34-b627a593.pth (nothing is downloaded).
    backbone_blocks: [3, 4, 6, 3]
    backbone_width: 64
    pretrained_backbone: null
    dim: 128                        # BEV channels: OrienterNet's latent_dim 128
    # the visual BEV: nuScenes HD-map perception's 60 m × 30 m (HDMapNet, VectorMapNet, MapTR:
    # x ±30 m along the vehicle, y ±15 m across) at OrienterNet's 0.5 m cells → 120 × 60 cells
    bev_resolution_m: 0.5
    bev_x_range_m: [-30.0, 30.0]
    bev_y_range_m: [-15.0, 15.0]
    # the pose histograms cover the ±2 m / ±2° noise with margin (and the synthetic sets' ±4 m / ±4°):
    # ±4 m in 0.5 m bins, ±4° in 1° bins; the refinement window is then ±1.5 m / ±3°
    pose_range_m: 4.0
    pose_range_deg: 4.0
    pose_bins_xy: 17
    pose_bins_yaw: 9
    # Association cells (GA similarity and soft targets, votes, the pooled fusion). Their memory ∝ B·Nv·Nm:
    # at the BEV's own 0.5 m cells (paper-literal) 7 200 visual × 57 600 map cells = 0.41 G scores a
    # sample (1.7 GB per fp32 copy): a batch-1 step of ~16.4 GB (extrapolated), too much for this shared
    # 24 GB CPU machine. The rule for
    # configs/paper/: the finest cell whose batch-1 training step fits in ~8 GB here (measured by
    # benchmarks/bench_scale.py: 5.1 GB at 1 m, 4.4 GB at 2 m; nuScenes reloc keeps 2 m, its 1 m takes 10.6 GB).
    # 1 m: 60 × 30 visual × 120 × 120 map cells, 26 M scores a sample; fp32 memory 0.7 GB + 4.5 GB a sample
    # → an 80 GB GPU (20 % kept free) fits a batch of 14.
    # On an 80 GB GPU, assoc_cell_m: 0.5 (the BEV's resolution) costs ~15.8 GB a sample, a batch of 4
    # (benchmarks/results/scale/results.md, extrapolated from the 1 m and 2 m steps).
    assoc_cell_m: 1.0
train:
  batch_size: 8                     # per GPU (BEVDet's 8 a GPU); bench_scale: at most 14 on 80 GB at 1 m cells
data:
  # BEVDet / BEVDepth / BEVFusion's nuScenes input: 900 × 1600 resized by 0.44 and cropped to 256 × 704
  # (BEVFormer-base uses the full 900 × 1600; -small 450 × 800)
  image_size: [256, 704]
  max_cameras: null                 # all six
