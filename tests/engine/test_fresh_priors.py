"""Fresh GNSS priors every training epoch (data.fresh_priors): drawn from the set's noise model,
seeded by (run seed, epoch, item index), the same in loader workers and after a resume; validation,
test and sets without a noise model keep the stored priors."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml
from numpy.typing import NDArray
from torch.utils.data import DataLoader

from uvilar.batch import Batch
from uvilar.datasets.loader import LocalizationDataset, collate
from uvilar.datasets.noise import FreshPriors, get_noise_model, recorded_noise_model
from uvilar.datasets.samples import read_sample_set, write_sample_set
from uvilar.engine.checkpoint import load_checkpoint
from uvilar.engine.config import RunConfig, apply_overrides
from uvilar.engine.train import (
    EpochItems,
    EpochKeys,
    EpochSampler,
    fresh_priors_on,
    resume_changes,
    train,
)
from uvilar.errors import UsageError, UvilarError
from uvilar.geometry import relative
from uvilar.sim.synthetic import SyntheticLocalizationDataset, export_sample_set

from .test_train import assert_same_state

BOUND_M, BOUND_DEG = 3.0, 3.0  # the sets' noise bounds (and search region)
TRAIN = [f"synthetic/{i:06d}" for i in range(6)]


def _rewrite(exported: Path, out: Path, noise: dict[str, Any], priors: NDArray[np.float64] | None = None) -> Path:
    """``exported`` written again with another noise record (and priors drawn by it)."""
    s = read_sample_set(exported)
    samples = (
        s.samples
        if priors is None
        else [type(x)(x.frame, priors[i], x.split, x.store) for i, x in enumerate(s.samples)]
    )
    return write_sample_set(
        out,
        samples,
        stores={k: str(v) for k, v in s.stores.items()},
        noise=noise,
        crop_size_m=s.crop_size_m,
        search_radius_m=BOUND_M,
        search_yaw_deg=BOUND_DEG,
        data_root=s.data_root,
    )


@pytest.fixture(scope="module")
def sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Sets over one synthetic world (6 train, 2 val frames of one drive): noise ``fine`` (±3 m / ±3°),
    ``drift`` (bounded by 3 m / 3°) and ``recorded`` (a GNSS log's fixes), their priors drawn by it."""
    root = tmp_path_factory.mktemp("fresh")
    world = SyntheticLocalizationDataset(num_samples=8, image_hw=(32, 64), crop_size_m=32.0, seed=3)
    exported = export_sample_set(world, root / "exported", {"train": range(6), "val": range(6, 8)})
    frames = [x.frame for x in read_sample_set(exported).samples]
    out = {}
    for name, params in (
        ("fine", {"max_translation_m": BOUND_M, "max_yaw_deg": BOUND_DEG}),
        ("drift", {"max_translation_m": BOUND_M, "max_yaw_deg": BOUND_DEG, "bias_sigma_m": 2.0}),
    ):
        model = get_noise_model(name, params)
        out[name] = _rewrite(
            exported, root / name, {"name": name, "seed": 0, "params": model.params()}, model.draw(frames, 0)
        )
    out["recorded"] = _rewrite(
        exported, root / "recorded", {"name": "recorded", "seed": None, "params": {"table": "frames.csv"}}
    )
    return out


def open_set(path: Path, split: str = "train") -> LocalizationDataset:
    return LocalizationDataset(path, split, image_size=(32, 64), map_resolution_m=0.5)


def stored(ds: LocalizationDataset) -> NDArray[np.float64]:
    return np.stack([s.prior_pose for s in ds.samples])


def offsets(ds: LocalizationDataset, priors: NDArray[np.float64]) -> NDArray[np.float64]:
    """The priors' errors in each ground-truth vehicle frame (longitudinal m, lateral m, yaw rad)."""
    return np.stack([relative(s.frame.pose, p) for s, p in zip(ds.samples, priors, strict=True)])


# --- (a) a fresh prior per epoch, reproducible, inside the noise bounds -------------------------


def test_epochs_draw_different_priors_reproducibly_inside_the_bounds(sets: dict[str, Path]) -> None:
    ds = open_set(sets["fine"])
    note = ds.set_fresh_priors(True, seed=7)
    assert ds.fresh_priors and "fresh priors" in note and "'fine'" in note
    by_epoch = []
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        items = [ds[i] for i in range(len(ds))]
        priors = np.stack([it["prior_pose"].numpy() for it in items])
        for i, it in enumerate(items):  # the crop and the ground truth in it are the fresh prior's
            again = ds.item(i, prior_pose=priors[i])
            assert torch.equal(it["map"], again["map"]) and torch.equal(it["gt_pose_in_crop"], again["gt_pose_in_crop"])
            np.testing.assert_allclose(
                it["gt_pose_in_crop"].numpy(), relative(priors[i], ds.samples[i].frame.pose), atol=1e-5
            )
        by_epoch.append(priors)
    assert np.all(np.any(by_epoch[0] != by_epoch[1], axis=1))  # every item moves between epochs
    assert np.all(np.any(by_epoch[0] != stored(ds), axis=1))  # and is not the stored prior
    # the same (seed, epoch, index) → the same prior: another dataset, items asked in another order
    other = open_set(sets["fine"])
    other.set_fresh_priors(True, seed=7)
    other.set_epoch(1)
    for i in reversed(range(len(other))):
        np.testing.assert_array_equal(other[i]["prior_pose"].numpy(), by_epoch[1][i])
    other.set_fresh_priors(True, seed=8)  # another run seed, other priors
    assert not np.array_equal(np.stack([other.prior_at(i) for i in range(len(other))]), by_epoch[1])
    # many epochs: the set's uniform model, its bounds
    err = np.concatenate([offsets(ds, np.stack([ds.prior_at(i, e) for i in range(len(ds))])) for e in range(200)])
    assert np.all(np.abs(err[:, :2]) <= BOUND_M) and np.all(np.abs(err[:, 2]) <= np.deg2rad(BOUND_DEG))
    assert np.abs(err[:, :2]).max() > 0.9 * BOUND_M and np.abs(err[:, 2]).max() > 0.9 * np.deg2rad(BOUND_DEG)
    assert abs(float(err[:, 0].mean())) < 0.3 and 1.5 < float(err[:, 0].std()) < 1.95  # U(−3, 3): std √3


def test_drift_sets_walk_each_drive_afresh_per_epoch(sets: dict[str, Path]) -> None:
    ds = open_set(sets["drift"])
    ds.set_fresh_priors(True, seed=1)
    walks = [np.stack([ds.prior_at(i, e) for i in range(len(ds))]) for e in range(40)]
    assert not np.array_equal(walks[0], walks[1]) and not np.array_equal(walks[0], stored(ds))
    again = FreshPriors(get_noise_model("drift", ds.sample_set.noise["params"]), [s.frame for s in ds.samples], 1)
    np.testing.assert_array_equal(np.stack([again.prior(3, i) for i in reversed(range(len(ds)))])[::-1], walks[3])
    err = np.concatenate([offsets(ds, w) for w in walks])
    assert np.all(np.hypot(err[:, 0], err[:, 1]) <= BOUND_M + 1e-9)
    assert np.all(np.abs(err[:, 2]) <= np.deg2rad(BOUND_DEG) + 1e-12)


def test_a_noise_model_beyond_the_search_region_or_unknown_is_not_redrawn() -> None:
    fine = {"name": "fine", "seed": 0, "params": {"max_translation_m": 2.0, "max_yaw_deg": 2.0}}
    assert recorded_noise_model(fine, 2.0, 2.0)[0] is not None
    model, why = recorded_noise_model(fine, 1.5, 2.0)
    assert model is None and "beyond the set's search region" in why
    for record, says in (
        ({"name": "uniform", "seed": 0, "params": {}}, "'uniform' is not one of"),
        ({"name": "fixed", "seed": None, "params": {}}, "fixed"),
        (None, "no noise model"),
        ({"name": "fine", "seed": 0, "params": {"sigma_m": 1.0}}, "cannot be read"),
    ):
        model, why = recorded_noise_model(record, 30.0, 30.0)
        assert model is None and says in why, why


# --- (b) validation / test keep the stored priors; recorded sets too ----------------------------


def test_sets_without_a_noise_model_keep_the_stored_priors_saying_so_once(
    sets: dict[str, Path], caplog: pytest.LogCaptureFixture
) -> None:
    ds = open_set(sets["recorded"])
    with caplog.at_level(logging.INFO, logger="uvilar.engine"):
        assert fresh_priors_on(ds, True, seed=0) is False
    notes = [r for r in caplog.records if "keeps the stored priors" in r.getMessage()]
    assert len(notes) == 1 and notes[0].levelno == logging.WARNING and "recorded GNSS fixes" in notes[0].getMessage()
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        np.testing.assert_array_equal(np.stack([ds[i]["prior_pose"].numpy() for i in range(len(ds))]), stored(ds))


def test_a_negative_run_seed_is_refused_naming_the_switch(sets: dict[str, Path]) -> None:
    with pytest.raises(UvilarError, match=r"data\.fresh_priors=false"):
        open_set(sets["fine"]).set_fresh_priors(True, seed=-1)


# --- (c) data.fresh_priors: false ---------------------------------------------------------------


def test_fresh_priors_false_gives_the_stored_items(sets: dict[str, Path]) -> None:
    ds, plain = open_set(sets["fine"]), open_set(sets["fine"])
    ds.set_fresh_priors(True, seed=0)
    assert "data.fresh_priors: false" in ds.set_fresh_priors(False, seed=0) and not ds.fresh_priors
    ds.set_epoch(3)
    for i in range(len(ds)):
        a, b = ds[i], plain[i]
        assert a.keys() == b.keys()
        for k, v in a.items():
            assert torch.equal(v, b[k]) if isinstance(v, torch.Tensor) else v == b[k], k
    np.testing.assert_array_equal(np.stack([ds.prior_at(i) for i in range(len(ds))]), stored(ds))


def test_the_config_key_is_parsed_overridden_recorded_and_listed(tiny_run: dict[str, Any]) -> None:
    run = RunConfig.from_dict(tiny_run)
    assert run.data.fresh_priors is True and run.data.to_dict()["fresh_priors"] is True
    off = apply_overrides(run, ["data.fresh_priors=false"])
    assert off.data.fresh_priors is False and RunConfig.from_dict(off.to_dict()).data.fresh_priors is False
    with pytest.raises(UsageError, match=r"unknown data key 'fresh_prior'; valid: .*fresh_priors"):
        apply_overrides(run, ["data.fresh_prior=false"])
    with pytest.raises(UvilarError, match=r"\['fresh_prior'\]; valid keys: .*fresh_priors"):  # a run file's too
        RunConfig.from_dict({**tiny_run, "data": {**tiny_run["data"], "fresh_prior": False}})
    # a run from before the key trained on the stored priors: resuming it with them on is a change
    state = {
        "model_name": run.model_name,
        "model_config": run.model_config,
        "train_config": run.train.to_dict(),
        "data_config": {k: v for k, v in run.data.to_dict().items() if k != "fresh_priors"},
    }
    assert resume_changes(state, run, run.model_config, None) == ["data.fresh_priors: False → True"]
    assert resume_changes(state, off, off.model_config, None) == []


# --- (3) the epoch reaches loader workers (persistent or not) and DDP ranks ----------------------


@pytest.mark.parametrize("persistent", [True, False])
def test_loader_workers_draw_the_epochs_priors(sets: dict[str, Path], persistent: bool) -> None:
    ds = open_set(sets["fine"])
    ds.set_fresh_priors(True, seed=5)
    sampler = EpochSampler(len(ds), seed=5)
    loader = DataLoader(
        EpochItems(ds),
        batch_size=2,
        sampler=EpochKeys(sampler),
        collate_fn=collate,
        num_workers=1,
        persistent_workers=persistent,
    )
    for epoch in (0, 1, 2):  # the main process's copy is never told the epoch: the keys carry it
        sampler.epoch = epoch
        got = {
            fid: p for batch in loader for fid, p in zip(batch["frame_id"], batch["prior_pose"].numpy(), strict=True)
        }
        expected = {s.frame.frame_id: ds.prior_at(i, epoch) for i, s in enumerate(ds.samples)}
        assert got.keys() == expected.keys()
        for fid, p in got.items():
            np.testing.assert_array_equal(p, expected[fid])
    assert ds.epoch == 0


def test_ddp_ranks_draw_the_priors_of_one_process(sets: dict[str, Path]) -> None:
    single = open_set(sets["fine"])
    single.set_fresh_priors(True, seed=2)
    for rank in (0, 1):
        ds = open_set(sets["fine"])
        ds.set_fresh_priors(True, seed=2)
        sampler = EpochSampler(len(ds), seed=2, rank=rank, world=2)
        sampler.epoch = 1
        items = EpochItems(ds)
        for key in EpochKeys(sampler):
            np.testing.assert_array_equal(items[key]["prior_pose"].numpy(), single.prior_at(key[1], 1))


# --- (d) training: fresh priors per epoch, an exact resume across the epoch boundary -------------


class Recording:
    """A collate that records each batch's (frame id → prior) and raises Ctrl-C on call ``stop_at``."""

    def __init__(self, stop_at: int | None = None) -> None:
        self.batches: list[dict[str, NDArray[np.float64]]] = []
        self.stop_at = stop_at

    def __call__(self, items: list[Any]) -> Batch:
        if self.stop_at is not None and len(self.batches) + 1 == self.stop_at:
            raise KeyboardInterrupt
        batch = collate(items)
        self.batches.append(dict(zip(batch["frame_id"], batch["prior_pose"].numpy(), strict=True)))
        return batch


def test_training_draws_fresh_priors_and_resumes_bit_exactly_across_an_epoch(
    sets: dict[str, Path], tmp_path: Path, run_config: Callable[..., RunConfig]
) -> None:
    cfg = run_config(epochs=2, seed=4)  # 6 frames, batch 2 → 3 steps per epoch
    val = open_set(sets["fine"], "val")
    straight = Recording()
    last_a = train(cfg, open_set(sets["fine"]), tmp_path / "a", straight, val_set=val, quiet=True)
    assert not val.fresh_priors  # validation keeps the stored priors
    train_batches = [b for b in straight.batches if set(b) <= set(TRAIN)]
    val_batches = [b for b in straight.batches if not set(b) <= set(TRAIN)]
    assert len(train_batches) == 6 and val_batches  # validated after each epoch
    for b in val_batches:
        for fid, p in b.items():
            np.testing.assert_array_equal(p, next(s.prior_pose for s in val.samples if s.frame.frame_id == fid))
    epoch1 = {k: v for b in train_batches[:3] for k, v in b.items()}
    epoch2 = {k: v for b in train_batches[3:] for k, v in b.items()}
    ds = open_set(sets["fine"])
    assert epoch1.keys() == epoch2.keys() == set(TRAIN)
    for s in ds.samples:  # each epoch its own prior, none the stored one
        fid = s.frame.frame_id
        assert not np.array_equal(epoch1[fid], epoch2[fid]) and not np.array_equal(epoch1[fid], s.prior_pose)
        err = relative(s.frame.pose, epoch2[fid])
        assert np.all(np.abs(err[:2]) <= BOUND_M) and abs(err[2]) <= np.deg2rad(BOUND_DEG)
    assert yaml.safe_load((tmp_path / "a" / "config.yaml").read_text())["data"]["fresh_priors"] is True

    # Ctrl-C while loading the 2nd batch of epoch 1; the resumed run crosses into epoch 2
    with pytest.raises(KeyboardInterrupt):
        train(cfg, open_set(sets["fine"]), tmp_path / "b", Recording(stop_at=2), val_set=val, quiet=True)
    stopped = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")
    assert (stopped["epoch"], stopped["batch_in_epoch"], stopped["step"]) == (0, 1, 1)
    resumed = Recording()
    last_b = train(cfg, open_set(sets["fine"]), tmp_path / "b", resumed, val_set=val, quiet=True)
    resumed_train = [b for b in resumed.batches if set(b) <= set(TRAIN)]
    assert len(resumed_train) == 5
    for got, want in zip(resumed_train, train_batches[1:], strict=True):
        assert got.keys() == want.keys()
        for fid in got:
            np.testing.assert_array_equal(got[fid], want[fid])
    sa, sb = load_checkpoint(last_a), load_checkpoint(last_b)
    assert sa["step"] == sb["step"] == 6 and sa["data_config"]["fresh_priors"] is True
    assert_same_state(sa, sb)

    # data.fresh_priors: false trains on the stored priors (and so learns other weights)
    fixed = Recording()
    off = RunConfig(
        cfg.model_name,
        cfg.model_config,
        cfg.train,
        type(cfg.data).from_dict({**cfg.data.to_dict(), "fresh_priors": False}),
    )
    last_c = train(off, open_set(sets["fine"]), tmp_path / "c", fixed, quiet=True)
    for b in fixed.batches:
        for fid, p in b.items():
            np.testing.assert_array_equal(p, ds.samples[TRAIN.index(fid)].prior_pose)
    sc = load_checkpoint(last_c)
    assert any(not torch.equal(v, sc["state_dict"][k]) for k, v in sa["state_dict"].items())
