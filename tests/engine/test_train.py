"""Training: weights-only checkpoints, exact resume after an interruption, logs and plots."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml

from uvilar.datasets.loader import collate
from uvilar.engine.checkpoint import load_checkpoint, model_from_checkpoint
from uvilar.engine.config import RunConfig, load_run_config
from uvilar.engine.train import train
from uvilar.errors import UvilarError
from uvilar.sim.synthetic import SyntheticLocalizationDataset


def dataset(n: int = 6, seed: int = 0) -> SyntheticLocalizationDataset:
    return SyntheticLocalizationDataset(num_samples=n, image_hw=(32, 64), crop_size_m=32.0, seed=seed)


class InterruptAt(torch.utils.data.Dataset[dict[str, Any]]):
    """Raises KeyboardInterrupt (Ctrl-C) when item number ``at`` is requested."""

    def __init__(self, base: SyntheticLocalizationDataset, at: int) -> None:
        self.base, self.at, self.calls = base, at, 0

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> dict[str, Any]:
        self.calls += 1
        if self.calls == self.at:
            raise KeyboardInterrupt
        return self.base[i]


def test_checkpoints_load_weights_only_and_reproduce_outputs(
    tmp_path: Path, run_config: Callable[..., RunConfig]
) -> None:
    data = dataset(4)
    last = train(run_config(max_steps=2), data, tmp_path / "run", collate, quiet=True)
    raw = torch.load(last, map_location="cpu", weights_only=True)  # no pickled classes inside
    assert raw["model_name"] == "uvilar" and raw["step"] == 2
    assert raw["model_config"]["in_channels"] == 4 and raw["model_config"]["map_resolution_m"] == 0.5
    model, _ = model_from_checkpoint(last)
    again, _ = model_from_checkpoint(last)
    batch = collate([data[0], data[1]])
    with torch.no_grad():
        a, b = model.predict(model(batch)), again.predict(again(batch))
    torch.testing.assert_close(a.pose_in_crop, b.pose_in_crop, rtol=0, atol=0)
    resolved = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert resolved["model"]["config"]["in_channels"] == 4
    assert load_run_config(tmp_path / "run" / "config.yaml").model_config == raw["model_config"]


def test_resume_after_an_interruption_matches_an_uninterrupted_run(
    tmp_path: Path, run_config: Callable[..., RunConfig]
) -> None:
    cfg = run_config(epochs=2)  # 6 samples, batch 2 → 3 steps per epoch, 6 in all
    straight = train(cfg, dataset(), tmp_path / "a", collate, quiet=True)
    with pytest.raises(
        KeyboardInterrupt
    ):  # Ctrl-C while loading the 2nd batch of epoch 2 (call 1 is the probe of fill_from_data)
        train(cfg, InterruptAt(dataset(), at=10), tmp_path / "b", collate, quiet=True)
    stopped = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")
    assert (stopped["epoch"], stopped["batch_in_epoch"], stopped["step"]) == (1, 1, 4)
    resumed = train(cfg, dataset(), tmp_path / "b", collate, quiet=True)
    sa, sb = load_checkpoint(straight), load_checkpoint(resumed)
    assert sb["step"] == sa["step"] == 6
    for k, v in sa["state_dict"].items():
        torch.testing.assert_close(sb["state_dict"][k], v, rtol=1e-6, atol=1e-7, msg=k)
    log = [json.loads(x) for x in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log if r["kind"] == "epoch"] == [1, 2]


def assert_same_state(a: dict[str, Any], b: dict[str, Any]) -> None:
    """Bit for bit: weights, buffers (BatchNorm statistics) and the optimizer's moments."""
    for k, v in a["state_dict"].items():
        assert torch.equal(b["state_dict"][k], v), k
    for i, s in a["optimizer"]["state"].items():
        for k, v in s.items():
            assert torch.equal(b["optimizer"]["state"][i][k], v), (i, k)


def test_ctrl_c_in_the_middle_of_a_step_resumes_exactly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, run_config: Callable[..., RunConfig]
) -> None:
    """Ctrl-C after a step's forward pass (BatchNorm statistics updated, random numbers drawn) and
    before its update: last.pt holds the last finished step, and the resumed run ends bit for bit
    where the uninterrupted one does."""
    from uvilar.model.registry import get_model_class

    cfg = run_config(epochs=2)  # 6 samples, batch 2 → 3 steps per epoch, 6 in all
    straight = train(cfg, dataset(), tmp_path / "a", collate, quiet=True)
    cls = get_model_class("uvilar")
    loss = cls.loss
    calls = {"n": 0}

    def interrupted(self: Any, batch: Any, output: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 5:  # step 5: its forward has run
            torch.rand(3)
            raise KeyboardInterrupt
        return loss(self, batch, output)

    monkeypatch.setattr(cls, "loss", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, dataset(), tmp_path / "b", collate, quiet=True)
    stopped = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")
    assert (stopped["epoch"], stopped["batch_in_epoch"], stopped["step"]) == (1, 1, 4)
    monkeypatch.setattr(cls, "loss", loss)
    resumed = train(cfg, dataset(), tmp_path / "b", collate, quiet=True)
    sa, sb = load_checkpoint(straight), load_checkpoint(resumed)
    assert sb["step"] == sa["step"] == 6
    assert_same_state(sa, sb)


@pytest.fixture
def python_sigint_handler() -> Iterator[None]:
    """Python's own SIGINT handler, as in a fresh `uvilar train` process: an earlier test of the
    session (a library it used) may leave another one installed, and the deferral then stands aside."""
    import signal

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.mark.usefixtures("python_sigint_handler")
def test_ctrl_c_during_the_optimizer_update_lets_it_finish(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, run_config: Callable[..., RunConfig]
) -> None:
    """SIGINT while the optimizer updates the weights: the update finishes, last.pt holds that step,
    and the resumed run is the uninterrupted one."""
    import os
    import signal

    import uvilar.engine.train as train_module

    cfg = run_config(epochs=2)
    straight = train(cfg, dataset(), tmp_path / "a", collate, quiet=True)
    make = train_module._optimizer

    def signalling(cfg: Any, params: Any) -> torch.optim.Optimizer:
        opt = make(cfg, params)
        count = {"n": 0}

        def hook(optimizer: Any, args: Any, kwargs: Any) -> None:
            count["n"] += 1
            if count["n"] == 4:
                os.kill(os.getpid(), signal.SIGINT)

        opt.register_step_pre_hook(hook)
        return opt

    monkeypatch.setattr(train_module, "_optimizer", signalling)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, dataset(), tmp_path / "b", collate, quiet=True)
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")["step"] == 4
    monkeypatch.setattr(train_module, "_optimizer", make)
    assert_same_state(
        load_checkpoint(straight), load_checkpoint(train(cfg, dataset(), tmp_path / "b", collate, quiet=True))
    )


def test_training_in_chunks_with_stop_at_step_matches_one_run(
    tmp_path: Path, run_config: Callable[..., RunConfig]
) -> None:
    cfg = run_config(max_steps=5, lr_schedule="cosine")  # 6 samples, batch 2: the pause at 2 is mid-epoch
    straight = train(cfg, dataset(), tmp_path / "a", collate, quiet=True)
    for stop in (2, 4, 5):  # a growing pause point, as the accuracy benchmark's learning curves train
        last = train(cfg, dataset(), tmp_path / "b", collate, quiet=True, stop_at_step=stop)
        assert load_checkpoint(last)["step"] == stop
    sa, sb = load_checkpoint(straight), load_checkpoint(last)
    for k, v in sa["state_dict"].items():
        torch.testing.assert_close(sb["state_dict"][k], v, rtol=1e-6, atol=1e-7, msg=k)
    assert sb["scheduler"]["last_epoch"] == sa["scheduler"]["last_epoch"] == 5


def test_epochs_are_validated_logged_and_plotted(tmp_path: Path, run_config: Callable[..., RunConfig]) -> None:
    train(run_config(epochs=2), dataset(4), tmp_path / "run", collate, val_set=dataset(2, seed=1), quiet=True)
    rows = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r["kind"] == "epoch"]
    assert len(rows) == 2
    for r in rows:
        assert r["val"]["num_frames"] == 2 and r["val"]["lateral_m_mae"] >= 0
        assert {"total", "pu", "ga", "la", "hist", "coarse", "fine"} <= set(r["train"])
    assert (tmp_path / "run" / "metrics.png").stat().st_size > 1000
    assert {p.name for p in (tmp_path / "run" / "checkpoints").iterdir()} == {
        "last.pt",
        "best.pt",
        "epoch_001.pt",
        "epoch_002.pt",
    }


def test_resuming_another_model_is_refused(
    tmp_path: Path, run_config: Callable[..., RunConfig], tiny_run: dict[str, Any]
) -> None:
    train(run_config(max_steps=1), dataset(2), tmp_path / "run", collate, quiet=True)
    other = RunConfig.from_dict({**tiny_run, "model": {"name": "template-matching", "config": {}}})
    with pytest.raises(UvilarError, match="is a 'uvilar' run"):
        train(other, dataset(2), tmp_path / "run", collate, quiet=True)


def test_bad_train_options_name_the_choices(run_config: Callable[..., RunConfig]) -> None:
    with pytest.raises(UvilarError, match="choose one of adamw, adam, sgd"):
        run_config(optimizer="lion")
    with pytest.raises(UvilarError, match=r"unknown train key.*valid keys"):
        run_config(learning_rate=1.0)


def test_ddp_under_torchrun_shards_the_data(tmp_path: Path, tiny_yaml: Path) -> None:
    """Two CPU ranks (gloo) via torchrun: each trains on half of the samples; rank 0 writes."""
    import os
    import subprocess
    import sys

    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [
            str(torchrun),
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "uvilar.cli.main",
            "train",
            "--data",
            "synthetic:4",
            "--config",
            str(tiny_yaml),
            "--out",
            str(tmp_path / "run"),
            "--epochs",
            "1",
            "--batch-size",
            "1",
            "--no-val",
            "-q",
        ],
        cwd=Path(__file__).resolve().parents[2],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    log = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    log = [r for r in log if r["kind"] == "epoch"]
    assert len(log) == 1 and log[0]["step"] == 2  # 4 samples / 2 ranks / batch 1
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["step"] == 2
