"""The batch contract between the dataset loader and model plugins.

A batch is a ``dict[str, Any]`` made by :func:`uvilar.datasets.loader.collate` (or any
loader that follows this contract). Keys, shapes ([B = batch, N = camera views]) and units:

``images``            float32 [B, N, 3, H, W]   RGB, normalized with IMAGENET_MEAN / IMAGENET_STD
``intrinsics``        float32 [B, N, 3, 3]      pixel intrinsics of the *resized* images
``cam_to_vehicle``    float32 [B, N, 4, 4]      camera → vehicle transform; camera frame is
                                                OpenCV (x right, y down, z forward), vehicle
                                                frame x forward, y left, z up (metres)
``camera_valid``      bool    [B, N]            False for padded views (fewer cameras)
``map``               float32 [B, C, S, S]      tile-store crop around the *prior* pose, in the
                                                prior's heading-up crop frame (uvilar.maps.grid),
                                                coverage scaled to [0, 1]
``map_valid``         bool    [B, S, S]         False where the crop falls outside the map
``map_resolution_m``  float32 [B]               metres per crop pixel
``gt_pose_in_crop``   float32 [B, 3]            ground-truth vehicle pose (x fwd m, y left m,
                                                yaw rad) in the prior's vehicle frame, i.e. the
                                                correction the model must predict
``prior_pose``        float64 [B, 3]            prior (x, y, yaw) in the store CRS
``gt_pose``           float64 [B, 3]            ground truth (x, y, yaw) in the store CRS
``search_radius_m``   float32 [B]               half-size of the translation search region
``search_yaw_rad``    float32 [B]               half-range of the yaw search region
``frame_id``          list[str]                 stable id of each frame

Optional keys (:data:`OPTIONAL_KEYS`):

``has_gt``            bool    [B]               False where the frame has no ground truth (a
                                                GNSS log without it): its ``gt_pose`` and
                                                ``gt_pose_in_crop`` are NaN. Absent: every frame
                                                has it (:func:`gt_mask`). Models may read the
                                                ground truth in training only (``loss``, and
                                                ``forward`` in train mode), which refuses such data.

Models return poses in the same crop frame as ``gt_pose_in_crop``; :func:`to_world`
maps them back to the store CRS.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uvilar.geometry import compose

if TYPE_CHECKING:
    import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

Batch = dict[str, Any]

REQUIRED_KEYS = (
    "images",
    "intrinsics",
    "cam_to_vehicle",
    "camera_valid",
    "map",
    "map_valid",
    "map_resolution_m",
    "gt_pose_in_crop",
    "prior_pose",
    "gt_pose",
    "search_radius_m",
    "search_yaw_rad",
    "frame_id",
)

OPTIONAL_KEYS = ("has_gt",)


def gt_mask(batch: Batch) -> torch.Tensor:
    """bool [B]: which frames of the batch have ground truth (all, when ``has_gt`` is absent)."""
    import torch

    if "has_gt" in batch:
        return torch.as_tensor(batch["has_gt"], dtype=torch.bool)
    return torch.ones(len(batch["frame_id"]), dtype=torch.bool)


def to_world(prior_pose: ArrayLike, pose_in_crop: ArrayLike) -> NDArray[np.float64]:
    """Pose in the prior's crop frame [..., 3] → world pose [..., 3] in the store CRS."""
    return compose(prior_pose, pose_in_crop)
