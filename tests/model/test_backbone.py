"""The ResNet backbone: torchvision-compatible names, loading a local ImageNet-style .pth."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from uvilar.errors import UvilarError
from uvilar.model.backbone import ResNet, ResNetFPN, load_resnet_weights

# parameter names and shapes of torchvision.models.resnet18().state_dict() (fc excluded)
TORCHVISION_RESNET18 = {
    "conv1.weight": (64, 3, 7, 7),
    "bn1.running_var": (64,),
    "layer1.0.conv1.weight": (64, 64, 3, 3),
    "layer1.1.bn2.bias": (64,),
    "layer2.0.downsample.0.weight": (128, 64, 1, 1),
    "layer2.0.downsample.1.running_mean": (128,),
    "layer3.1.conv2.weight": (256, 256, 3, 3),
    "layer4.0.conv1.weight": (512, 256, 3, 3),
    "layer4.1.bn2.num_batches_tracked": (),
}


def test_parameter_names_match_torchvision_resnet18() -> None:
    state = ResNet((2, 2, 2, 2), 64).state_dict()
    for name, shape in TORCHVISION_RESNET18.items():
        assert tuple(state[name].shape) == shape, name
    assert len(state) == 120  # torchvision resnet18 has 122 entries: these + fc.weight, fc.bias


def test_loads_a_local_torchvision_style_file(tmp_path: Path) -> None:
    src = ResNet((2, 2, 2, 2), 64)
    state = {k: v.clone() for k, v in src.state_dict().items()}
    state["fc.weight"], state["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    dst = ResNet((2, 2, 2, 2), 64)
    load_resnet_weights(dst, path)
    for k, v in src.state_dict().items():
        torch.testing.assert_close(dst.state_dict()[k], v)


def test_a_mismatched_file_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "resnet34.pth"
    torch.save(ResNet((3, 4, 6, 3), 64).state_dict(), path)
    with pytest.raises(UvilarError, match=r"does not fit the backbone.*unexpected \['layer1.2"):
        load_resnet_weights(ResNet((2, 2, 2, 2), 64), path)
    with pytest.raises(UvilarError, match="not found"):
        load_resnet_weights(ResNet(), tmp_path / "missing.pth")


def test_fpn_output_stride_and_channels() -> None:
    fpn = ResNetFPN((1, 1, 1, 1), 8, 16, out_stride=8)
    assert fpn(torch.randn(2, 3, 64, 96)).shape == (2, 16, 8, 12)
