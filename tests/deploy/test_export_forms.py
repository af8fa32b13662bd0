"""The registration's export-only forms (what the ONNX graph computes instead of the eager model's
data-dependent steps) give the eager model's values: the parity of the whole graph rests on them."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from uvilar.model.registration import PoseDecoder, Registration, separable_vote_weights, warped_distances
from uvilar.model.warp import se2_apply


def vote_case(map_hw: int, cells: int, seed: int, wide: bool = False) -> dict[str, object]:
    """Random association rows of ``cells`` cells of a front BEV over a ``map_hw``² map (1 m cells)
    and weights with some cells unseen (0), for 2 frames; the demo's 17 × 17 × 9 pose bins over ±4 m
    and ±4° (``wide``: the paper's relocalization search, 33 × 33 × 17 bins over ±32 m and ±32°)."""
    g = torch.Generator().manual_seed(seed)
    points = torch.stack([torch.rand(cells, generator=g) * 32, torch.rand(cells, generator=g) * 32 - 16], -1)
    log_p = torch.log_softmax(3 * torch.randn(2, cells, map_hw * map_hw, generator=g), -1)
    weights = torch.rand(2, cells, generator=g) * (torch.rand(2, cells, generator=g) > 0.2)
    reach, n_xy, n_yaw = (32.0, 33, 17) if wide else (4.0, 17, 9)
    bins = torch.linspace(-reach, reach, n_xy)
    return {
        "log_p": log_p,
        "map_hw": map_hw,
        "vis_points_m": points,
        "weights": weights,
        "cx": bins,
        "cy": bins.clone(),
        "cyaw": torch.linspace(-math.radians(reach), math.radians(reach), n_yaw),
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


def test_a_wide_search_samples_its_votes() -> None:
    """Where the interpolation matrices would outweigh sampling (their windows grow with the search
    range), the graph samples the votes, and they are the eager votes all the same."""
    narrow, wide = vote_case(80, 300, seed=5), vote_case(80, 300, seed=5, wide=True)
    for case, separable in ((narrow, True), (wide, False)):
        points, cx, cy, cyaw = (case[k] for k in ("vis_points_m", "cx", "cy", "cyaw"))
        assert isinstance(points, torch.Tensor) and isinstance(cx, torch.Tensor)
        assert isinstance(cy, torch.Tensor) and isinstance(cyaw, torch.Tensor)
        assert (separable_vote_weights(points, cx, cy, cyaw, 80, 1.0, None) is not None) == separable
    decoder = PoseDecoder(17)
    ref = decoder.votes(**wide, map_resolution_m=torch.ones(2))  # type: ignore[arg-type]
    got = decoder.votes_export(**wide, resolution_m=1.0)  # type: ignore[arg-type]
    assert got.shape == ref.shape == (2, 17, 33, 33)
    assert (got - ref).abs().max() < 1e-4 * ref.abs().max()


def test_cell_major_distances_equal_the_sampled_costs() -> None:
    """The refinement's export form (:func:`warped_distances`: inner products and gathers at each
    cell's candidate positions) gives the eager costs and the nearest-cell validity of
    :meth:`Registration.cell_costs`, for cells inside, across and outside the map crop."""
    g = torch.Generator().manual_seed(3)
    reg = Registration(
        8,
        bins_xy=17,
        bins_yaw=9,
        range_m=4.0,
        range_rad=math.radians(4),
        hist_sigma_bins=1.0,
        cand_xy=7,
        cand_yaw=5,
        refine_m=0.5,
        refine_rad=math.radians(0.5),
        use_refinement=True,
        use_prior=True,
    )
    b, dim, hm, nv = 2, 8, 40, 200
    fv = F.normalize(torch.randn(b, dim, nv, generator=g), dim=1)
    fv[:, :, :10] = 0  # cells without a feature
    fm = F.normalize(torch.randn(b, dim, hm, hm, generator=g), dim=1)
    fm[:, :, :3] = 0
    map_valid = (torch.rand(b, 1, hm, hm, generator=g) > 0.1).float()
    points = torch.stack([torch.rand(nv, generator=g) * 32, torch.rand(nv, generator=g) * 32 - 16], -1)
    cand = reg.candidates(torch.tensor([[1.3, -0.7, 0.02], [-2.0, 3.1, -0.05]]))
    ref_dist, ref_inside = reg.cell_costs(fv, fm, points, map_valid, torch.ones(b), cand)
    _, ds, hs, ws, _ = cand.shape
    pts = se2_apply(cand.reshape(b, 1, ds * hs * ws, 3), points.view(1, nv, 1, 2))
    dist, inside = warped_distances(fv, fm, map_valid, pts, 1.0)
    assert 0.2 < float(ref_inside.mean()) < 0.9  # the crop (±20 m) holds some of the cells, not all
    assert torch.equal(inside.transpose(1, 2).reshape_as(ref_inside), ref_inside)
    assert (dist.transpose(1, 2).reshape_as(ref_dist) - ref_dist).abs().max() < 1e-5
