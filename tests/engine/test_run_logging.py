"""Training runs: per-step log rows across resumes, step validation, kept step checkpoints,
TensorBoard, sharded (distributed) validation, and the CUDA random state of an exact resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from uvilar.cli.main import main

from uvilar.datasets.loader import collate
from uvilar.engine.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from uvilar.engine.config import DataConfig, RunConfig, TrainConfig
from uvilar.engine.data import open_dataset
from uvilar.engine.distributed import DistInfo, merge_errors, restore_rng, rng_state, val_shard
from uvilar.engine.train import fill_from_data, shard_errors, train, validate
from uvilar.metrics import summarize
from uvilar.model.registry import build_model
from uvilar.sim.synthetic import SyntheticLocalizationDataset

LOSS_TERMS = {"total", "pu", "ga", "la", "hist", "coarse", "fine"}


def dataset(n: int = 6, seed: int = 0) -> SyntheticLocalizationDataset:
    return SyntheticLocalizationDataset(num_samples=n, image_hw=(32, 64), crop_size_m=32.0, seed=seed)


def rows(run: Path, kind: str) -> list[dict[str, Any]]:
    lines = (run / "log.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


def test_every_step_is_logged_once_across_a_resume(tmp_path: Path, run_config: Callable[..., RunConfig]) -> None:
    cfg = run_config(max_steps=5)  # 6 samples, batch 2: 3 steps per epoch
    run = tmp_path / "run"
    train(cfg, dataset(), run, collate, quiet=True, stop_at_step=2)
    with (run / "log.jsonl").open("a") as f:  # a row of a process killed before its next checkpoint
        f.write(json.dumps({"kind": "step", "step": 3, "epoch": 1, "train": {"total": -1.0}}) + "\n")
    train(cfg, dataset(), run, collate, quiet=True)
    steps = rows(run, "step")
    assert [r["step"] for r in steps] == [1, 2, 3, 4, 5] and [r["epoch"] for r in steps] == [1, 1, 1, 2, 2]
    assert steps[2]["train"]["total"] != -1.0
    for r in steps:
        assert LOSS_TERMS <= set(r["train"]) and r["lr"] > 0 and r["samples_per_s"] > 0 and r["time_s"] > 0
    assert steps[0]["lr"] == pytest.approx(1e-3)  # warmup of 1 step: the first step runs at the full rate
    assert [r["epoch"] for r in rows(run, "epoch")] == [1]
    train(cfg, dataset(), run, collate, quiet=True, resume=False)  # --restart: a new log
    assert [r["step"] for r in rows(run, "step")] == [1, 2, 3, 4, 5]


def test_validation_every_n_steps_and_the_last_k_step_checkpoints(
    tmp_path: Path, run_config: Callable[..., RunConfig]
) -> None:
    cfg = run_config(epochs=1, val_every_steps=2, val_per_epoch=False, keep_last_k=2, checkpoint_every_steps=1)
    run = tmp_path / "run"
    train(cfg, dataset(), run, collate, val_set=dataset(2, seed=1), quiet=True)  # 3 steps
    assert [(r["step"], r["val"]["num_frames"]) for r in rows(run, "val")] == [(2, 2)]
    assert [r["val"] for r in rows(run, "epoch")] == [None]  # val_per_epoch false
    assert {p.name for p in (run / "checkpoints").iterdir()} == {
        "last.pt",
        "best.pt",
        "epoch_001.pt",
        "step_000002.pt",
        "step_000003.pt",
    }
    best = load_checkpoint(run / "checkpoints" / "best.pt")
    assert best["best_source"] == "validation" and best["step"] == 2
    both = run_config(epochs=1, val_every_steps=3)  # the epoch's end and step 3 coincide: one validation
    train(both, dataset(), tmp_path / "both", collate, val_set=dataset(2, seed=1), quiet=True)
    assert len(rows(tmp_path / "both", "val")) == 1 and rows(tmp_path / "both", "epoch")[0]["val"]["num_frames"] == 2


def test_tensorboard_without_the_package_is_one_line_naming_the_extra(
    monkeypatch: pytest.MonkeyPatch, tiny_yaml: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # as if not installed
    assert (
        main(
            [
                "train",
                "--data",
                "synthetic:2",
                "--config",
                str(tiny_yaml),
                "--out",
                str(tmp_path / "run"),
                "--max-steps",
                "1",
                "--no-val",
                "--logger",
                "tensorboard",
                "-q",
            ]
        )
        == 1
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'uvilar[tensorboard]'" in err[0]
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_tensorboard_logger_writes_events(tmp_path: Path, run_config: Callable[..., RunConfig]) -> None:
    pytest.importorskip("tensorboard")
    train(run_config(max_steps=2, logger="tensorboard"), dataset(4), tmp_path / "run", collate, quiet=True)
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))
    assert [r["step"] for r in rows(tmp_path / "run", "step")] == [1, 2]


def test_sharded_validation_equals_one_process(tiny_run: dict[str, Any]) -> None:
    val = dataset(5, seed=1)
    cfg = TrainConfig(batch_size=2, num_workers=0)
    torch.manual_seed(0)
    model = build_model("uvilar", fill_from_data("uvilar", tiny_run["model"]["config"], val[0])).eval()
    one = validate(model, val, collate, cfg, torch.device("cpu"))
    shards = [val_shard(len(val), cfg.batch_size, None, rank, 2) for rank in range(2)]
    assert sorted(shards[0] + shards[1]) == list(range(5)) and not set(shards[0]) & set(shards[1])
    parts = [shard_errors(model, val, collate, s, cfg.batch_size, torch.device("cpu")) for s in shards]
    two = summarize(merge_errors(parts))
    assert two.keys() == one.keys() and two["num_frames"] == 5
    assert two == pytest.approx(one, rel=1e-5, abs=1e-6)
    # val_max_batches caps the frames one process would see, then they are sharded
    capped = [val_shard(5, 2, 2, rank, 2) for rank in range(2)]
    assert sorted(capped[0] + capped[1]) == [0, 1, 2, 3]


def test_ddp_validates_a_shard_per_rank_with_the_metrics_of_one_process(tmp_path: Path, tiny_yaml: Path) -> None:
    """Two CPU ranks (gloo): each validates half of the 4 val frames; the logged metrics are all 4's."""
    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = tmp_path / "run"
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
            str(run),
            "--epochs",
            "1",
            "--batch-size",
            "1",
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
    logged = rows(run, "epoch")[0]["val"]
    model, ckpt = model_from_checkpoint(run / "checkpoints" / "last.pt")  # the weights validated at the epoch's end
    val, val_collate = open_dataset("synthetic:4", "val", DataConfig.from_dict(ckpt["data_config"]))
    single = validate(model, val, val_collate, TrainConfig.from_dict(ckpt["train_config"]), torch.device("cpu"))
    assert logged["num_frames"] == 4 and logged == pytest.approx(single, rel=1e-5, abs=1e-6)


def test_the_cuda_random_state_is_saved_and_restored(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    cpu = rng_state(torch.device("cpu"), DistInfo())
    assert cpu["cuda_rng"] == [] and cpu["cuda_rng_ranks"] == 0
    fake = [torch.arange(8, dtype=torch.uint8), torch.arange(8, 16, dtype=torch.uint8)]
    calls: list[tuple[torch.Tensor, Any]] = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "get_rng_state_all", lambda: fake)
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda state, device: calls.append((state, device)))
    state = rng_state(torch.device("cuda"), DistInfo())
    save_checkpoint(tmp_path / "rng.pt", state)
    loaded = torch.load(tmp_path / "rng.pt", map_location="cpu", weights_only=True)
    restore_rng(loaded, torch.device("cuda"), DistInfo())
    assert [d for _, d in calls] == [0, 1] and all(torch.equal(s, f) for (s, _), f in zip(calls, fake, strict=True))
    calls.clear()
    restore_rng(loaded, torch.device("cpu"), DistInfo())  # a CUDA checkpoint continued on CPU
    assert calls == []
    restore_rng({**loaded, "cuda_rng_ranks": 2}, torch.device("cuda:1"), DistInfo(rank=1, world=2, local_rank=1))
    assert len(calls) == 1 and torch.equal(calls[0][0], fake[1]) and calls[0][1] == torch.device("cuda:1")


def test_a_checkpoint_with_a_cuda_random_state_resumes_on_cpu(
    tmp_path: Path, run_config: Callable[..., RunConfig]
) -> None:
    cfg = run_config(max_steps=2)
    last = train(cfg, dataset(4), tmp_path / "run", collate, quiet=True, stop_at_step=1)
    ckpt = load_checkpoint(last)
    assert ckpt["cuda_rng"] == []  # a CPU run records none
    save_checkpoint(last, {**ckpt, "cuda_rng": [torch.zeros(16, dtype=torch.uint8)], "cuda_rng_ranks": 0})
    assert load_checkpoint(train(cfg, dataset(4), tmp_path / "run", collate, quiet=True))["step"] == 2


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_resume_on_cuda_matches_an_uninterrupted_run(tmp_path: Path, run_config: Callable[..., RunConfig]) -> None:
    cfg = run_config(max_steps=4, amp=False)
    straight = load_checkpoint(train(cfg, dataset(), tmp_path / "a", collate, device="cuda", quiet=True))
    train(cfg, dataset(), tmp_path / "b", collate, device="cuda", quiet=True, stop_at_step=2)
    paused = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")
    assert len(paused["cuda_rng"]) == torch.cuda.device_count()
    torch.cuda.manual_seed_all(12345)  # whatever the CUDA generators hold now, the resume restores them
    resumed = load_checkpoint(train(cfg, dataset(), tmp_path / "b", collate, device="cuda", quiet=True))
    for k, v in straight["state_dict"].items():
        torch.testing.assert_close(resumed["state_dict"][k], v, rtol=1e-5, atol=1e-6, msg=k)
