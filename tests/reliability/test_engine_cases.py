"""The bad-input matrix, engine and CLI-global side: `uvilar train | infer | evaluate | track` and `uvilar`.

Each bad case asserts: the exit status, one error line that names the fix, no output that looks
complete (no prediction ``meta.json``, no new checkpoint) and every input untouched (checksums
before and after). The good cases next to them check the behaviour that replaces the bad one
(a replacement of the tool's own predictions, a resume that is exact).
"""

from __future__ import annotations

import json
import shutil
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml

from uvilar.engine.checkpoint import load_checkpoint, save_checkpoint
from uvilar.engine.outputs import OutputLock
from uvilar.engine.viz import figure_file_name
from uvilar.sim.synthetic import SyntheticLocalizationDataset, export_sample_set

from .conftest import (
    Result,
    assert_nothing_read_outside,
    assert_one_line_error,
    assert_untouched,
    cli,
    cli_closed_stdout,
    digest,
    files_opened,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory, tiny_run_config: Callable[..., dict[str, Any]]) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    path.write_text(yaml.safe_dump(tiny_run_config(train={"epochs": 2})))
    return path


@pytest.fixture(scope="module")
def run(tiny: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run of one step on synthetic:2 (read-only: copy it to change it)."""
    out = tmp_path_factory.mktemp("run") / "run"
    r = cli("train", "--data", "synthetic:2", "--config", tiny, "--out", out, "--max-steps", "1", "--no-val", "-q")
    assert r.rc == 0, r.err
    return out


@pytest.fixture(scope="module")
def ckpt(run: Path) -> Path:
    return run / "checkpoints" / "last.pt"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real sample set (``world/set``) with its store and images (read-only)."""
    ds = SyntheticLocalizationDataset(num_samples=4, image_hw=(32, 64), crop_size_m=32.0, seed=5)
    root = tmp_path_factory.mktemp("world")
    export_sample_set(ds, root, {"train": range(2), "val": range(2, 4)})
    return root


@pytest.fixture(scope="module")
def pred(ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prediction folder written by `uvilar infer` (read-only: copy it to change it)."""
    out = tmp_path_factory.mktemp("pred") / "pred"
    r = cli("infer", "--checkpoint", ckpt, "--data", "synthetic:2", "--out", out, "-q")
    assert r.rc == 0, r.err
    return out


def infer_into(ckpt: Path, out: Path, *extra: str) -> Result:
    return cli("infer", "--checkpoint", ckpt, "--data", "synthetic:2", "--out", out, "-q", *extra)


def foreign_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("a user's file\n")
    return folder


# --- 1. --force replaces only a prediction folder uvilar wrote ------------------------------


@pytest.mark.parametrize("command", ["infer", "evaluate", "track"])
def test_force_refuses_a_foreign_folder(command: str, ckpt: Path, tmp_path: Path) -> None:
    folder = foreign_folder(tmp_path)
    before = digest(folder)
    r = cli(command, "--checkpoint", ckpt, "--data", "synthetic:2", "--out", folder, "--force", "-q")
    assert_one_line_error(r, "not a prediction folder", "another --out", rc=1)
    assert_untouched(before, folder)


def test_infer_force_refuses_a_sample_set(ckpt: Path, world: Path) -> None:
    before = digest(world)
    assert_one_line_error(infer_into(ckpt, world / "set", "--force"), "a sample set", "another --out", rc=1)
    assert_untouched(before, world)


def test_infer_force_refuses_a_tile_store(ckpt: Path, world: Path) -> None:
    before = digest(world)
    assert_one_line_error(infer_into(ckpt, world / "world.zarr", "--force"), "a tile store", "another --out", rc=1)
    assert_untouched(before, world)


def test_infer_force_refuses_a_training_run(ckpt: Path, run: Path) -> None:
    before = digest(run)
    assert_one_line_error(infer_into(ckpt, run, "--force"), "a training run", "another --out", rc=1)
    assert_untouched(before, run)


def test_infer_force_refuses_a_file(ckpt: Path, tmp_path: Path) -> None:
    target = tmp_path / "results.csv"
    target.write_text("frame,error\n")
    before = digest(target)
    assert_one_line_error(infer_into(ckpt, target, "--force"), "is a file", "another --out", rc=1)
    assert_untouched(before, target)


def test_infer_force_refuses_predictions_holding_a_users_file(ckpt: Path, pred: Path, tmp_path: Path) -> None:
    mine = tmp_path / "pred"
    shutil.copytree(pred, mine)
    (mine / "notes.txt").write_text("my analysis\n")
    before = digest(mine)
    assert_one_line_error(infer_into(ckpt, mine, "--force"), "notes.txt", "move them", rc=1)
    assert_untouched(before, mine)


def test_infer_without_force_refuses_an_existing_folder(ckpt: Path, pred: Path, tmp_path: Path) -> None:
    mine = tmp_path / "pred"
    shutil.copytree(pred, mine)
    before = digest(mine)
    assert_one_line_error(infer_into(ckpt, mine), "already exists", "--force", rc=1)
    assert_untouched(before, mine)


def test_infer_force_replaces_its_own_predictions_atomically(ckpt: Path, pred: Path, tmp_path: Path) -> None:
    """The good case: the tool's own folder (with its evaluation files) is replaced; nothing is left beside it."""
    mine = tmp_path / "pred"
    shutil.copytree(pred, mine)
    assert cli("evaluate", mine).rc == 0
    r = infer_into(ckpt, mine, "--force", "--split", "test")
    assert r.rc == 0, r.err
    assert json.loads((mine / "meta.json").read_text())["split"] == "test"
    assert not (mine / "evaluation.json").exists()  # the old folder went as a whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pred"]  # no .partial / .old folder


def test_a_second_command_writing_the_same_predictions_fails_at_once(ckpt: Path, tmp_path: Path) -> None:
    from uvilar.engine.outputs import prediction_lock

    out = tmp_path / "pred"
    with prediction_lock(out):  # another `uvilar infer --out pred` is running
        r = infer_into(ckpt, out)
    assert_one_line_error(r, "in use", "another --out", rc=1)
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # its lock file went with it


def test_train_refuses_an_input_as_its_run_folder(tiny: Path, world: Path) -> None:
    before = digest(world)
    r = cli("train", "--data", world / "set", "--config", tiny, "--out", world / "set", "--max-steps", "1", "-q")
    assert_one_line_error(r, "a sample set", "new folder", rc=1)
    assert_untouched(before, world)


def test_train_refuses_a_foreign_folder(tiny: Path, tmp_path: Path) -> None:
    folder = foreign_folder(tmp_path)
    before = digest(folder)
    r = cli("train", "--data", "synthetic:2", "--config", tiny, "--out", folder, "--max-steps", "1", "--no-val", "-q")
    assert_one_line_error(r, "not a uvilar run", "new or empty folder", rc=1)
    assert_untouched(before, folder)


def test_a_second_training_into_a_busy_run_fails_at_once(tiny: Path, run: Path, tmp_path: Path) -> None:
    busy = tmp_path / "run"
    shutil.copytree(run, busy)
    before = {k: v for k, v in digest(busy).items() if k != ".lock"}
    with OutputLock(busy):  # another `uvilar train` holds it
        r = cli("train", "--data", "synthetic:2", "--config", tiny, "--out", busy, "--max-steps", "2", "--no-val", "-q")
    assert_one_line_error(r, "in use", "another --out", rc=1)
    assert {k: v for k, v in digest(busy).items() if k != ".lock"} == before


# --- 2. Ctrl-C mid-step: the resumed run is the uninterrupted one -------------------------


def test_ctrl_c_mid_step_then_rerun_gives_the_uninterrupted_weights(
    tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from uvilar.model.registry import get_model_class

    args = ("--data", "synthetic:4", "--config", tiny, "--max-steps", "3", "--batch-size", "2", "--no-val", "-q")
    assert cli("train", "--out", tmp_path / "a", *args).rc == 0
    cls = get_model_class("uvilar")
    loss = cls.loss
    calls = {"n": 0}

    def interrupted(self: Any, batch: Any, output: Any) -> Any:  # Ctrl-C after step 3's forward (BatchNorm updated)
        calls["n"] += 1
        if calls["n"] == 3:
            torch.rand(7)  # the unfinished step has drawn from the RNG as well
            raise KeyboardInterrupt
        return loss(self, batch, output)

    monkeypatch.setattr(cls, "loss", interrupted)
    r = cli("train", "--out", tmp_path / "b", *args)
    assert r.rc == 130 and "rerun the same command to resume" in r.err
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")["step"] == 2
    monkeypatch.setattr(cls, "loss", loss)
    assert cli("train", "--out", tmp_path / "b", *args).rc == 0
    a = load_checkpoint(tmp_path / "a" / "checkpoints" / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")
    assert a["step"] == b["step"] == 3
    for key, value in a["state_dict"].items():
        assert torch.equal(b["state_dict"][key], value), key


# --- 3. verified checkpoints --------------------------------------------------------------


def flip_tensor_bytes(path: Path, count: int = 64) -> None:
    """Invert ``count`` bytes in the middle of the largest tensor stored in a torch.save file."""
    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    raw = bytearray(path.read_bytes())
    off = info.header_offset
    name_len, extra_len = (
        int.from_bytes(raw[off + 26 : off + 28], "little"),
        int.from_bytes(raw[off + 28 : off + 30], "little"),
    )
    start = off + 30 + name_len + extra_len + info.file_size // 2 - count // 2
    for k in range(start, start + count):
        raw[k] ^= 0xFF
    path.write_bytes(bytes(raw))


def test_a_checkpoint_with_flipped_bytes_is_refused(ckpt: Path, tmp_path: Path) -> None:
    bad = tmp_path / "model.pt"
    shutil.copy(ckpt, bad)
    flip_tensor_bytes(bad)
    before = digest(bad)
    r = infer_into(bad, tmp_path / "pred")
    assert_one_line_error(r, "model.pt", "damaged", "another checkpoint", "retrain", rc=1)
    assert not (tmp_path / "pred").exists()
    assert_untouched(before, bad)


def test_a_truncated_last_pt_suggests_restart(tiny: Path, run: Path, tmp_path: Path) -> None:
    mine = tmp_path / "run"
    shutil.copytree(run, mine)
    last = mine / "checkpoints" / "last.pt"
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    before = digest(mine)
    r = cli("train", "--data", "synthetic:2", "--config", tiny, "--out", mine, "--max-steps", "2", "--no-val", "-q")
    assert_one_line_error(r, "last.pt", "damaged", "--restart", rc=1)
    assert {k: v for k, v in digest(mine).items() if k != ".lock"} == {k: v for k, v in before.items() if k != ".lock"}


def test_a_checkpoint_from_before_checksums_still_loads(ckpt: Path, tmp_path: Path) -> None:
    """The good case: a file without ``checksum`` (written by an earlier uvilar) loads, unverified."""
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert len(state.pop("checksum")) == 64
    old = tmp_path / "old.pt"
    torch.save(state, old)
    r = infer_into(old, tmp_path / "pred")
    assert r.rc == 0, r.err


def test_a_checkpoint_with_nan_weights_is_refused(ckpt: Path, tmp_path: Path) -> None:
    state = load_checkpoint(ckpt)
    name = next(k for k, v in state["state_dict"].items() if v.is_floating_point())
    state["state_dict"][name] = torch.full_like(state["state_dict"][name], float("nan"))
    bad = tmp_path / "nan.pt"
    save_checkpoint(bad, state)  # a valid checksum: the NaN is what was saved
    r = infer_into(bad, tmp_path / "pred")
    assert_one_line_error(r, "non-finite weights", "earlier checkpoint", rc=1)
    assert not (tmp_path / "pred").exists()


# --- 4. bad values ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--max-steps", "0"),
        ("--max-steps", "-5"),
        ("--epochs", "0"),
        ("--batch-size", "0"),
        ("--stop-at-step", "0"),
        ("--batch-size", "abc"),
    ],
)
def test_train_refuses_counts_below_one(flag: str, value: str, tiny: Path, tmp_path: Path) -> None:
    r = cli("train", "--data", "synthetic:2", "--config", tiny, "--out", tmp_path / "r", flag, value, "-q")
    assert_one_line_error(r, flag, "whole number", rc=2)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("item", "words", "rc"),
    [
        ("train.max_steps=0", ("train.max_steps", "≥ 1"), 1),
        ("train.lr=-1", ("train.lr", "finite number ≥ 0"), 1),
        ("train.lr=.nan", ("train.lr", "finite number ≥ 0"), 1),
        ("train.lr=nan", ("train.lr", "finite number ≥ 0"), 1),
        ("train.weight_decay=-0.1", ("train.weight_decay", "≥ 0"), 1),
        ("train.grad_clip_norm=.inf", ("train.grad_clip_norm", "finite"), 1),
        ("train.warmup_steps=-1", ("train.warmup_steps", "≥ 0"), 1),
        ("train.batch_size=abc", ("train.batch_size", "takes int"), 2),
        ("data.map_resolution_m=0", ("data.map_resolution_m", "> 0"), 1),
        ("data.image_size=[0,64]", ("data.image_size", "[HEIGHT, WIDTH]"), 1),
        ("data.augment_strength=-1", ("data.augment_strength", "≥ 0"), 1),
        ("model.name=nosuch", ("unknown model 'nosuch'", "set model.name"), 1),
    ],
)
def test_train_refuses_bad_config_values(
    item: str, words: tuple[str, ...], rc: int, tiny: Path, tmp_path: Path
) -> None:
    r = cli("train", "--data", "synthetic:2", "--config", tiny, "--out", tmp_path / "r", "--set", item, "-q")
    assert_one_line_error(r, *words, rc=rc)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("section", "key", "value", "word"),
    [
        ("train", "batch_size", "abc", "takes int"),
        ("train", "lr", -1, "finite number ≥ 0"),
        ("train", "lr", "1e-3x", "takes float"),
        ("model", "name", "nosuch", "set model.name"),
    ],
)
def test_train_refuses_bad_values_in_the_config_file(
    section: str, key: str, value: Any, word: str, tmp_path: Path, tiny_run_config: Callable[..., dict[str, Any]]
) -> None:
    d = tiny_run_config(train={"epochs": 2})
    d[section][key] = value
    config = tmp_path / "bad.yaml"
    config.write_text(yaml.safe_dump(d))
    before = digest(config)
    r = cli("train", "--data", "synthetic:2", "--config", config, "--out", tmp_path / "r", "-q")
    assert_one_line_error(r, word, rc=1)
    assert not (tmp_path / "r").exists()
    assert_untouched(before, config)


@pytest.mark.parametrize("command", ["train", "infer", "evaluate", "track"])
def test_an_unknown_device_is_one_line(command: str, ckpt: Path, tiny: Path, tmp_path: Path) -> None:
    args: list[str | Path] = ["--config", tiny] if command == "train" else ["--checkpoint", ckpt]
    r = cli(command, "--data", "synthetic:2", "--out", tmp_path / "o", "--device", "tpu", *args, "-q")
    assert_one_line_error(r, "--device 'tpu'", "use cpu or cuda", rc=2)
    assert not (tmp_path / "o").exists()


def test_nan_loss_stops_training_naming_the_step(tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from uvilar.model.registry import get_model_class

    cls = get_model_class("uvilar")
    loss = cls.loss
    calls = {"n": 0}

    def nan_at_step_2(self: Any, batch: Any, output: Any) -> Any:
        calls["n"] += 1
        out = loss(self, batch, output)
        if calls["n"] == 2:
            out["total"] = out["total"] * float("nan")
        return out

    monkeypatch.setattr(cls, "loss", nan_at_step_2)
    r = cli(
        "train",
        "--data",
        "synthetic:2",
        "--config",
        tiny,
        "--out",
        tmp_path / "r",
        "--max-steps",
        "3",
        "--batch-size",
        "1",
        "--no-val",
        "-q",
    )
    assert_one_line_error(r, "non-finite loss in step 2", "train.lr", "--restart", rc=1)
    last = load_checkpoint(tmp_path / "r" / "checkpoints" / "last.pt")
    assert last["step"] == 1  # the last finished step, finite
    best = tmp_path / "r" / "checkpoints" / "best.pt"
    for state in [last] + ([load_checkpoint(best)] if best.exists() else []):
        assert all(torch.isfinite(v).all() for v in state["state_dict"].values() if v.is_floating_point())


def test_nan_gradients_stop_training_before_the_update(
    tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from uvilar.model.registry import get_model_class

    cls = get_model_class("uvilar")
    loss = cls.loss

    def nan_gradient(self: Any, batch: Any, output: Any) -> Any:
        out = loss(self, batch, output)
        p = next(self.parameters())
        out["total"] = out["total"] + torch.sqrt(p.sum() - p.sum().detach())  # 0, its gradient inf
        return out

    monkeypatch.setattr(cls, "loss", nan_gradient)
    r = cli(
        "train",
        "--data",
        "synthetic:2",
        "--config",
        tiny,
        "--out",
        tmp_path / "r",
        "--max-steps",
        "2",
        "--set",
        "train.grad_clip_norm=0",
        "--no-val",
        "-q",
    )
    assert_one_line_error(r, "non-finite gradients in step 1", "train.lr", rc=1)
    assert not (tmp_path / "r" / "checkpoints").exists()


def test_frame_ids_that_sanitize_alike_get_their_own_figures(
    ckpt: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ids = ["a/b", "a_b", "a b", "a:b"]
    used: set[str] = set()
    names = [figure_file_name(i, used) for i in ids]
    assert len(set(names)) == 4 and names[1] == "a_b"
    assert figure_file_name("a/b", set()) == names[0]  # stable: the same id, the same file
    getitem = SyntheticLocalizationDataset.__getitem__

    def renamed(self: SyntheticLocalizationDataset, index: int) -> dict[str, Any]:
        return {**getitem(self, index), "frame_id": ids[index]}

    monkeypatch.setattr(SyntheticLocalizationDataset, "__getitem__", renamed)
    r = cli("infer", "--checkpoint", ckpt, "--data", "synthetic:4", "--out", tmp_path / "p", "--figures", "4", "-q")
    assert r.rc == 0, r.err
    assert len(list((tmp_path / "p" / "figures").glob("*.png"))) == 4


# --- 5. CLI-global: internal errors, --debug, broken pipe, paths under a file, s3:// -----------


def test_an_unexpected_exception_is_one_line_and_debug_shows_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import uvilar.cli.model as commands

    def boom(args: Any) -> int:
        raise RuntimeError("boom")

    monkeypatch.setattr(commands, "cmd_models_list", boom)
    r = cli("models", "list")
    assert_one_line_error(r, "internal error: RuntimeError: boom", "--debug", rc=1)
    with pytest.raises(RuntimeError, match="boom"):
        cli("--debug", "models", "list")
    with pytest.raises(RuntimeError, match="boom"):
        cli("models", "list", "--debug")
    monkeypatch.setenv("UVILAR_DEBUG", "1")
    with pytest.raises(RuntimeError, match="boom"):
        cli("models", "list")


def test_debug_shows_the_traceback_of_a_user_error(tmp_path: Path) -> None:
    r = cli("--debug", "infer", "--checkpoint", tmp_path / "none.pt", "--data", "synthetic:1", "--out", tmp_path / "p")
    assert r.rc == 1 and "Traceback" in r.err and "uvilar: error: checkpoint" in r.err


@pytest.mark.parametrize("args", [("models", "list"), ("--help",)])
def test_a_closed_pipe_ends_quietly(args: tuple[str, ...]) -> None:
    """``uvilar … | head``: no traceback; status 141 as for SIGPIPE (argparse's --help ignores the error: 0)."""
    r = cli_closed_stdout(*args)
    assert r.rc == (0 if args == ("--help",) else 141), r.err
    assert "Traceback" not in r.err and "BrokenPipe" not in r.err and "Exception ignored" not in r.err


@pytest.mark.parametrize("command", ["train", "infer", "evaluate", "track"])
def test_out_under_a_regular_file_is_one_line(command: str, ckpt: Path, tiny: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file.txt"
    blocker.write_text("not a folder\n")
    before = digest(blocker)
    args: list[str | Path] = ["--config", tiny] if command == "train" else ["--checkpoint", ckpt]
    r = cli(command, "--data", "synthetic:2", "--out", blocker / "out", *args, "-q")
    assert_one_line_error(r, "file.txt", "which is a file", "parent folders are folders", rc=1)
    assert_untouched(before, blocker)


def test_plot_under_a_regular_file_is_one_line(world: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file.txt"
    blocker.write_text("not a folder\n")
    r = cli("datasets", "info", world / "set", "--plot", blocker / "plot.png")
    assert_one_line_error(r, "file.txt", rc=1)
    assert blocker.read_text() == "not a folder\n"


def test_an_os_error_anywhere_is_one_line_naming_the_path(monkeypatch: pytest.MonkeyPatch) -> None:
    import uvilar.cli.model as commands

    def denied(args: Any) -> int:
        raise PermissionError(13, "Permission denied", "/data/runs")

    monkeypatch.setattr(commands, "cmd_models_list", denied)
    assert_one_line_error(cli("models", "list"), "/data/runs", "permissions", rc=1)


def test_a_url_as_data_is_one_line(ckpt: Path, tmp_path: Path) -> None:
    r = infer_into(ckpt, tmp_path / "p")  # sanity: the same command works with local data
    assert r.rc == 0, r.err
    r = cli("infer", "--checkpoint", ckpt, "--data", "s3://bucket/set", "--out", tmp_path / "q", "-q")
    assert_one_line_error(r, "s3://bucket/set", "local folder", "copy it", rc=1)


def test_an_s3_store_without_s3fs_names_the_extra(
    ckpt: Path, world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "s3fs", None)  # as if the remote extra were not installed
    before = digest(world)
    r = cli(
        "infer",
        "--checkpoint",
        ckpt,
        "--data",
        world / "set",
        "--store",
        "s3://bucket/world.zarr",
        "--out",
        tmp_path / "p",
        "-q",
    )
    assert_one_line_error(r, "s3fs", "pip install 'uvilar[remote]'", rc=1)
    assert not (tmp_path / "p").exists()
    assert_untouched(before, world)


@pytest.mark.parametrize(
    ("flag", "value", "words", "rc"),
    [
        ("--gate", "abc", ("--gate 'abc'", "between 0 and 1"), 2),
        ("--gate", "nan", ("--gate nan", "between 0 and 1"), 2),
        ("--gate", "2", ("--gate 2", "between 0 and 1"), 2),
        ("--fixed-sigma", "nan,0.5,1", ("fixed σ", "three positive numbers"), 1),
        ("--fixed-sigma", "0.5,0.5", ("--fixed-sigma", "X_M,Y_M,YAW_DEG"), 2),
        ("--sigma-scale", "-1,1,1", ("σ scale", "three positive numbers"), 1),
        ("--figures", "-1", ("--figures", "whole number ≥ 0"), 2),
    ],
)
def test_track_refuses_bad_values(
    flag: str, value: str, words: tuple[str, ...], rc: int, ckpt: Path, tmp_path: Path
) -> None:
    r = cli("track", "--checkpoint", ckpt, "--data", "synthetic:2", "--out", tmp_path / "t", flag, value)
    assert_one_line_error(r, *words, rc=rc)
    assert not (tmp_path / "t").exists()


def test_a_value_starting_with_a_minus_is_the_options_value() -> None:
    from uvilar.cli.main import build_parser, join_negative_values

    argv = ["track", "--sigma-scale", "-1,1,1", "--gate", "0.9", "-q"]
    assert join_negative_values(build_parser(), argv) == ["track", "--sigma-scale=-1,1,1", "--gate", "0.9", "-q"]


@pytest.mark.parametrize(("flag", "value"), [("--batch-size", "0"), ("--figures", "-2"), ("--batch-size", "x")])
def test_infer_refuses_bad_counts(flag: str, value: str, ckpt: Path, tmp_path: Path) -> None:
    assert_one_line_error(infer_into(ckpt, tmp_path / "p", flag, value), flag, "whole number", rc=2)
    assert not (tmp_path / "p").exists()


def test_nan_predictions_are_reported(ckpt: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    getitem = SyntheticLocalizationDataset.__getitem__

    def nan_prior(self: SyntheticLocalizationDataset, index: int) -> dict[str, Any]:
        item = getitem(self, index)
        return {**item, "images": item["images"] * float("nan")} if index == 0 else item

    monkeypatch.setattr(SyntheticLocalizationDataset, "__getitem__", nan_prior)
    r = infer_into(ckpt, tmp_path / "p")
    assert r.rc == 0, r.err
    assert "warning: 1 of 2 frames have a non-finite pose" in r.err or "warning: 2 of 2" in r.err


# --- evaluation integrity: scored only against the set's own ground truth -------------------------------


def _edit_predictions(pred: Path, out: Path, edit: Callable[[list[dict[str, Any]]], list[dict[str, Any]]]) -> Path:
    """A copy of ``pred`` at ``out`` whose rows ``edit`` changed."""
    shutil.copytree(pred, out)
    rows = [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines() if line.strip()]
    (out / "predictions.jsonl").write_text("".join(json.dumps(r) + "\n" for r in edit(rows)))
    return out


def _evaluation(pred: Path) -> dict[str, Any]:
    r = cli("evaluate", pred)
    assert r.rc == 0, r.err
    summary: dict[str, Any] = json.loads((pred / "evaluation.json").read_text())["summary"]
    return summary


def test_a_gt_pose_copied_from_the_prediction_does_not_score_zero(pred: Path, tmp_path: Path) -> None:
    honest = _evaluation(_edit_predictions(pred, tmp_path / "honest", lambda rows: rows))
    forged = _edit_predictions(
        pred, tmp_path / "forged", lambda rows: [{**r, "gt_pose_world": r["pose_world"]} for r in rows]
    )
    summary = _evaluation(forged)
    assert summary == honest and summary["lateral_m_mae"] + summary["longitudinal_m_mae"] > 0
    assert summary["num_missing"] == 0 and summary["ground_truth"]["data"] == "synthetic:2"


def _first(rows: list[dict[str, Any]], **change: Any) -> list[dict[str, Any]]:
    return [{**rows[0], **change}, *rows[1:]]


BAD_PREDICTIONS: dict[str, tuple[Callable[[list[dict[str, Any]]], list[dict[str, Any]]], tuple[str, ...]]] = {
    "duplicate_frame": (lambda rows: [*rows, rows[0]], ("both predict frame", "predict again")),
    "unknown_frame": (
        lambda rows: _first(rows, frame_id="not-in-the-set"),
        ("frame 'not-in-the-set' is not in split", "predict again"),
    ),
    "nan_pose": (lambda rows: _first(rows, pose_world=[float("nan"), 0.0, 0.0]), ("pose_world", "not 3 finite")),
    "inf_pose": (lambda rows: _first(rows, pose_world=[1e400, 0.0, 0.0]), ("pose_world", "not 3 finite")),
    "pose_a_string": (lambda rows: _first(rows, pose_world="here"), ("pose_world", "not 3 finite")),
    "negative_sigma": (lambda rows: _first(rows, sigma=[-1.0, 1.0, 0.1]), ("sigma", "≥ 0")),
    "nan_sigma": (lambda rows: _first(rows, sigma=[float("nan"), 1.0, 0.1]), ("sigma", "≥ 0")),
    "no_frame_id": (
        lambda rows: [{k: v for k, v in rows[0].items() if k != "frame_id"}, *rows[1:]],
        ("line 1", "frame_id"),
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_PREDICTIONS))
def test_evaluate_refuses_predictions_that_cannot_be_scored(pred: Path, tmp_path: Path, case: str) -> None:
    edit, words = BAD_PREDICTIONS[case]
    bad = _edit_predictions(pred, tmp_path / "p", edit)
    before = digest(bad)
    assert_one_line_error(cli("evaluate", bad), *words, rc=1)
    assert_untouched(before, bad)  # no evaluation.json written


def test_a_frame_of_the_split_without_a_prediction_is_reported(pred: Path, tmp_path: Path) -> None:
    partial = _edit_predictions(pred, tmp_path / "p", lambda rows: rows[1:])
    r = cli("evaluate", partial)
    assert r.rc == 0, r.err
    summary = json.loads((partial / "evaluation.json").read_text())["summary"]
    assert summary["num_missing"] == 1 and summary["missing_frames"] == ["synthetic-1-000000"]  # split val: seed 1
    assert "not predicted: 1 frames of split" in r.out


@pytest.mark.parametrize("meta_edit", ["no_data", "set_elsewhere"])
def test_evaluate_without_the_predicted_set_is_one_line(pred: Path, tmp_path: Path, meta_edit: str) -> None:
    bad = _edit_predictions(pred, tmp_path / "p", lambda rows: rows)
    meta = json.loads((bad / "meta.json").read_text())
    if meta_edit == "no_data":
        del meta["data"]
    else:
        meta["data"] = str(tmp_path / "gone")
    (bad / "meta.json").write_text(json.dumps(meta))
    before = digest(bad)
    assert_one_line_error(cli("evaluate", bad), "sample set", "--checkpoint", rc=1)
    assert_untouched(before, bad)


def test_evaluate_scores_a_real_set_against_its_samples(ckpt: Path, world: Path, tmp_path: Path) -> None:
    """A set's ground truth comes from its samples.jsonl: a forged row GT changes nothing."""
    out = tmp_path / "p"
    assert cli("infer", "--checkpoint", ckpt, "--data", world / "set", "--split", "val", "--out", out, "-q").rc == 0
    honest = _evaluation(out)
    forged = _edit_predictions(
        out, tmp_path / "f", lambda rows: [{**r, "gt_pose_world": r["pose_world"]} for r in rows]
    )
    assert _evaluation(forged) == honest
    assert honest["lateral_m_mae"] + honest["longitudinal_m_mae"] > 0  # an untrained model: not a perfect score
    assert honest["ground_truth"] == {"data": str(world / "set"), "split": "val"} and honest["num_frames"] == 2


# --- a shared set read by train / infer / evaluate: no file outside its roots, no request, no hang ----------


def _hostile_copy(world: Path, tmp_path: Path, image: str | None = None, store: str | None = None) -> Path:
    """A copy of the world (set, store, images) whose first sample names ``image`` / whose store is ``store``."""
    root = tmp_path / "world"
    shutil.copytree(world, root)
    s = root / "set"
    if image is not None:
        lines = (s / "samples.jsonl").read_text().splitlines()
        first = json.loads(lines[0])
        first["frame"]["cameras"][0]["image_path"] = image
        (s / "samples.jsonl").write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")
    if store is not None:
        m = json.loads((s / "manifest.json").read_text())
        m["stores"]["world"]["path"] = store
        (s / "manifest.json").write_text(json.dumps(m))
    return s


@pytest.mark.parametrize("command", ["infer", "train", "evaluate"])
@pytest.mark.parametrize("image", ["../../../../../../../../etc/passwd", "/etc/hostname"])
def test_a_set_naming_a_file_outside_its_root_is_refused(
    command: str, image: str, ckpt: Path, tiny: Path, world: Path, tmp_path: Path
) -> None:
    s = _hostile_copy(world, tmp_path, image=image)
    before = digest(tmp_path / "world")
    out = tmp_path / "out"
    args: list[str | Path] = {
        "infer": ["infer", "--checkpoint", ckpt, "--data", s, "--split", "train", "--out", out, "-q"],
        "evaluate": ["evaluate", "--checkpoint", ckpt, "--data", s, "--split", "train", "--out", out],
        "train": ["train", "--data", s, "--config", tiny, "--out", out, "--max-steps", "1", "--no-val", "-q"],
    }[command]
    with files_opened() as opened:
        r = cli(*args)
    assert_one_line_error(r, "lies outside the data root", "--data-root", rc=1)
    assert any(p.endswith("samples.jsonl") for p in opened)  # the hook sees the reads
    assert_nothing_read_outside(opened, tmp_path, ckpt.parent, tiny)
    assert not (out / "meta.json").exists() and not (out / "checkpoints").exists()
    assert_untouched(before, tmp_path / "world")


def test_a_url_store_in_a_shared_set_sends_no_request(
    ckpt: Path, world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import socket

    monkeypatch.delenv("UVILAR_ALLOW_REMOTE_STORES", raising=False)
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(8)
        srv.setblocking(False)
        s = _hostile_copy(world, tmp_path, store=f"http://127.0.0.1:{srv.getsockname()[1]}/store.zarr")
        r = cli("infer", "--checkpoint", ckpt, "--data", s, "--split", "train", "--out", tmp_path / "p", "-q")
        assert_one_line_error(r, "is a URL", "UVILAR_ALLOW_REMOTE_STORES=1", "--store world=PATH", rc=1)
        with pytest.raises(BlockingIOError):
            srv.accept()  # nothing connected
    assert not (tmp_path / "p").exists()


def test_an_image_that_is_a_fifo_fails_at_once(ckpt: Path, world: Path, tmp_path: Path) -> None:
    import os

    from .conftest import cli_subprocess

    s = _hostile_copy(world, tmp_path)
    first = json.loads((s / "samples.jsonl").read_text().splitlines()[0])["frame"]["cameras"][0]["image_path"]
    image = tmp_path / "world" / first
    image.unlink()
    os.mkfifo(image)
    r = cli_subprocess(
        "infer",
        "--checkpoint",
        ckpt,
        "--data",
        s,
        "--split",
        "train",
        "--out",
        tmp_path / "p",
        "--data-root",
        tmp_path / "world",
        "-q",
        timeout=180,
    )
    assert_one_line_error(r, "FIFO", "not a regular file", rc=1)
    assert not (tmp_path / "p" / "meta.json").exists()
    assert not list(tmp_path.glob(".p*")), "a lock or staging folder left behind"


# --- hostile checkpoints: checked against their weights before anything is allocated; never unsafe advice ---


class _Gadget:
    """A class a hostile pickle references (weights_only refuses to build it)."""


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@pytest.mark.parametrize(
    ("dim", "words"), [(200000, ("would have", "weights, more than")), (32, ("do not fit this model config",))]
)
def test_a_checkpoint_whose_config_does_not_fit_its_weights_allocates_nothing(
    ckpt: Path, tmp_path: Path, dim: int, words: tuple[str, ...]
) -> None:
    state = load_checkpoint(ckpt)
    state["model_config"] = {**state["model_config"], "dim": dim}
    bad = tmp_path / "dim.pt"
    save_checkpoint(bad, state)  # a valid checksum: the config is what was saved
    peak = _peak_rss_mb()
    r = infer_into(bad, tmp_path / "pred")
    assert_one_line_error(r, *words, rc=1)
    assert _peak_rss_mb() - peak < 300, "the hostile config's model was allocated"
    assert not (tmp_path / "pred").exists()


@pytest.mark.parametrize(
    "change",
    [
        {"model_config": [1, 2]},
        {"model_name": None},
        {"state_dict": {"backbone.weight": "not a tensor"}},
        {"state_dict": None},
    ],
)
def test_a_checkpoint_with_a_malformed_record_is_one_line(ckpt: Path, tmp_path: Path, change: dict[str, Any]) -> None:
    state = {**load_checkpoint(ckpt), **change}
    bad = tmp_path / "bad.pt"
    save_checkpoint(bad, state)
    r = infer_into(bad, tmp_path / "pred")
    assert_one_line_error(r, "bad.pt", rc=1)
    assert not (tmp_path / "pred").exists()


def _hostile_zip(path: Path) -> Path:
    torch.save({"format": "uvilar-checkpoint/1", "state_dict": {}, "gadget": _Gadget()}, path)
    return path


def test_a_checkpoint_holding_pickled_objects_never_suggests_unsafe_loading(tmp_path: Path) -> None:
    bad = _hostile_zip(tmp_path / "hostile.pt")
    r = infer_into(bad, tmp_path / "pred")
    assert_one_line_error(r, "pickled python objects", "never loads", rc=1)
    assert "weights_only" not in r.err and "weights_only" not in r.out
    assert not (tmp_path / "pred").exists()


def test_a_pretrained_backbone_holding_pickled_objects_is_one_safe_line(tiny: Path, tmp_path: Path) -> None:
    bad = _hostile_zip(tmp_path / "resnet.pth")
    r = cli(
        "train",
        "--data",
        "synthetic:2",
        "--config",
        tiny,
        "--out",
        tmp_path / "run",
        "--max-steps",
        "1",
        "--no-val",
        "-q",
        "--set",
        f"model.config.pretrained_backbone={bad}",
    )
    assert_one_line_error(r, "resnet.pth", "pickled python objects", "plain state-dict", rc=1)
    assert "weights_only" not in r.err
    assert not (tmp_path / "run" / "checkpoints").exists()


@pytest.mark.parametrize("kind", ["fifo", "folder"])
def test_a_checkpoint_that_is_not_a_regular_file_is_one_line(tmp_path: Path, kind: str) -> None:
    import os

    from .conftest import cli_subprocess

    bad = tmp_path / "model.pt"
    if kind == "fifo":
        os.mkfifo(bad)
    else:
        bad.mkdir()
    r = cli_subprocess(
        "infer", "--checkpoint", bad, "--data", "synthetic:2", "--out", tmp_path / "p", "-q", timeout=120
    )
    assert_one_line_error(r, "model.pt", "not a regular file" if kind == "fifo" else "is a folder", rc=1)
    assert not (tmp_path / "p").exists()


# --- run files from strangers: bounded YAML --------------------------------------------------------------

LAUGHS = (
    "\n".join(
        [f"l0: &l0 [{', '.join(['lol'] * 9)}]"]
        + [f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, 9)]
        + ["model: {name: uvilar, config: {dim: *l8}}"]
    )
    + "\n"
)


@pytest.mark.parametrize("case", ["laughs", "deep", "fifo", "huge_value"])
def test_a_hostile_run_file_is_one_short_line(tmp_path: Path, case: str) -> None:
    import os
    import time

    from .conftest import cli_subprocess

    cfg = tmp_path / "run.yaml"
    if case == "fifo":
        os.mkfifo(cfg)
    else:
        cfg.write_text(
            {
                "laughs": LAUGHS,
                "deep": "train: " + "[" * 500 + "]" * 500 + "\n",
                "huge_value": "train: {lr: '" + "x" * 100_000 + "'}\n",
            }[case]
        )
    start = time.monotonic()
    r = cli_subprocess("train", "--data", "synthetic:2", "--config", cfg, "--out", tmp_path / "run", "-q", timeout=120)
    assert time.monotonic() - start < 60
    words = {
        "laughs": ("run.yaml", "expands to more than"),
        "deep": ("run.yaml", "nests deeper than"),
        "fifo": ("run.yaml", "not a regular file"),
        "huge_value": ("train.lr", "it takes"),
    }[case]
    assert_one_line_error(r, *words, rc=1)
    assert len(r.err) < 600, r.err
    assert not (tmp_path / "run").exists()


# --- processes and faults during training: SIGTERM saves as Ctrl-C does; a full disk says so -------------


def test_sigterm_mid_step_saves_last_pt_and_the_rerun_gives_the_uninterrupted_weights(
    tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os
    import signal

    from uvilar.model.registry import get_model_class

    args = ("--data", "synthetic:4", "--config", tiny, "--max-steps", "3", "--batch-size", "2", "--no-val", "-q")
    assert cli("train", "--out", tmp_path / "a", *args).rc == 0
    cls = get_model_class("uvilar")
    loss = cls.loss
    calls = {"n": 0}

    def terminated(self: Any, batch: Any, output: Any) -> Any:  # SIGTERM after step 3's forward
        calls["n"] += 1
        if calls["n"] == 3:
            torch.rand(7)
            os.kill(os.getpid(), signal.SIGTERM)  # as `kill PID` / a job scheduler sends it
        return loss(self, batch, output)

    monkeypatch.setattr(cls, "loss", terminated)
    r = cli("train", "--out", tmp_path / "b", *args)
    assert r.rc == 130 and "rerun the same command to resume" in r.err
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is the run's only
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")["step"] == 2
    monkeypatch.setattr(cls, "loss", loss)
    assert cli("train", "--out", tmp_path / "b", *args).rc == 0
    a = load_checkpoint(tmp_path / "a" / "checkpoints" / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")
    assert a["step"] == b["step"] == 3
    for key, value in a["state_dict"].items():
        assert torch.equal(b["state_dict"][key], value), key


def test_a_full_disk_while_saving_a_checkpoint_says_disk_full(
    tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The checkpoint's temporary file is /dev/full (every write: ENOSPC), as on a full disk."""
    import uvilar.io

    full = tmp_path / "full"
    full.symlink_to("/dev/full")
    real = uvilar.io.temporary_name
    monkeypatch.setattr(uvilar.io, "temporary_name", lambda p: full if Path(p).suffix == ".pt" else real(p))
    r = cli(
        "train",
        "--data",
        "synthetic:2",
        "--config",
        tiny,
        "--out",
        tmp_path / "run",
        "--max-steps",
        "1",
        "--no-val",
        "-q",
    )
    assert_one_line_error(r, "disk full", "last.pt", "free space", rc=1)
    assert "inline_container" not in r.err
    assert not (tmp_path / "run" / "checkpoints" / "last.pt").exists()


# the demo report and the released weights' index: outputs never land in an input, a broken index is one line


def _set_of(world: Path) -> Path:
    return next(p.parent for p in sorted(world.rglob("manifest.json")))


@pytest.mark.parametrize("inside", ["set", "store", "pred"])
def test_the_demo_report_is_refused_inside_what_it_reads(world: Path, pred: Path, tmp_path: Path, inside: str) -> None:
    from uvilar.datasets.samples import read_sample_set

    set_dir = _set_of(world)
    store = Path(next(iter(read_sample_set(set_dir).stores.values())))
    target = {"set": set_dir, "store": store, "pred": pred}[inside]
    before = {p: digest(p) for p in (world, pred)}
    r = cli("demo", "--set", set_dir, "--pred", f"m={pred}", "--out", target / "report")
    assert_one_line_error(r, "--out", "is inside the input", "write it outside", rc=1)
    assert not (target / "report").exists()
    for p, d in before.items():
        assert_untouched(d, p)


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (b"{not json", ("not valid JSON", "reinstall uvilar")),
        (b"[1, 2]", ("is not a uvilar-release/1 index", "reinstall uvilar")),
        (b'{"format": "uvilar-release/1", "models": {"x": {"file": "x.pt"}}}', ("is not a uvilar-release/1 index",)),
        (b"[" * 100_000 + b"]" * 100_000, ("reinstall uvilar",)),
        (b"\xff\xfe", ("not UTF-8", "UTF-8")),
        (None, ("release index", "regular file")),  # a FIFO: refused at once, never a hang
    ],
)
def test_a_broken_release_index_is_one_line(tmp_path: Path, content: bytes | None, words: tuple[str, ...]) -> None:
    import os

    root = tmp_path / "weights"
    root.mkdir()
    if content is None:
        os.mkfifo(root / "index.json")
    else:
        (root / "index.json").write_bytes(content)
    assert_one_line_error(cli("release", "list", "--root", root), *words, rc=1)


def test_a_swapped_released_file_is_refused_before_it_is_read(tmp_path: Path, ckpt: Path) -> None:
    from uvilar.release import WEIGHTS_DIR

    root = tmp_path / "weights"
    shutil.copytree(WEIGHTS_DIR, root)
    shutil.copyfile(ckpt, root / "uvilar-demo.pt")  # a valid checkpoint, but not the released one
    before = digest(root)
    assert_one_line_error(cli("release", "verify", "--root", root), "does not match the checksum", rc=1)
    assert_untouched(before, root)
