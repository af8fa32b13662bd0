"""The released weights: they are there, they verify, they load, a damaged copy is refused, and they
reproduce their model cards' figures on the fixed check subset."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from uvilar.engine.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from uvilar.errors import UvilarError
from uvilar.release import (
    CHECK_TOLERANCE,
    KEEP_KEYS,
    PREFIX,
    compare_figures,
    figures_on,
    read_index,
    resolve_checkpoint,
    strip_checkpoint,
    verify,
)

RELEASED = ("uvilar-demo", "baseline-demo")


def test_the_demo_release_holds_both_models_under_25_mb() -> None:
    releases = read_index()
    assert set(RELEASED) <= set(releases), f"uvilar/weights/index.json lists {sorted(releases)}"
    for name in RELEASED:
        r = releases[name]
        assert r.path.stat().st_size == r.bytes < 25e6
        assert r.card.is_file() and f"release:{name}" in r.card.read_text()


@pytest.mark.parametrize("name", RELEASED)
def test_a_released_model_verifies_and_loads_with_weights_only(name: str) -> None:
    path = resolve_checkpoint(f"{PREFIX}{name}")
    assert path == read_index()[name].path
    model, ckpt = model_from_checkpoint(path)
    assert ckpt["model_name"] == read_index()[name].model_name
    assert "optimizer" not in ckpt and ckpt["release"]["name"] == name
    assert not model.training


def test_a_damaged_or_unknown_release_is_refused_with_the_fix(tmp_path: Path) -> None:
    src = read_index()["baseline-demo"]
    root = tmp_path / "weights"
    shutil.copytree(src.path.parent, root)
    copy = root / src.path.name
    data = bytearray(copy.read_bytes())
    data[len(data) // 2] ^= 0xFF
    copy.write_bytes(bytes(data))
    with pytest.raises(UvilarError, match=r"does not match the checksum.*reinstall uvilar"):
        resolve_checkpoint(f"{PREFIX}baseline-demo", root)
    copy.unlink()
    with pytest.raises(UvilarError, match="is missing"):
        verify(read_index(root)["baseline-demo"])
    with pytest.raises(UvilarError, match=r"no released model 'nope'.*release:baseline-demo"):
        resolve_checkpoint(f"{PREFIX}nope", root)
    assert resolve_checkpoint(tmp_path / "run.pt") == tmp_path / "run.pt"  # a path stays a path


def test_strip_keeps_the_weights_and_drops_the_training_state(tmp_path: Path) -> None:
    src = read_index()["baseline-demo"].path
    ckpt = load_checkpoint(src)
    full = {k: ckpt[k] for k in KEEP_KEYS if k in ckpt}
    full |= {
        "state_dict": ckpt["state_dict"],
        "optimizer": {"state": {}, "param_groups": []},
        "torch_rng": torch.get_rng_state(),
    }
    save_checkpoint(tmp_path / "last.pt", full)
    size = strip_checkpoint(tmp_path / "last.pt", tmp_path / "released.pt", {"name": "x"})
    out = load_checkpoint(tmp_path / "released.pt")
    assert size == (tmp_path / "released.pt").stat().st_size
    assert "optimizer" not in out and "torch_rng" not in out and out["release"] == {"name": "x"}
    assert out["state_dict"].keys() == ckpt["state_dict"].keys()
    assert all(torch.equal(out["state_dict"][k], v) for k, v in ckpt["state_dict"].items())


def test_compare_figures_applies_the_stated_tolerance() -> None:
    card = {"lateral_m_mae": 0.30, "lateral_recall@1m": 90.0, "num_frames": 16}
    assert (
        compare_figures(
            card, {"lateral_m_mae": 0.30 + CHECK_TOLERANCE["mae"] / 2, "lateral_recall@1m": 92.0, "num_frames": 16}
        )
        == []
    )
    bad = compare_figures(card, {"lateral_m_mae": 0.35, "lateral_recall@1m": 80.0, "num_frames": 15})
    assert len(bad) == 3


def test_the_released_models_reproduce_their_cards_on_the_check_subset(release_check_set: Path, tmp_path: Path) -> None:
    for name in RELEASED:
        r = read_index()[name]
        figures, _ = figures_on(f"{PREFIX}{name}", release_check_set, tmp_path / f"pred-{name}")
        assert compare_figures(r.entry["check"]["figures"], figures) == [], name
