"""The registration's export-only forms (what the ONNX graph computes instead of the eager model's
data-dependent steps) give the eager model's values: the parity of the whole graph rests on them."""

from __future__ import annotations

import math

import pytest
import torch

from uvilar.model.registration import PoseDecoder


def vote_case(map_hw: int, cells: int, seed: int) -> dict[str, object]:
    """Random association rows of ``cells`` cells of a front BEV over a ``map_hw``² map (1 m cells)
    and weights with some cells unseen (0), for 2 frames; the demo's 17 × 17 × 9 pose bins."""
    g = torch.Generator().manual_seed(seed)
    points = torch.stack([torch.rand(cells, generator=g) * 32, torch.rand(cells, generator=g) * 32 - 16], -1)
    log_p = torch.log_softmax(3 * torch.randn(2, cells, map_hw * map_hw, generator=g), -1)
    weights = torch.rand(2, cells, generator=g) * (torch.rand(2, cells, generator=g) > 0.2)
    bins = torch.linspace(-4.0, 4.0, 17)
    return {
        "log_p": log_p,
        "map_hw": map_hw,
        "vis_points_m": points,
        "weights": weights,
        "cx": bins,
        "cy": bins.clone(),
        "cyaw": torch.linspace(-math.radians(4), math.radians(4), 9),
    }


@pytest.mark.parametrize("map_hw", [80, 20])  # a window smaller than the map, and the whole map
@pytest.mark.parametrize("debias", [True, False])
def test_separable_votes_equal_the_sampled_votes(map_hw: int, debias: bool) -> None:
    case = vote_case(map_hw, 300, seed=map_hw)
    decoder = PoseDecoder(9)
    ref = decoder.votes(**case, map_resolution_m=torch.ones(2), debias=debias)  # type: ignore[arg-type]
    got = decoder.votes_export(**case, resolution_m=1.0, debias=debias)  # type: ignore[arg-type]
    assert got.shape == ref.shape == (2, 9, 17, 17)
    assert (got - ref).abs().max() < 1e-4 * ref.abs().max()
    # the curvature correction is in it: plain bilinear votes differ by far more than the rounding
    other = decoder.votes_export(**case, resolution_m=1.0, debias=not debias)  # type: ignore[arg-type]
    assert (other - ref).abs().max() > 100 * (got - ref).abs().max()
