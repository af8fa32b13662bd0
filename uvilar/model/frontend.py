"""The BEV front end shared by U-ViLAR and the template-matching baseline (paper §3.1).

* :class:`BEVConfig` — the image encoder, the visual BEV grid and the map encoder's settings,
  the fields every BEV model's config starts with (each model's config inherits them).
* :class:`BEVModel` — a :class:`~uvilar.model.contract.LocalizationModel` that owns the three
  encoders as ``backbone``, ``view`` and ``map_encoder`` (checkpoint keys) and turns a batch
  into the two BEVs the models compare:

  ================  ==============================  =========================================
  method            returns                         what
  ================  ==============================  =========================================
  ``visual_bev``    fv [B, D, Hv, Wv], vis [B, Hv,   ResNet-FPN features of each camera lifted
                    Wv] bool                        onto the vehicle-frame grid (pillars)
  ``map_grid``      Hm (int), res [B] (m)           the map-feature grid: the crop resampled
                                                    to ``bev_resolution_m`` cells
  ``map_bev``       fm [B, D, Hm, Hm]               the map encoder on the rasterized crop
  ``map_valid_bev`` [B, 1, Hm, Hm] bool             crop cells inside the tile store's extent
  ================  ==============================  =========================================

Both models build their encoders here so that a comparison between them isolates the matching
(U-ViLAR's association + registration vs exhaustive correlation), not the front end.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uvilar.batch import Batch
from uvilar.errors import UvilarError
from uvilar.model.backbone import ResNetFPN, load_resnet_weights
from uvilar.model.contract import LocalizationModel, ModelConfig, exporting
from uvilar.model.map_encoder import MapEncoder
from uvilar.model.view_transform import ViewTransform


@dataclass(frozen=True)
class BEVConfig(ModelConfig):
    """The front end's settings (the first fields of U-ViLAR's and the baseline's configs)."""

    # --- image encoder; (2,2,2,2)/64 is torchvision resnet18 (cost ∝ H·W·width²·blocks)
    backbone_blocks: tuple[int, int, int, int] = (2, 2, 2, 2)
    backbone_width: int = 64
    backbone_stride: int = 8  # FPN output stride; 8 → 16×32 features for 128×256 images
    pretrained_backbone: str | None = None  # local torchvision ResNet .pth; nothing is downloaded
    dim: int = 64  # BEV feature channels D (memory of similarity/cost ∝ D)
    # --- visual BEV grid (vehicle frame); Nv = cells, similarity memory ∝ Nv·Nm
    bev_resolution_m: float = 1.0  # also the map-feature resolution
    bev_x_range_m: tuple[float, float] = (0.0, 32.0)  # forward extent (use (-16, 16) for 6 cameras)
    bev_y_range_m: tuple[float, float] = (-16.0, 16.0)
    pillar_heights_m: tuple[float, ...] = (0.0, 0.5, 1.5)  # reference-point heights, vehicle z up
    points_per_pillar: int = 2  # learned offsets per reference point (cost ∝ N·Nv·Z·P)
    view_layers: int = 1
    view_offset_scale: float = 0.05  # max learned offset, in normalized image units
    view_offsets: bool = True
    # --- map encoder; map_resolution_m (m/px of the tile store crops) is filled from the data
    map_resolution_m: float | None = None
    map_width: int = 16  # full-resolution channels (cost ∝ crop_px²·map_width²)
    map_levels: int = 4  # must reach map_res → bev_res (2^(levels−1) ≥ bev_res / map_res)

    def __post_init__(self) -> None:
        """Front-end values that would only fail inside a forward pass fail here, by name."""
        name = type(self).__name__

        def bad(field: str, why: str) -> UvilarError:
            return UvilarError(f"{name}.{field} = {getattr(self, field)!r}: {why}")

        for f in ("backbone_width", "dim", "points_per_pillar", "view_layers", "map_width", "map_levels"):
            if getattr(self, f) < 1:
                raise bad(f, "must be ≥ 1")
        if self.backbone_stride not in (4, 8, 16, 32):
            raise bad("backbone_stride", "must be one of 4, 8, 16, 32 (an FPN level)")
        if any(b < 1 for b in self.backbone_blocks):
            raise bad("backbone_blocks", "every stage needs at least one block")
        if not self.bev_resolution_m > 0:
            raise bad("bev_resolution_m", "must be > 0")
        for f in ("bev_x_range_m", "bev_y_range_m"):
            lo, hi = getattr(self, f)
            if not hi > lo:
                raise bad(f, "must be (low, high) with high > low")
        if not self.pillar_heights_m:
            raise bad("pillar_heights_m", "needs at least one height")
        if self.map_resolution_m is not None and not self.map_resolution_m > 0:
            raise bad("map_resolution_m", "must be > 0 (it comes from the data)")

    def bev_shape(self) -> tuple[int, int]:
        """(Hv, Wv): cells of the visual BEV grid."""
        (x0, x1), (y0, y1), r = self.bev_x_range_m, self.bev_y_range_m, self.bev_resolution_m
        return round((x1 - x0) / r), round((y1 - y0) / r)


class BEVModel(LocalizationModel):
    """A localization model on the shared BEV front end (see the module docstring)."""

    config: BEVConfig
    confidence: nn.Conv2d | None
    # the visual BEV cells an exported graph keeps (bool [Hv·Wv], set by uvilar.deploy before tracing
    # with :meth:`set_export_cells`; None: all); a plain attribute, not in the state dict
    export_cells: Tensor | None = None
    export_cell_index: Tensor | None = None

    def __init__(self, config: BEVConfig, confidence: bool = False) -> None:
        """``confidence``: also a per-cell confidence head on the visual BEV (a 1×1 conv, logits
        [B, 1, Hv, Wv]) as ``confidence``, built right after the view transform."""
        if config.in_channels is None:
            raise UvilarError(
                f"{type(config).__name__}.in_channels is unset; it comes from the tile store's class count"
            )
        if config.map_resolution_m is None:
            raise UvilarError(
                f"{type(config).__name__}.map_resolution_m is unset; it comes from the data's map_resolution_m"
            )
        super().__init__(config)
        c = config
        (_, x1), (_, y1), r = c.bev_x_range_m, c.bev_y_range_m, c.bev_resolution_m
        self.hv, self.wv = c.bev_shape()
        self.backbone = ResNetFPN(c.backbone_blocks, c.backbone_width, c.dim, c.backbone_stride)
        if c.pretrained_backbone:
            load_resnet_weights(self.backbone.resnet, c.pretrained_backbone)
        self.view = ViewTransform(
            c.dim,
            self.hv,
            self.wv,
            x1,
            y1,
            r,
            c.pillar_heights_m,
            c.points_per_pillar,
            c.view_layers,
            c.view_offset_scale,
            c.view_offsets,
        )
        self.confidence = nn.Conv2d(c.dim, 1, 1) if confidence else None
        self.map_encoder = MapEncoder(
            int(config.in_channels),
            c.dim,
            c.map_width,
            c.map_levels,
            MapEncoder.level_for(float(config.map_resolution_m), r),
        )

    def visual_bev(self, batch: Batch) -> tuple[Tensor, Tensor]:
        """Images [B, N, 3, H, W] → visual BEV features [B, D, Hv, Wv] and visibility [B, Hv, Wv]."""
        images = batch["images"]
        b, n = images.shape[:2]
        feats = self.backbone(images.flatten(0, 1))
        feats = feats.view(b, n, *feats.shape[1:])
        result: tuple[Tensor, Tensor] = self.view(
            feats, batch["intrinsics"], batch["cam_to_vehicle"], batch["camera_valid"], tuple(images.shape[-2:])
        )
        return result

    def camera_cells(self, batch: Batch) -> Tensor:
        """The visual BEV cells some valid camera of each frame sees (the ``visible`` of
        :meth:`visual_bev`, from the cameras alone: no image is read) → [B, Hv, Wv] bool."""
        _, valid = self.view.project(
            batch["intrinsics"], batch["cam_to_vehicle"], batch["camera_valid"], tuple(batch["images"].shape[-2:])
        )
        return valid.any(-1).any(1).view(-1, self.hv, self.wv)

    def set_export_cells(self, cells: Tensor | None) -> None:
        """Keep only ``cells`` (bool [Hv, Wv] or [Hv·Wv]) of the visual BEV in an exported graph's
        matching (None: every cell). The cells a frame's cameras see must be among them for the graph
        to equal the eager model: the graph counts the others (``unseen_cells``) for the runtime."""
        if cells is None:
            self.export_cells = self.export_cell_index = None
            return
        flat = cells.reshape(-1).bool().cpu()
        if flat.numel() != self.hv * self.wv:
            raise ValueError(f"export cells: {flat.numel()} given for a {self.hv}×{self.wv} visual BEV")
        self.export_cells = flat
        self.export_cell_index = torch.nonzero(flat)[:, 0]

    def map_grid(self, batch: Batch) -> tuple[int, Tensor]:
        """Map-feature grid size Hm and resolution [B] (uniform over the batch)."""
        res = batch["map_resolution_m"].float()
        s = int(batch["map"].shape[-1])  # the crop size: fixed in an exported graph
        if exporting():  # an ONNX graph: the runtime checks the data against the metadata instead
            return round(s * float(self.config.map_resolution_m or 0) / self.config.bev_resolution_m), torch.full_like(
                res, self.config.bev_resolution_m
            )
        if not torch.allclose(res, res[0].expand_as(res)):
            raise UvilarError(f"map_resolution_m differs within a batch ({res.tolist()}); use one tile store per run")
        if abs(float(res[0]) - float(self.config.map_resolution_m or 0)) > 1e-6:
            raise UvilarError(
                f"batch map_resolution_m {float(res[0])} differs from the model's {self.config.map_resolution_m}; "
                "evaluate on data from a store with the training resolution"
            )
        hm_f = s * float(res[0]) / self.config.bev_resolution_m
        hm = round(hm_f)
        if abs(hm - hm_f) > 1e-3:
            raise UvilarError(
                f"map crop of {s} px at {float(res[0])} m is not a whole number of {self.config.bev_resolution_m} m "
                "BEV cells; choose a crop size that is a multiple of bev_resolution_m"
            )
        return hm, torch.full_like(res, self.config.bev_resolution_m)

    def map_bev(self, batch: Batch, hm: int) -> Tensor:
        """The rasterized crop [B, C, S, S] → map features [B, D, Hm, Hm]."""
        result: Tensor = self.map_encoder(batch["map"], hm)
        return result

    @staticmethod
    def map_valid_bev(batch: Batch, hm: int) -> Tensor:
        """The crop's validity mask at the map-feature grid → [B, 1, Hm, Hm] bool (a cell is valid
        where more than half of its pixels are)."""
        return F.adaptive_avg_pool2d(batch["map_valid"].float().unsqueeze(1), hm) > 0.5
