# %% [markdown]
# # uvilar quickstart: a tile store, a crop, a sample and a prediction
#
# Open this file in Jupyter (jupytext), VS Code or PyCharm: each `# %%` is a cell and the figures
# show inline. It also runs as a script (`python examples/quickstart.py`), writing the figures
# to `quickstart-*.png` instead.
#
# It reads what `bash scripts/demo.sh` writes under `out/`: the Monaco store, the simulated set
# and the U-ViLAR checkpoint. Point it elsewhere with `UVILAR_STORE`, `UVILAR_SET`,
# `UVILAR_CHECKPOINT` and `UVILAR_SPLIT`.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np
import torch

from uvilar.datasets.loader import LocalizationDataset, collate
from uvilar.engine.checkpoint import model_from_checkpoint
from uvilar.engine.config import DataConfig
from uvilar.engine.viz import map_rgb
from uvilar.maps.grid import vehicle_to_crop_pixel
from uvilar.maps.preview import composite
from uvilar.maps.store import open_store

STORE = os.environ.get("UVILAR_STORE", "out/monaco.zarr")
SET = os.environ.get("UVILAR_SET", "out/sim-monaco")
CHECKPOINT = os.environ.get("UVILAR_CHECKPOINT", "out/runs/uvilar/checkpoints/last.pt")
SPLIT = os.environ.get("UVILAR_SPLIT", "test")


def show(fig: "plt.Figure", name: str) -> None:
    """Inline in a notebook; a PNG beside the working directory when run as a script."""
    if plt.get_backend().lower() == "agg":
        fig.savefig(f"quickstart-{name}.png", dpi=90, bbox_inches="tight")
        print(f"wrote quickstart-{name}.png")
        plt.close(fig)
    else:
        plt.show()


# %% [markdown]
# ## 1. The tile store: per-class coverage rasters in zarr v3

# %%
store = open_store(STORE)
meta = store.metadata
print(
    f"{STORE}: {meta.crs}, {meta.grid.resolution_m} m/px, {store.num_classes} classes: {', '.join(store.class_names)}"
)

# %% [markdown]
# ## 2. A rotated crop around any pose (heading up, the pose at the centre)

# %%
first = LocalizationDataset(SET, split=SPLIT).samples[0]
x, y, yaw = (float(v) for v in first.frame.pose)
crop = store.crop(x, y, yaw, 80.0, resolution_m=0.25)  # uint8 [C, 320, 320]
print("crop", crop.shape, crop.dtype)
fig, ax = plt.subplots(figsize=(5, 5))
ax.imshow(composite(np.moveaxis(crop, 0, -1), store))
ax.set_title(f"80 m around ({x:.1f}, {y:.1f}), heading up")
show(fig, "crop")

# %% [markdown]
# ## 3. A sample: camera images, the map crop around the GNSS prior, the true pose in the crop

# %%
model, ckpt = model_from_checkpoint(CHECKPOINT)
data = DataConfig.from_dict(ckpt.get("data_config"))  # read the set as the model was trained on it
ds = LocalizationDataset(
    SET, split=SPLIT, image_size=data.image_size, map_resolution_m=data.map_resolution_m, max_cameras=data.max_cameras
)
item = ds[0]
image = item["images"][0].permute(1, 2, 0).numpy()
image = (image * np.array([0.229, 0.224, 0.225]) + np.array([0.485, 0.456, 0.406])).clip(0, 1)
fig, ax = plt.subplots(figsize=(8, 3))
ax.imshow(image)
ax.set_title(f"{item['frame_id']}: camera 0")
show(fig, "image")

# %% [markdown]
# ## 4. The model's pose and σ

# %%
with torch.no_grad():
    pred = model.predict(model(collate([item])))
pose, sigma = pred.pose_in_crop[0].numpy(), pred.sigma[0].numpy()
gt = item["gt_pose_in_crop"].numpy()
print(f"predicted {pose.round(2)} (σ {sigma.round(2)}), truth {gt.round(2)} — x, y m and yaw rad in the crop frame")
res = float(item["map_resolution_m"])
size = item["map"].shape[-1]
fig, ax = plt.subplots(figsize=(5, 5))
ax.imshow(map_rgb(item["map"].numpy()))
for p, colour, label in ((np.zeros(3), "black", "prior"), (gt, "tab:green", "truth"), (pose, "tab:red", "U-ViLAR")):
    i, j = vehicle_to_crop_pixel(float(p[0]), float(p[1]), size, res)
    ax.plot(j, i, "o", color=colour, label=label)
ax.legend(loc="lower right")
ax.set_title("map crop around the prior")
show(fig, "prediction")
