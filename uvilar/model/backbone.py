"""Visual encoder: a ResNet (BasicBlock) + FPN, with torchvision-compatible parameter names.

The ResNet part names its parameters exactly as ``torchvision.models.resnet18/34`` do
(``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer1.0.downsample.0``, …) so that ImageNet
weights saved by torchvision (``resnet18-f37072fd.pth``) load from a local file with
:func:`load_resnet_weights`; torchvision itself is not needed and nothing is downloaded.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uvilar.errors import UvilarError


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        result: Tensor = self.relu(out + identity)
        return result


class ResNet(nn.Module):
    """ResNet trunk. blocks=(2,2,2,2), base_width=64 is torchvision's resnet18; (3,4,6,3) resnet34."""

    def __init__(self, blocks: tuple[int, int, int, int] = (2, 2, 2, 2), base_width: int = 64) -> None:
        super().__init__()
        w = base_width
        self.conv1 = nn.Conv2d(3, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.channels = (w, 2 * w, 4 * w, 8 * w)
        layers = []
        in_ch = w
        for k, (n, out_ch) in enumerate(zip(blocks, self.channels, strict=True)):
            stride = 1 if k == 0 else 2
            mods = [BasicBlock(in_ch, out_ch, stride)] + [BasicBlock(out_ch, out_ch) for _ in range(n - 1)]
            layers.append(nn.Sequential(*mods))
            in_ch = out_ch
        self.layer1, self.layer2, self.layer3, self.layer4 = layers

    def forward(self, x: Tensor) -> list[Tensor]:
        """x: [B, 3, H, W] → features at strides 4, 8, 16, 32."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        c1 = self.layer1(x)
        c2 = self.layer2(c1)
        c3 = self.layer3(c2)
        c4 = self.layer4(c3)
        return [c1, c2, c3, c4]


class ResNetFPN(nn.Module):
    """ResNet + top-down FPN; returns one feature map at ``out_stride`` (8 or 16)."""

    def __init__(self, blocks: tuple[int, int, int, int], base_width: int, out_dim: int, out_stride: int = 8) -> None:
        super().__init__()
        if out_stride not in (4, 8, 16):
            raise UvilarError(f"backbone out_stride must be 4, 8 or 16, got {out_stride}")
        self.resnet = ResNet(blocks, base_width)
        self.first_level = {4: 0, 8: 1, 16: 2}[out_stride]
        chans = self.resnet.channels[self.first_level :]
        self.lateral = nn.ModuleList([nn.Conv2d(c, out_dim, 1) for c in chans])
        self.smooth = nn.Sequential(
            nn.Conv2d(out_dim, out_dim, 3, 1, 1, bias=False), nn.BatchNorm2d(out_dim), nn.ReLU(inplace=True)
        )
        self.out_dim = out_dim

    def forward(self, images: Tensor) -> Tensor:
        """images: [B, 3, H, W] → [B, out_dim, H / out_stride, W / out_stride]."""
        feats = self.resnet(images)[self.first_level :]
        out = self.lateral[-1](feats[-1])
        for lat, f in zip(reversed(self.lateral[:-1]), reversed(feats[:-1]), strict=True):
            out = F.interpolate(out, size=f.shape[-2:], mode="bilinear", align_corners=False) + lat(f)
        result: Tensor = self.smooth(out)
        return result


def load_resnet_weights(resnet: ResNet, path: str | Path) -> None:
    """Load a torchvision ResNet state dict (``.pth``) into ``resnet``; ``fc.*`` is ignored.

    Raises UvilarError naming missing / unexpected / mis-shaped keys when the file does not fit
    (e.g. a resnet50 file for a BasicBlock trunk).
    """
    path = Path(path)
    if not path.is_file():
        raise UvilarError(f"pretrained weights {path} not found; give a local torchvision ResNet .pth file")
    from uvilar.io import open_input

    open_input(path, "checkpoint", "pretrained weights").close()  # a regular file of a bounded size, not a FIFO
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    state = {k.removeprefix("module."): v for k, v in state.items() if not k.startswith("fc.")}
    own = resnet.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or unexpected or shapes:
        raise UvilarError(
            f"{path} does not fit the backbone (blocks/base_width): missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}, wrong shape {shapes[:5]}; use a torchvision resnet18 file "
            "with backbone_blocks [2,2,2,2] or resnet34 with [3,4,6,3], base width 64"
        )
    resnet.load_state_dict(state, strict=True)
