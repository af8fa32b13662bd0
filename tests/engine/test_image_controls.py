"""Image-blind evaluation controls: `--images zero | shuffle` (and the unchanged default)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch
from uvilar.cli.main import main

from uvilar.batch import IMAGENET_MEAN, IMAGENET_STD
from uvilar.datasets.loader import collate
from uvilar.engine.data import ImageControlDataset, derangement, image_control
from uvilar.engine.infer import predict_dataset
from uvilar.errors import UsageError
from uvilar.model.contract import Prediction
from uvilar.sim.synthetic import SyntheticLocalizationDataset


def dataset(n: int = 5) -> SyntheticLocalizationDataset:
    return SyntheticLocalizationDataset(num_samples=n, image_hw=(16, 32), crop_size_m=32.0, seed=3)


class SpyModel(torch.nn.Module):
    """Records the images of every batch it is given; predicts the prior (zero correction)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[torch.Tensor] = []

    def forward(self, batch: dict[str, Any]) -> dict[str, Any]:
        self.seen.append(batch["images"].clone())
        return {"b": batch["images"].shape[0]}

    def predict(self, output: dict[str, Any]) -> Prediction:
        b = output["b"]
        return Prediction(torch.zeros(b, 3), torch.ones(b, 3), torch.zeros(b, 3), {})


def test_zero_mode_feeds_the_model_one_constant_grey_image() -> None:
    base = dataset(4)
    ds, coll = image_control(base, collate, "zero")
    spy = SpyModel()
    rows = predict_dataset(spy, ds, coll, batch_size=2, quiet=True)  # type: ignore[arg-type]
    assert len(rows) == 4 and all("image_source" not in r for r in rows)
    images = torch.cat(spy.seen)
    assert images.shape[0] == 4 and torch.count_nonzero(images) == 0  # 0 after normalization …
    assert not torch.equal(base[0]["images"], base[1]["images"])  # … where the real images differ
    # 0 in the normalized input is the ImageNet mean colour, a uniform grey
    grey = images[0, 0] * torch.tensor(IMAGENET_STD).view(3, 1, 1) + torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    torch.testing.assert_close(grey[:, 0, 0], torch.tensor(IMAGENET_MEAN))
    # everything but the images is the sample's own
    for key in ("intrinsics", "cam_to_vehicle", "map", "prior_pose", "gt_pose"):
        torch.testing.assert_close(ds[2][key], base[2][key], rtol=0, atol=0)


def test_shuffle_is_a_seeded_derangement_over_the_whole_split() -> None:
    for n in (2, 3, 7, 50):
        p = derangement(n, seed=1)
        assert sorted(p) == list(range(n)) and all(p[i] != i for i in range(n))
    assert derangement(50, seed=1) == derangement(50, seed=1)
    assert derangement(50, seed=1) != derangement(50, seed=2)
    with pytest.raises(UsageError, match="at least 2 frames"):
        derangement(1, seed=0)

    base = dataset(5)
    ds = ImageControlDataset(base, "shuffle", seed=4)
    assert ds.source == derangement(5, seed=4)
    for i in range(5):
        item, j = ds[i], ds.source[i]
        assert j != i
        torch.testing.assert_close(item["images"], base[j]["images"], rtol=0, atol=0)
        for key in ("intrinsics", "cam_to_vehicle", "map", "gt_pose"):  # its own geometry
            torch.testing.assert_close(item[key], base[i][key], rtol=0, atol=0)
        assert item["frame_id"] == base[i]["frame_id"] and item["image_source_id"] == base[j]["frame_id"]
    # batch size 1 works: the permutation is over the dataset, not within a batch
    wrapped, coll = image_control(base, collate, "shuffle", seed=4)
    spy = SpyModel()
    rows = predict_dataset(spy, wrapped, coll, batch_size=1, quiet=True)  # type: ignore[arg-type]
    assert [r["image_source"] for r in rows] == [base[j]["frame_id"] for j in ds.source]
    assert all(r["image_source"] != r["frame_id"] for r in rows)
    for i, seen in enumerate(spy.seen):
        torch.testing.assert_close(seen[0], base[ds.source[i]]["images"], rtol=0, atol=0)


def test_real_is_the_default_and_unchanged(tiny_yaml: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = dataset(2)
    assert image_control(base, collate, "real") == (base, collate)
    with pytest.raises(UsageError, match="choose one of real, zero, shuffle"):
        ImageControlDataset(base, "black")

    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--data",
                "synthetic:2",
                "--config",
                str(tiny_yaml),
                "--out",
                str(run),
                "--max-steps",
                "1",
                "--no-val",
                "-q",
            ]
        )
        == 0
    )
    ckpt = str(run / "checkpoints" / "last.pt")

    def evaluate(name: str, *extra: str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
        pred = tmp_path / name
        assert (
            main(
                [
                    "evaluate",
                    "--checkpoint",
                    ckpt,
                    "--data",
                    "synthetic:3",
                    "--split",
                    "val",
                    "--out",
                    str(pred),
                    "-q",
                    *extra,
                ]
            )
            == 0
        )
        rows = [json.loads(x) for x in (pred / "predictions.jsonl").read_text().splitlines()]
        return json.loads((pred / "evaluation.json").read_text()), rows

    default, rows_default = evaluate("default")
    real, rows_real = evaluate("real", "--images", "real")
    assert default["images"] == real["images"] == default["meta"]["images"] == "real"
    assert [r["pose_world"] for r in rows_default] == [r["pose_world"] for r in rows_real]
    assert all("image_source" not in r for r in rows_default)

    zero, rows_zero = evaluate("zero", "--images", "zero")
    assert zero["images"] == "zero" and zero["images_seed"] is None
    assert "images: zero" in capsys.readouterr().out
    assert (tmp_path / "zero" / "evaluation.md").read_text().startswith("_Image-blind control: `--images zero`")
    assert [r["pose_world"] for r in rows_zero] != [r["pose_world"] for r in rows_default]

    shuffled, rows_shuffled = evaluate("shuffle", "--images", "shuffle", "--images-seed", "7")
    assert shuffled["images"] == "shuffle" and shuffled["images_seed"] == 7
    assert [r["image_source"] for r in rows_shuffled] == [rows_default[j]["frame_id"] for j in derangement(3, 7)]

    # a PRED directory records its own mode; --images on it would be a contradiction
    assert main(["evaluate", str(tmp_path / "zero"), "--images", "shuffle"]) == 2
    assert "--images applies when predicting" in capsys.readouterr().err
