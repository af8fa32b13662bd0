"""Plugin discovery through the `uvilar.models` entry-point group, including an outside package."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest
from uvilar.cli.main import main

from uvilar.datasets.loader import collate
from uvilar.engine.config import RunConfig, TrainConfig
from uvilar.engine.train import train
from uvilar.errors import UvilarError
from uvilar.model.baseline import TemplateMatching
from uvilar.model.registry import available_models, build_model, get_model_class
from uvilar.model.uvilar_model import UViLAR
from uvilar.sim.synthetic import SyntheticLocalizationDataset

PLUGINS = Path(__file__).resolve().parents[1] / "plugins"


@pytest.fixture
def outside_plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Install tests/plugins the way pip does: a dist-info with entry_points.txt on sys.path."""
    dist = tmp_path / "uvilar_tiny_plugin-0.1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: uvilar-tiny-plugin\nVersion: 0.1.0\n")
    (dist / "entry_points.txt").write_text("[uvilar.models]\ntiny-offset = uvilar_tiny_plugin:TinyOffset\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.syspath_prepend(str(PLUGINS))
    importlib.invalidate_caches()


def test_builtin_plugins_are_registered() -> None:
    models = available_models()
    assert models["uvilar"] == "uvilar.model.uvilar_model:UViLAR"
    assert get_model_class("uvilar") is UViLAR and get_model_class("template-matching") is TemplateMatching


def test_unknown_model_lists_the_installed_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown model 'uvilr'; installed models: .*template-matching.*uvilar"):
        get_model_class("uvilr")


def test_bad_plugin_config_names_the_valid_keys() -> None:
    with pytest.raises(UvilarError, match="valid keys"):
        build_model("uvilar", {"in_channels": 3, "no_such_key": 1})


def test_an_outside_plugin_is_discovered_listed_and_trained(
    outside_plugin: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["models", "list"]) == 0
    listed = capsys.readouterr().out
    assert "tiny-offset" in listed and "uvilar_tiny_plugin:TinyOffset" in listed and "uvilar " in listed
    assert "uvilar_tiny_plugin" not in sys.modules  # listing is lazy: nothing was imported
    model = build_model("tiny-offset", {"init_sigma": 0.5})
    assert type(model).__module__ == "uvilar_tiny_plugin"
    # the engine knows only the contract: it trains the outside model unchanged
    data = SyntheticLocalizationDataset(num_samples=4, image_hw=(16, 32), crop_size_m=16.0)
    run = RunConfig("tiny-offset", {"init_sigma": 0.5}, TrainConfig(epochs=1, batch_size=2, lr=0.1, warmup_steps=1))
    last = train(run, data, tmp_path / "run", collate, val_set=data, quiet=True)
    assert last.is_file() and (tmp_path / "run" / "log.jsonl").is_file()
