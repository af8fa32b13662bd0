"""The one strict config parser (uvilar.config) and the configs built on it."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pytest

from uvilar.config import ConfigError, config_to_dict, parse_config
from uvilar.errors import UvilarError


@dataclass(frozen=True)
class Inner:
    size_px: tuple[int, int] = (2, 3)
    scale: float = 1.0


@dataclass(frozen=True)
class Outer:
    name: str = "a"
    count: int = 1
    rate: float = 0.5
    enabled: bool = True
    mode: Literal["fast", "exact"] = "fast"
    heights_m: tuple[float, ...] = (0.0, 1.0)
    root: Path = Path("data")
    limit: int | None = None
    extras: dict[str, Any] = field(default_factory=dict)
    inner: Inner = field(default_factory=Inner)


def test_values_are_typed_by_the_fields_nested_and_round_trip() -> None:
    cfg = parse_config(
        Outer,
        {
            "count": 4.0,
            "rate": 2,
            "heights_m": [0, 0.5, 2],
            "root": "/d/x",
            "limit": "null",
            "mode": "exact",
            "extras": {"k": [1]},
            "inner": {"size_px": [4, 5], "scale": "1e-4"},
        },
    )
    assert cfg.count == 4 and type(cfg.count) is int
    assert cfg.rate == 2.0 and type(cfg.rate) is float
    assert cfg.heights_m == (0.0, 0.5, 2.0) and cfg.root == Path("/d/x") and cfg.limit is None
    assert cfg.inner == Inner((4, 5), 1e-4) and cfg.extras == {"k": [1]} and cfg.mode == "exact"
    plain = config_to_dict(cfg)
    assert plain["heights_m"] == [0.0, 0.5, 2.0] and plain["root"] == "/d/x" and plain["inner"]["size_px"] == [4, 5]
    assert parse_config(Outer, json.loads(json.dumps(plain))) == cfg  # what is written reads back equal
    assert parse_config(Outer, None) == Outer()


def test_an_unknown_key_names_it_the_config_and_the_valid_keys() -> None:
    with pytest.raises(ConfigError, match=r"unknown outer key\(s\) \['cnt'\]; valid keys: count, enabled, extras, "):
        parse_config(Outer, {"cnt": 1}, "outer")
    with pytest.raises(
        ConfigError, match=r"unknown outer\.inner option\(s\) \['scal'\]; valid options: scale, size_px"
    ):
        parse_config(Outer, {"inner": {"scal": 2}}, "outer", "option")
    with pytest.raises(ConfigError, match=r"the outer config must be a mapping of keys to values, got \[1\]"):
        parse_config(Outer, [1], "outer")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("count", True, "int"),  # a bool is not a number
        ("count", 2.5, "int"),
        ("count", "two", "int"),
        ("rate", False, "float"),
        ("enabled", 1, "bool"),
        ("name", 3, "str"),
        ("mode", "slow", "one of 'fast', 'exact'"),
        ("heights_m", 1.0, r"tuple\[float, \.\.\.\]"),
        ("limit", 1.5, r"int \| None"),
        ("extras", [1], r"dict\[str, Any\]"),
        ("root", 3, "Path"),
    ],
)
def test_a_value_of_the_wrong_type_names_the_field_the_value_and_the_type(key: str, value: Any, expected: str) -> None:
    with pytest.raises(ConfigError, match=rf"outer key {key} = {re.escape(repr(value))}: it takes {expected}$") as e:
        parse_config(Outer, {key: value}, "outer")
    assert e.value.key == key and e.value.value == value


def test_a_fixed_length_tuple_takes_exactly_that_many_items() -> None:
    with pytest.raises(ConfigError, match=r"outer\.inner key size_px = \[1, 2, 3\]: it takes tuple\[int, int\]"):
        parse_config(Outer, {"inner": {"size_px": [1, 2, 3]}}, "outer")


@pytest.mark.parametrize(
    ("model", "key", "value", "why"),
    [
        ("uvilar", "cand_xy", 1, "needs at least 2"),
        ("uvilar", "w_ga", -1.0, "loss weights must be ≥ 0"),
        ("uvilar", "fusion_heads", 3, r"must divide dim \(64\)"),
        ("uvilar", "backbone_stride", 5, "must be one of 4, 8, 16, 32"),
        ("uvilar", "bev_x_range_m", [10.0, 0.0], "high > low"),
        ("template-matching", "num_rotations", 0, "must be ≥ 1"),
        ("template-matching", "dim", 0, "must be ≥ 1"),
    ],
)
def test_model_configs_refuse_bad_values_by_name(model: str, key: str, value: object, why: str) -> None:
    from uvilar.model.registry import get_model_class

    cls = get_model_class(model).config_class
    with pytest.raises(UvilarError, match=rf"{cls.__name__}\.{key} = .*{why}"):
        cls.from_dict({key: value})
    with pytest.raises(UvilarError, match=rf"{cls.__name__}\.{key}"):  # replace() checks too
        cls().replace(**{key: tuple(value) if isinstance(value, list) else value})


# --- the configs built on it still refuse what they refused ----------------------------------


def test_train_and_run_configs_name_the_key_its_flag_and_the_fix() -> None:
    from uvilar.engine.config import DataConfig, RunConfig, TrainConfig

    with pytest.raises(
        UvilarError,
        match=r"train\.epochs \(--epochs\) = 2\.5: it takes int; fix it in the run "
        r"config or with --set train\.epochs=VALUE",
    ):
        TrainConfig.from_dict({"epochs": 2.5})
    with pytest.raises(UvilarError, match=r"train\.amp = 'yes': it takes bool"):
        TrainConfig.from_dict({"amp": "yes"})
    with pytest.raises(UvilarError, match="choose one of adamw, adam, sgd"):  # the dataclass's own check
        TrainConfig.from_dict({"optimizer": "lion"})
    with pytest.raises(UvilarError, match=r"data\.image_size = \[1, 2, 3\]: it takes tuple\[int, int\]"):
        DataConfig.from_dict({"image_size": [1, 2, 3]})
    with pytest.raises(UvilarError, match=r"unknown run config key\(s\) \['optim'\]; valid keys: data, model, train"):
        RunConfig.from_dict({"optim": {}})
    with pytest.raises(UvilarError, match=r"unknown model key\(s\) \['cfg'\]; valid keys: config, name"):
        RunConfig.from_dict({"model": {"cfg": {}}})
    run = RunConfig.from_dict(
        {"model": {"name": "uvilar", "config": None}, "train": None, "data": {"image_size": [64, 128]}}
    )
    assert run.model_config == {} and run.train == TrainConfig() and run.data.image_size == (64, 128)
    assert RunConfig.from_dict(json.loads(json.dumps(run.to_dict()))) == run


def test_model_configs_type_their_values_and_read_their_stored_dicts_back() -> None:
    from uvilar.model.registry import available_models, get_model_class
    from uvilar.model.uvilar_model import UViLARConfig

    with pytest.raises(UvilarError, match=r"UViLARConfig key dim = 'wide': it takes int"):
        UViLARConfig.from_dict({"dim": "wide"})
    with pytest.raises(UvilarError, match=r"UViLARConfig key fusion = 1: it takes bool"):
        UViLARConfig.from_dict({"fusion": 1})
    for name in available_models():
        cls = get_model_class(name).config_class
        cfg = cls.from_dict({"in_channels": 4})
        assert cls.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg  # as a checkpoint stores it


def test_noise_odometry_source_and_simulator_configs_stay_strict() -> None:
    from uvilar.datasets.noise import get_noise_model
    from uvilar.datasets.odometry import OdometryNoise
    from uvilar.maps.nuscenes.source import NuScenesSourceConfig
    from uvilar.sim.roads import DriveConfig
    from uvilar.sim.simulate import SimulateConfig
    from uvilar.sim.world import WorldConfig

    assert get_noise_model("gaussian", {"sigma_m": 2}).params()["sigma_m"] == 2.0
    with pytest.raises(UvilarError, match=r"gaussian parameter sigma_m = True: it takes float"):
        get_noise_model("gaussian", {"sigma_m": True})
    with pytest.raises(UvilarError, match=r"unknown odometry noise parameter\(s\) \['speed_sd'\]"):
        OdometryNoise.from_dict({"speed_sd": 1.0})
    with pytest.raises(UvilarError, match="must be a finite number ≥ 0"):
        OdometryNoise.from_dict({"speed_sd_mps": -1})
    with pytest.raises(UvilarError, match=r"unknown nuScenes source option\(s\) \['outline_piece'\]"):
        NuScenesSourceConfig.from_dict({"outline_piece": 5})
    with pytest.raises(UvilarError, match=r"unknown drive option\(s\) \['speed'\]; valid options: "):
        DriveConfig.from_dict({"speed": 1})
    with pytest.raises(UvilarError, match=r"unknown world option\(s\) \['height'\]"):
        WorldConfig.from_dict({"height": 1})
    with pytest.raises(UvilarError, match=r"unknown simulate\.drive option\(s\) \['speed'\]"):
        SimulateConfig.from_dict({"drive": {"speed": 1}})
    with pytest.raises(
        UvilarError,
        match=r"simulate\.world option building_height_m = \[6\.0\]: it takes "
        r"tuple\[float, float\]",
    ):
        SimulateConfig.from_dict({"world": {"building_height_m": [6.0]}})
    cfg = SimulateConfig.from_dict({"drive": {"swerve_m": [0.5, 1]}, "world": {"margin_m": 40}})
    assert cfg.drive.swerve_m == (0.5, 1.0) and cfg.world.margin_m == 40.0


# --- bounded YAML ---------------------------------------------------------------------------------------

LAUGHS = (
    "\n".join(
        [f"l0: &l0 [{', '.join(['lol'] * 9)}]"]
        + [f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, 9)]
        + ["model: {name: uvilar, config: {dim: *l8}}"]
    )
    + "\n"
)


def test_a_billion_laughs_document_fails_fast_in_one_short_line() -> None:
    from uvilar.config import load_yaml

    assert len(LAUGHS) < 1024  # 9^9 ≈ 3.9e8 values
    with pytest.raises(UvilarError, match="expands to more than 100000 values") as e:
        load_yaml(LAUGHS, "run.yaml")
    assert len(str(e.value)) < 300 and "\n" not in str(e.value)


def test_aliases_within_the_budget_are_read_as_yaml_reads_them() -> None:
    import yaml

    from uvilar.config import load_yaml

    text = "base: &b {lr: 0.1, steps: [1, 2, 3]}\ntrain: *b\nval: {<<: *b, lr: 0.2}\n"
    assert load_yaml(text, "x") == yaml.safe_load(text)


@pytest.mark.parametrize("text", ["[" * 200 + "]" * 200, "a:\n" + "".join(" " * i + "b:\n" for i in range(1, 100))])
def test_deep_yaml_nesting_is_refused(text: str) -> None:
    from uvilar.config import load_yaml

    with pytest.raises(UvilarError, match="nests deeper than 64 levels"):
        load_yaml(text, "x")


def test_a_huge_bad_value_is_quoted_briefly() -> None:
    shared: list[Any] = ["x" * 1000]
    for _ in range(30):  # 2^30 items if walked whole
        shared = [shared, shared]
    with pytest.raises(ConfigError) as e:
        parse_config(Inner, {"scale": shared})
    assert len(str(e.value)) < 400
