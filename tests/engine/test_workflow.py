"""The researcher's workflow through the CLI: portable checkpoints, checked map channels, best.pt,
refused config changes on resume, --set, --init-from, and sets moved to another machine."""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml
from uvilar.cli.main import main

from uvilar.datasets.samples import read_sample_set, write_sample_set
from uvilar.engine.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from uvilar.maps.store import StoreMetadata, write_store
from uvilar.maps.taxonomy import ClassInfo
from uvilar.sim.synthetic import CLASS_NAMES, SyntheticLocalizationDataset, export_sample_set

Cap = pytest.CaptureFixture[str]


def write_yaml(path: Path, run: dict[str, Any], **model_config: Any) -> Path:
    """The run configuration ``run`` with ``model_config`` keys changed, as YAML at ``path``."""
    d = json.loads(json.dumps(run))
    d["model"]["config"].update(model_config)
    path.write_text(yaml.safe_dump(d))
    return path


@pytest.fixture(scope="module")
def world() -> SyntheticLocalizationDataset:
    return SyntheticLocalizationDataset(num_samples=6, image_hw=(32, 64), crop_size_m=32.0, seed=5)


@pytest.fixture(scope="module")
def sample_set(world: SyntheticLocalizationDataset, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_sample_set(world, tmp_path_factory.mktemp("set"), {"train": range(4), "val": range(4, 6)})


@pytest.fixture(scope="module")
def config(tmp_path_factory: pytest.TempPathFactory, tiny_run_config: Callable[..., dict[str, Any]]) -> Path:
    return write_yaml(tmp_path_factory.mktemp("cfg") / "tiny.yaml", tiny_run_config(train={"epochs": 2}))


@pytest.fixture(scope="module")
def trained(sample_set: Path, config: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run of 2 steps without validation (read-only for the tests: copy it to change it)."""
    run = tmp_path_factory.mktemp("trained") / "run"
    assert (
        main(
            [
                "train",
                "--data",
                str(sample_set),
                "--config",
                str(config),
                "--out",
                str(run),
                "--max-steps",
                "2",
                "--no-val",
                "-q",
            ]
        )
        == 0
    )
    return run


@pytest.fixture(scope="module")
def other_taxonomy(world: SyntheticLocalizationDataset, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same world as a store whose classes come in another order."""
    grid, layers = world.world()
    meta = StoreMetadata(
        crs="EPSG:32632",
        grid=grid,
        classes=tuple(ClassInfo(n, "area") for n in CLASS_NAMES[::-1]),
        source={"kind": "synthetic"},
        builder_version="synthetic",
        build_time="2026-01-01T00:00:00",
        options={},
    )
    return write_store(tmp_path_factory.mktemp("other") / "other.zarr", np.ascontiguousarray(layers[::-1]), meta).path


def fake_resnet(path: Path, blocks: tuple[int, int, int, int], width: int) -> Path:
    """A torchvision-style ResNet state dict (with the classifier head torchvision files have)."""
    from uvilar.model.backbone import ResNet

    state = ResNet(blocks, width).state_dict()
    state["fc.weight"], state["fc.bias"] = torch.zeros(10, 8 * width), torch.zeros(10)
    torch.save(state, path)
    return path


# --- 1. portable checkpoints ----------------------------------------------------------------


def test_a_checkpoint_does_not_need_the_pretrained_backbone_file(
    sample_set: Path, tmp_path: Path, tiny_run: dict[str, Any]
) -> None:
    pth = fake_resnet(tmp_path / "resnet.pth", (1, 1, 1, 1), 8)
    cfg = write_yaml(tmp_path / "pre.yaml", tiny_run, pretrained_backbone=str(pth))
    run = tmp_path / "run"
    base = [
        "train",
        "--data",
        str(sample_set),
        "--config",
        str(cfg),
        "--out",
        str(run),
        "--max-steps",
        "3",
        "--no-val",
        "-q",
    ]
    assert main([*base, "--stop-at-step", "2"]) == 0
    last = run / "checkpoints" / "last.pt"
    pth.unlink()  # another machine: the .pth the run started from is not there
    model, ckpt = model_from_checkpoint(last)
    assert ckpt["model_config"]["pretrained_backbone"] == model.config.to_dict()["pretrained_backbone"] == str(pth)
    assert (
        main(["infer", "--checkpoint", str(last), "--data", str(sample_set), "--out", str(tmp_path / "p"), "-q"]) == 0
    )
    assert (
        main(["evaluate", "--checkpoint", str(last), "--data", str(sample_set), "--out", str(tmp_path / "e"), "-q"])
        == 0
    )
    assert main(base) == 0  # resume
    assert load_checkpoint(last)["step"] == 3
    assert (
        main(
            [
                "train",
                "--data",
                str(sample_set),
                "--config",
                str(cfg),
                "--out",
                str(tmp_path / "ft"),
                "--init-from",
                str(last),
                "--max-steps",
                "1",
                "--no-val",
                "-q",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "train",
                "--data",
                str(sample_set),
                "--config",
                str(cfg),
                "--out",
                str(tmp_path / "new"),
                "--max-steps",
                "1",
                "--no-val",
                "-q",
            ]
        )
        == 1
    )  # a new run does need the file


# --- 2. map channels checked -----------------------------------------------------------------


def test_a_store_with_other_classes_is_refused_naming_both_lists(
    trained: Path, sample_set: Path, config: Path, other_taxonomy: Path, tmp_path: Path, capsys: Cap
) -> None:
    last = trained / "checkpoints" / "last.pt"
    assert load_checkpoint(last)["class_names"] == list(CLASS_NAMES)
    other = ["--store", f"world={other_taxonomy}"]
    expected = (
        f"are {list(CLASS_NAMES[::-1])} but {last} was trained on {list(CLASS_NAMES)}",
        "use a store built with the training taxonomy",
    )
    commands = [
        ["infer", "--checkpoint", str(last), "--data", str(sample_set), "--out", str(tmp_path / "p"), "-q", *other],
        ["evaluate", "--checkpoint", str(last), "--data", str(sample_set), "--out", str(tmp_path / "e"), "-q", *other],
        [
            "track",
            "--checkpoint",
            str(last),
            "--data",
            str(sample_set),
            "--split",
            "val",
            "--out",
            str(tmp_path / "t"),
            "-q",
            *other,
        ],
    ]
    for argv in commands:
        capsys.readouterr()
        assert main(argv) == 1, argv[0]
        err = capsys.readouterr().err
        assert all(e in err for e in expected), err
    # training on it: resuming the run and fine-tuning from it are refused too
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    for extra in (
        ["--out", str(run), "--max-steps", "3"],
        ["--out", str(tmp_path / "ft"), "--init-from", str(last), "--max-steps", "1"],
    ):
        capsys.readouterr()
        assert (
            main(["train", "--data", str(sample_set), "--config", str(config), "--no-val", "-q", *other, *extra]) == 1
        )
        assert "use a store built with the training taxonomy" in capsys.readouterr().err


def test_an_old_checkpoint_without_class_names_warns_once(
    trained: Path, sample_set: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    old = tmp_path / "old.pt"
    ckpt = load_checkpoint(trained / "checkpoints" / "last.pt")
    ckpt["class_names"] = []
    save_checkpoint(old, ckpt)
    with caplog.at_level(logging.WARNING, logger="uvilar.engine"):
        for k in range(2):
            assert (
                main(
                    [
                        "infer",
                        "--checkpoint",
                        str(old),
                        "--data",
                        str(sample_set),
                        "--out",
                        str(tmp_path / f"p{k}"),
                        "-q",
                    ]
                )
                == 0
            )
    warnings = [r.getMessage() for r in caplog.records if "records no map class names" in r.getMessage()]
    assert len(warnings) == 1 and str(old) in warnings[0]


# --- 3. best.pt ------------------------------------------------------------------------------


def test_best_pt_exists_without_validation_and_with_it(
    trained: Path, sample_set: Path, config: Path, tmp_path: Path, capsys: Cap
) -> None:
    best = trained / "checkpoints" / "best.pt"
    b, last = load_checkpoint(best), load_checkpoint(trained / "checkpoints" / "last.pt")
    assert b["best_source"] == "last" and b["step"] == last["step"] == 2
    for k, v in last["state_dict"].items():
        assert torch.equal(b["state_dict"][k], v)
    assert (
        main(["infer", "--checkpoint", str(best), "--data", str(sample_set), "--out", str(tmp_path / "p"), "-q"]) == 0
    )
    run = tmp_path / "val"  # 4 training frames, batch 2: the epoch ends (and validates) at step 2
    assert (
        main(["train", "--data", str(sample_set), "--config", str(config), "--out", str(run), "--max-steps", "2", "-q"])
        == 0
    )
    assert load_checkpoint(run / "checkpoints" / "best.pt")["best_source"] == "validation"
    (run / "checkpoints" / "best.pt").unlink()  # a run from before best.pt was always written
    capsys.readouterr()
    assert (
        main(
            [
                "infer",
                "--checkpoint",
                str(run / "checkpoints" / "best.pt"),
                "--data",
                str(sample_set),
                "--out",
                str(tmp_path / "q"),
                "-q",
            ]
        )
        == 1
    )
    assert f"use {run / 'checkpoints' / 'last.pt'}" in capsys.readouterr().err


# --- 5. a rerun with a changed config --------------------------------------------------------


def test_a_rerun_with_a_changed_config_is_refused_naming_the_keys(
    sample_set: Path, config: Path, tmp_path: Path, capsys: Cap
) -> None:
    run = tmp_path / "run"
    last = run / "checkpoints" / "last.pt"
    base = [
        "train",
        "--data",
        str(sample_set),
        "--config",
        str(config),
        "--out",
        str(run),
        "--max-steps",
        "3",
        "--no-val",
        "-q",
    ]
    assert main([*base, "--stop-at-step", "1"]) == 0
    capsys.readouterr()
    assert main([*base, "--stop-at-step", "2", "--set", "train.lr=2e-3", "--set", "model.config.cand_yaw=5"]) == 1
    err = capsys.readouterr().err
    assert "model.config.cand_yaw: 3 → 5" in err and "train.lr: 0.001 → 0.002" in err, err
    assert "--allow-config-change" in err and "--restart" in err and len(err.strip().splitlines()) == 1
    assert load_checkpoint(last)["step"] == 1  # nothing was trained
    # keys that do not change what is learnt may differ between chunks
    assert (
        main([*base, "--stop-at-step", "2", "--set", "train.num_workers=1", "--set", "train.checkpoint_every_steps=5"])
        == 0
    )
    assert main([*base, "--set", "train.lr=2e-3", "--allow-config-change"]) == 0
    ckpt = load_checkpoint(last)
    assert ckpt["step"] == 3 and ckpt["train_config"]["lr"] == 2e-3
    assert main([*base, "--stop-at-step", "1", "--set", "train.lr=5e-3", "--restart"]) == 0
    assert load_checkpoint(last)["step"] == 1
    assert yaml.safe_load((run / "config.yaml").read_text())["train"]["lr"] == 5e-3


# --- 6. --set on infer / evaluate ------------------------------------------------------------


def test_set_on_infer_takes_model_keys_that_keep_the_weights_shapes(
    trained: Path, sample_set: Path, tmp_path: Path, capsys: Cap, caplog: pytest.LogCaptureFixture
) -> None:
    last = str(trained / "checkpoints" / "last.pt")
    infer = ["infer", "--checkpoint", last, "--data", str(sample_set), "-q"]
    assert main([*infer, "--out", str(tmp_path / "p"), "--set", "model.config.cand_yaw=5"]) == 0
    meta = json.loads((tmp_path / "p" / "meta.json").read_text())
    assert meta["model_config"]["cand_yaw"] == 5 and meta["model_overrides"] == ["model.config.cand_yaw=5"]
    capsys.readouterr()
    assert main([*infer, "--out", str(tmp_path / "q"), "--set", "model.config.dim=32"]) == 1
    err = capsys.readouterr().err
    assert "do not fit this model config" in err and "keep the parameter shapes" in err
    assert main([*infer, "--out", str(tmp_path / "q"), "--set", "train.lr=1"]) == 2
    assert "only model.config.KEY" in capsys.readouterr().err
    with caplog.at_level(logging.WARNING, logger="uvilar.engine"):  # a train-only part switched off: its weights unused
        assert (
            main(
                [
                    "evaluate",
                    "--checkpoint",
                    last,
                    "--data",
                    str(sample_set),
                    "--out",
                    str(tmp_path / "e"),
                    "-q",
                    "--set",
                    "model.config.local_association=false",
                ]
            )
            == 0
        )
    assert any("weights of" in r.getMessage() and "unused" in r.getMessage() for r in caplog.records)


# --- 7. --init-from --------------------------------------------------------------------------


def test_init_from_takes_the_weights_only_and_starts_at_step_zero(
    trained: Path, sample_set: Path, config: Path, tmp_path: Path
) -> None:
    src = trained / "checkpoints" / "last.pt"
    run = tmp_path / "ft"
    cmd = [
        "train",
        "--data",
        str(sample_set),
        "--config",
        str(config),
        "--out",
        str(run),
        "--init-from",
        str(src),
        "--max-steps",
        "2",
        "--no-val",
        "-q",
        "--set",
        "train.lr=0",
    ]
    assert main([*cmd, "--stop-at-step", "1"]) == 0
    ft, before = load_checkpoint(run / "checkpoints" / "last.pt"), load_checkpoint(src)
    assert ft["step"] == 1 and ft["scheduler"]["last_epoch"] == 1 and before["step"] == 2
    assert ft["init_from"] == str(src.resolve()) and ft["init_report"] == {"missing": [], "unexpected": []}
    assert {int(s["step"]) for s in ft["optimizer"]["state"].values()} == {1}  # a new optimizer
    model, _ = model_from_checkpoint(run / "checkpoints" / "last.pt")
    for name, p in model.named_parameters():  # lr 0: the parameters are the checkpoint's
        torch.testing.assert_close(p.detach(), before["state_dict"][name], rtol=0, atol=0, msg=name)
    assert main(cmd) == 0  # rerunning the command resumes the fine-tuning run
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 2


def test_init_from_reports_missing_and_unexpected_and_refuses_other_shapes_or_models(
    trained: Path,
    sample_set: Path,
    config: Path,
    tmp_path: Path,
    capsys: Cap,
    caplog: pytest.LogCaptureFixture,
    tiny_run: dict[str, Any],
) -> None:
    src = str(trained / "checkpoints" / "last.pt")
    cmd = [
        "train",
        "--data",
        str(sample_set),
        "--config",
        str(config),
        "--init-from",
        src,
        "--max-steps",
        "1",
        "--no-val",
        "-q",
    ]
    with caplog.at_level(logging.WARNING, logger="uvilar.engine"):
        assert (
            main(
                [
                    *cmd,
                    "--out",
                    str(tmp_path / "a"),
                    "--set",
                    "model.config.local_association=false",
                    "--set",
                    "model.config.view_layers=2",
                ]
            )
            == 0
        )
    report = load_checkpoint(tmp_path / "a" / "checkpoints" / "last.pt")["init_report"]
    assert report["missing"] and all(k.startswith("view.") or ".1." in k for k in report["missing"])
    assert report["unexpected"] and all("la" in k for k in report["unexpected"])
    text = " ".join(r.getMessage() for r in caplog.records)
    assert f"{len(report['missing'])} weights are not in the checkpoint" in text and "unused" in text
    capsys.readouterr()
    assert main([*cmd, "--out", str(tmp_path / "b"), "--set", "model.config.dim=24"]) == 1
    assert "do not fit this model config" in capsys.readouterr().err
    tm = tmp_path / "tm.yaml"
    tm.write_text(yaml.safe_dump({**tiny_run, "model": {"name": "template-matching", "config": {}}}))
    assert (
        main(
            [
                "train",
                "--data",
                str(sample_set),
                "--config",
                str(tm),
                "--init-from",
                src,
                "--out",
                str(tmp_path / "c"),
                "--max-steps",
                "1",
                "--no-val",
                "-q",
            ]
        )
        == 1
    )
    assert "holds a 'uvilar' model but the config trains 'template-matching'" in capsys.readouterr().err


# --- 8. a set moved to another machine: --store and --data-root ------------------------------


@pytest.fixture(scope="module")
def moved(world: SyntheticLocalizationDataset, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(set, its new root): a set with images relative to its data root, moved with its store."""
    before = tmp_path_factory.mktemp("before")
    exported = read_sample_set(export_sample_set(world, before, {"train": range(4), "val": range(4, 6)}))
    write_sample_set(
        before / "rel",
        exported.samples,
        stores={"world": before / "world.zarr"},
        noise=exported.noise,
        crop_size_m=exported.crop_size_m,
        search_radius_m=exported.search_radius_m,
        search_yaw_deg=exported.search_yaw_deg,
        data_root=before,
    )
    after = tmp_path_factory.mktemp("after") / "moved"
    shutil.move(before, after)
    return after / "rel", after


def test_a_moved_set_is_read_with_store_and_data_root(
    moved: tuple[Path, Path], config: Path, tmp_path: Path, capsys: Cap
) -> None:
    set_dir, root = moved
    run, ckpt = tmp_path / "run", str(tmp_path / "run" / "checkpoints" / "last.pt")
    train = ["train", "--data", str(set_dir), "--config", str(config), "--out", str(run), "--max-steps", "2", "-q"]
    assert main(train) == 1
    assert "--store KEY=PATH" in capsys.readouterr().err
    where = ["--store", str(root / "world.zarr"), "--data-root", str(root)]  # a bare PATH: the set's only store
    assert main([*train, *where]) == 0
    assert load_checkpoint(run / "checkpoints" / "best.pt")["best_source"] == "validation"  # val read the same way
    assert (
        main(["infer", "--checkpoint", ckpt, "--data", str(set_dir), "--out", str(tmp_path / "p"), "-q", *where]) == 0
    )
    assert (
        main(
            [
                "evaluate",
                "--checkpoint",
                ckpt,
                "--data",
                str(set_dir),
                "--out",
                str(tmp_path / "e"),
                "-q",
                "--store",
                f"world={root / 'world.zarr'}",
                "--data-root",
                str(root),
            ]
        )
        == 0
    )
    capsys.readouterr()  # track reads the set (its stores found) and then needs odometry, which this set lacks
    assert (
        main(
            [
                "track",
                "--checkpoint",
                ckpt,
                "--data",
                str(set_dir),
                "--split",
                "val",
                "--out",
                str(tmp_path / "t"),
                "-q",
                *where,
            ]
        )
        == 1
    )
    assert "have no odometry" in capsys.readouterr().err
    assert (
        main(
            [
                "infer",
                "--checkpoint",
                ckpt,
                "--data",
                str(set_dir),
                "--out",
                str(tmp_path / "q"),
                "-q",
                "--store",
                "nope=/x",
                "--data-root",
                str(root),
            ]
        )
        == 2
    )
    assert "has no store 'nope'; its stores are world" in capsys.readouterr().err
    assert (
        main(
            [
                "infer",
                "--checkpoint",
                ckpt,
                "--data",
                "synthetic:2",
                "--out",
                str(tmp_path / "s"),
                "-q",
                "--data-root",
                str(root),
            ]
        )
        == 2
    )
