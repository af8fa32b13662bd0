"""`--set KEY.PATH=VALUE` overrides, config comparison and the loader-worker default."""

from __future__ import annotations

import os
from collections.abc import Callable

import pytest

from uvilar.engine.config import (
    RunConfig,
    TrainConfig,
    apply_overrides,
    config_changes,
    default_num_workers,
    model_config_overrides,
)
from uvilar.errors import UsageError, UvilarError


def test_set_types_values_by_the_config_fields(run_config: Callable[..., RunConfig]) -> None:
    run = apply_overrides(
        run_config(),
        [
            "train.lr=1e-4",  # YAML reads 1e-4 as a string: the float field takes it
            "train.epochs=3",
            "train.amp=false",
            "train.max_steps=null",
            "train.step_epochs=[2, 4]",
            "train.train_split=2019",  # a str field keeps the text
            "data.image_size=[64, 128]",
            "data.map_resolution_m=None",
            "model.config.dim=24",
            "model.config.bev_x_range_m=[0, 16]",
            "model.config.pretrained_backbone=/w/resnet18.pth",
        ],
    )
    assert run.train.lr == 1e-4 and isinstance(run.train.lr, float)
    assert run.train.epochs == 3 and run.train.amp is False and run.train.max_steps is None
    assert run.train.step_epochs == (2, 4) and run.train.train_split == "2019"
    assert run.data.image_size == (64, 128) and run.data.map_resolution_m is None
    assert run.model_config["dim"] == 24 and run.model_config["bev_x_range_m"] == [0.0, 16.0]
    assert run.model_config["pretrained_backbone"] == "/w/resnet18.pth"
    assert run.model_config["backbone_width"] == 8  # untouched keys stay


def test_set_refuses_unknown_keys_listing_the_valid_ones_and_bad_values(run_config: Callable[..., RunConfig]) -> None:
    with pytest.raises(UsageError, match=r"unknown train key 'lrr'; valid: amp, batch_size, .*lr, "):
        apply_overrides(run_config(), ["train.lrr=1"])
    with pytest.raises(UsageError, match=r"unknown model.config key 'dimm'; valid: .*\bdim\b"):
        apply_overrides(run_config(), ["model.config.dimm=1"])
    with pytest.raises(UsageError, match=r"model\.name, model\.config\.KEY, train\.KEY or data\.KEY"):
        apply_overrides(run_config(), ["optim.lr=1"])
    with pytest.raises(UsageError, match=r"train.epochs takes int"):
        apply_overrides(run_config(), ["train.epochs=2.5"])
    with pytest.raises(UsageError, match=r"data.image_size takes tuple\[int, int\]"):
        apply_overrides(run_config(), ["data.image_size=[1, 2, 3]"])
    with pytest.raises(UsageError, match=r"write KEY\.PATH=VALUE"):
        apply_overrides(run_config(), ["train.lr"])
    with pytest.raises(UvilarError, match="choose one of adamw, adam, sgd"):  # the dataclass's own check
        apply_overrides(run_config(), ["train.optimizer=lion"])


def test_inference_overrides_take_model_config_keys_only() -> None:
    cfg = model_config_overrides("uvilar", {"dim": 16}, ["model.config.cand_yaw=5"])
    assert cfg == {"dim": 16, "cand_yaw": 5}
    with pytest.raises(UsageError, match=r"only model\.config\.KEY can be set"):
        model_config_overrides("uvilar", {}, ["train.lr=1"])


def test_config_changes_name_dotted_keys_old_and_new() -> None:
    old = {"model": {"name": "uvilar", "config": {"dim": 16, "bins": [1, 2]}}, "train": {"lr": 1e-3, "seed": 0}}
    new = {
        "model": {"name": "uvilar", "config": {"dim": 32, "bins": (1, 2)}},
        "train": {"lr": 1e-3, "seed": 0, "num_workers": 4},
    }
    assert config_changes(old, new) == ["model.config.dim: 16 → 32", "train.num_workers: (unset) → 4"]
    assert config_changes(old, new, ignore=("train.num_workers",)) == ["model.config.dim: 16 → 32"]


def test_num_workers_defaults_to_the_usable_cpus_capped(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    expected = min(8, len(os.sched_getaffinity(0)))
    assert TrainConfig().num_workers == expected == default_num_workers()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(64)))
    assert default_num_workers() == 8
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)))
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")  # torchrun: 4 ranks on this machine share its CPUs
    assert default_num_workers() == 4
    monkeypatch.delenv("LOCAL_WORLD_SIZE")
    monkeypatch.delattr(os, "sched_getaffinity")
    monkeypatch.setattr(os, "cpu_count", lambda: 3)
    assert default_num_workers() == 3
    assert TrainConfig(num_workers=0).num_workers == 0  # 0: load in the training process
    with pytest.raises(UvilarError, match="num_workers must be ≥ 0"):
        TrainConfig(num_workers=-1)
