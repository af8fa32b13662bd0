"""The paper-sized run configs (configs/paper/) and the ablations derived from them (configs/ablations/).

Each config is loaded through its ``base:`` chain, scaled down to a CPU test's size (32×64 images,
an 8-wide one-block ResNet, 16 channels, a 16 m BEV, a 32 m crop) keeping every switch, the map
resolution, the cameras and the association cell's multiple of the BEV cell, and trained one step
on a tiny synthetic batch. The paper's stated settings (§4 "Implementation Details": noise, search
region, maps at 25 cm, cameras) are asserted, so an edit that breaks them fails here.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml

from uvilar.datasets.loader import collate
from uvilar.engine.config import load_run_config, read_run_dict
from uvilar.engine.train import fill_from_data
from uvilar.model.registry import build_model
from uvilar.model.uvilar_config import UViLARConfig
from uvilar.sim.synthetic import SyntheticLocalizationDataset

REPO = Path(__file__).resolve().parents[1]
PAPER_DIR = REPO / "configs" / "paper"
PAPER = sorted(p for p in PAPER_DIR.glob("*.yaml") if not p.name.startswith("_"))
ABLATIONS = sorted((REPO / "configs" / "ablations").glob("*.yaml"))
FINE = PAPER_DIR / "nuscenes_6cam_hdmap_fine.yaml"

# the switches of UViLARConfig that follow the paper as written (configs/paper/_paper_model.yaml)
PAPER_SWITCHES: dict[str, Any] = {
    "registration_cost": "per_cell",
    "registration_gamma": "scene",
    "ga_scaled_dot": False,
    "la_temperature": 1.0,
    "w_joint": 0.0,
    "w_posterior": 0.0,
    "search_prior": False,
    "pu_vote_weights": False,
    "coarse_regressor": "mlp",
    "vote_sampling": "bilinear",
    "fusion": True,
}

# paper §4: (noise ± m, noise ± °, search region = the set's crop_size_m, cameras: None = all six)
PAPER_SETTINGS: dict[str, tuple[float, float, float, int | None]] = {
    "nuscenes_6cam_hdmap_fine": (2.0, 2.0, 120.0, None),
    "nuscenes_6cam_osm_reloc": (30.0, 30.0, 128.0, None),
    "kitti_mono_osm_reloc": (30.0, 30.0, 128.0, 1),
}

# the sizes a test replaces (every other key — the switches, loss weights, temperatures — is kept)
TINY_SIZES: dict[str, Any] = {
    "backbone_blocks": [1, 1, 1, 1],
    "backbone_width": 8,
    "pretrained_backbone": None,
    "dim": 16,
    "bev_resolution_m": 1.0,
    "pillar_heights_m": [0.0, 1.0],
    "map_width": 8,
    "fusion_heads": 2,
    "la_window_px": 4,
    "la_points": 8,
    "la_dim": 8,
    "pose_range_m": 4.0,
    "pose_range_deg": 4.0,
    "pose_bins_xy": 9,
    "pose_bins_yaw": 5,
    "cand_xy": 5,
    "cand_yaw": 3,
    "refine_range_m": None,
    "refine_range_deg": None,
    "cell_hidden": 4,
}
TINY_CROP_M = 32.0


def scaled_down(path: Path) -> tuple[dict[str, Any], int, float]:
    """(model config, cameras, map resolution) of ``path`` at a CPU test's size."""
    run = load_run_config(path)
    cfg = {**run.model_config, **TINY_SIZES}
    surround = run.model_config.get("bev_x_range_m", [0.0, 1.0])[0] < 0
    cfg["bev_x_range_m"] = [-8.0, 8.0] if surround else [0.0, 16.0]
    cfg["bev_y_range_m"] = [-8.0, 8.0]
    # the association cell keeps its multiple of the BEV cell (1, 2 or 4 here: 16 m and 32 m stay whole)
    bev = float(run.model_config.get("bev_resolution_m", 1.0))
    cell = run.model_config.get("assoc_cell_m")
    cfg["assoc_cell_m"] = None if cell is None else TINY_SIZES["bev_resolution_m"] * round(float(cell) / bev)
    cams = run.data.max_cameras or 6
    return cfg, cams, float(run.data.map_resolution_m or 0.25)


def tiny_batch(cams: int, map_res: float, n: int = 2) -> dict[str, Any]:
    ds = SyntheticLocalizationDataset(
        num_samples=n,
        num_cameras=cams,
        image_hw=(32, 64),
        crop_size_m=TINY_CROP_M,
        map_resolution_m=map_res,
        search_radius_m=2.0,
        search_yaw_deg=2.0,
    )
    return collate([ds[i] for i in range(n)])


def train_one_step(path: Path) -> None:
    cfg, cams, map_res = scaled_down(path)
    batch = tiny_batch(cams, map_res)
    torch.manual_seed(0)
    model = build_model(
        "uvilar", fill_from_data("uvilar", cfg, {k: v[0] for k, v in batch.items() if isinstance(v, torch.Tensor)})
    )
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model.train()
    losses = model.loss(batch, model(batch))
    total = losses["total"]
    assert torch.isfinite(total), {k: float(v) for k, v in losses.items()}
    opt.zero_grad()
    total.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    opt.step()
    model.eval()
    with torch.no_grad():
        pred = model.predict(model(batch))
    assert pred.pose_in_crop.shape == (2, 3) and torch.isfinite(pred.pose_in_crop).all()
    assert torch.isfinite(pred.sigma).all()


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread: None) -> None:
    """Seeded and single-threaded, like the model tests."""
    torch.manual_seed(0)


@pytest.mark.parametrize("path", PAPER, ids=[p.stem for p in PAPER])
def test_paper_config_trains_a_step_scaled_down(path: Path) -> None:
    train_one_step(path)


@pytest.mark.parametrize("path", ABLATIONS, ids=[p.stem for p in ABLATIONS])
def test_ablation_config_trains_a_step_scaled_down(path: Path) -> None:
    train_one_step(path)


def test_the_three_paper_settings_are_there() -> None:
    assert sorted(p.stem for p in PAPER) == sorted(PAPER_SETTINGS)


@pytest.mark.parametrize("path", PAPER, ids=[p.stem for p in PAPER])
def test_paper_config_states_the_papers_settings(path: Path) -> None:
    noise_m, noise_deg, crop_m, cams = PAPER_SETTINGS[path.stem]
    run = load_run_config(path)
    c = run.model_config
    assert run.model_name == "uvilar"
    for key, value in PAPER_SWITCHES.items():
        assert c.get(key) == value, f"{path.name}: {key} = {c.get(key)!r}, the paper's is {value!r}"
    assert run.data.map_resolution_m == 0.25  # §3.1: 25 cm/pixel
    assert run.data.max_cameras == cams
    surround = c["bev_x_range_m"][0] < 0
    assert surround == (cams is None), "six cameras see all around; KITTI's one looks forward"
    # the pose histograms cover the noise
    assert c["pose_range_m"] >= noise_m and c["pose_range_deg"] >= noise_deg
    assert c["pose_bins_xy"] % 2 == 1 and c["pose_bins_yaw"] % 2 == 1  # a bin centred at the prior
    # the whole config is valid at full size (fields, ranges, association cells of whole BEV cells)
    cfg = UViLARConfig.from_dict({**c, "in_channels": 4, "map_resolution_m": run.data.map_resolution_m})
    k = cfg.assoc_stride()
    hv, wv = cfg.bev_shape()
    assert hv % k == 0 and wv % k == 0
    # the set's crop is a whole number of association cells (map BEV cells = crop / bev_resolution_m)
    hm = crop_m / cfg.bev_resolution_m
    assert math.isclose(hm, round(hm)) and round(hm) % k == 0
    # the crop the data is prepared with is named in the file
    text = path.read_text()
    assert f"--crop-size-m {crop_m:g}" in text, f"{path.name} must say which --crop-size-m to prepare with"
    assert f"--noise {'fine' if noise_m == 2.0 else 'reloc'}" in text
    # images and training are set (not left to the demo defaults)
    assert "image_size" in read_run_dict(path)["data"]
    assert run.train.amp


def test_paper_base_chain_merges() -> None:
    """Each setting adds sizes over configs/paper/_paper_model.yaml; the ablations chain through the fine one."""
    base = read_run_dict(PAPER_DIR / "_paper_model.yaml")
    for path in PAPER:
        raw = yaml.safe_load(path.read_text())
        assert raw["base"] == "_paper_model.yaml"
        merged = read_run_dict(path)
        assert merged["train"]["lr"] == base["train"]["lr"]
        assert not set(raw["model"]["config"]) & set(PAPER_SWITCHES), f"{path.name} repeats the base's switches"


@pytest.mark.parametrize("path", ABLATIONS, ids=[p.stem for p in ABLATIONS])
def test_ablation_is_the_fine_multiview_config_plus_its_switches(path: Path) -> None:
    """Tables a1–a3 were run "using multi-view images" on nuScenes with its HD map: each ablation is
    configs/paper/nuscenes_6cam_hdmap_fine.yaml with its own switches off (and its file keeps
    ``model.config`` = only those switches, which benchmarks/bench_accuracy.py reads)."""
    raw = yaml.safe_load(path.read_text())
    assert (path.parent / raw["base"]).resolve() == FINE.resolve()
    assert set(raw) == {"base", "model"} and raw["model"]["name"] == "uvilar"
    switches = raw["model"]["config"]
    assert switches and all(v is False for v in switches.values())
    merged, fine = read_run_dict(path), read_run_dict(FINE)
    assert merged["model"]["config"] == {**fine["model"]["config"], **switches}
    assert merged["train"] == fine["train"] and merged["data"] == fine["data"]
