"""benchmarks/bench_accuracy.py's statistics over seeds: the paired bootstrap must recover a known
per-frame difference, contain zero for identical models and repeat under its seed, or its intervals
would say nothing about whether U-ViLAR beats the baseline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from .conftest import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("bench_accuracy")


def test_a_known_per_frame_difference_is_recovered_and_excludes_zero(bench) -> None:
    rng = np.random.default_rng(1)
    base = np.abs(rng.normal(0.5, 0.3, size=(3, 200)))  # 3 seeds × 200 frames of |error|
    better = base - 0.1 + rng.normal(0.0, 0.02, size=base.shape)  # 0.1 lower on every frame, a little noise
    out = bench.paired_bootstrap(better, base, resamples=2000, seed=0)
    assert out["diff"] == pytest.approx(-0.1, abs=0.01)
    assert out["lo"] < out["diff"] < out["hi"] < 0.0
    assert out["lo"] <= -0.1 <= out["hi"] + 0.01
    assert out["excludes_zero"] and out["n_frames"] == 200 and out["resamples"] == 2000


def test_identical_inputs_give_an_interval_that_contains_zero(bench) -> None:
    a = np.abs(np.random.default_rng(2).normal(size=(2, 50)))
    out = bench.paired_bootstrap(a, a.copy(), resamples=500, seed=3)
    assert out["diff"] == 0.0 and out["lo"] <= 0.0 <= out["hi"] and not out["excludes_zero"]
    # noise without a difference: the interval straddles zero
    rng = np.random.default_rng(4)
    x, y = rng.normal(size=400), rng.normal(size=400)
    out = bench.paired_bootstrap(x, y, resamples=2000, seed=0)
    assert out["lo"] < 0.0 < out["hi"] and not out["excludes_zero"]


def test_the_bootstrap_repeats_under_its_seed_and_averages_seeds_first(bench) -> None:
    rng = np.random.default_rng(5)
    a, b = rng.random((3, 80)), rng.random((2, 80))
    one, two = bench.paired_bootstrap(a, b, 1000, seed=7), bench.paired_bootstrap(a, b, 1000, seed=7)
    assert one == two
    assert bench.paired_bootstrap(a, b, 1000, seed=8)["lo"] != one["lo"]
    # the seeds are averaged frame by frame before the difference: a 1-D call on the means is the same
    assert bench.paired_bootstrap(a.mean(0), b.mean(0), 1000, seed=7) == pytest.approx(one)
    assert one["diff"] == pytest.approx(float(a.mean() - b.mean()))
    with pytest.raises(ValueError):
        bench.paired_bootstrap(a, b[:, :10])


def test_no_frames_give_nan_not_an_error(bench) -> None:
    out = bench.paired_bootstrap(np.zeros((1, 0)), np.zeros((1, 0)))
    assert out["n_frames"] == 0 and math.isnan(out["diff"]) and not out["excludes_zero"]


def test_frames_are_paired_by_id_not_by_order(bench) -> None:
    ids, x = bench.align_frames(
        [{"a": 1.0, "b": 2.0, "c": 3.0}, {"c": 30.0, "a": 10.0}, {"b": 0.0, "a": 5.0, "c": 6.0}]
    )
    assert ids == ["a", "c"]
    assert x.tolist() == [[1.0, 3.0], [10.0, 30.0], [5.0, 6.0]]
    assert bench.align_frames([])[0] == []


def test_spread_over_seeds(bench) -> None:
    s = bench.spread([1.0, 2.0, 3.0])
    assert s == {"n": 3, "mean": 2.0, "std": 1.0, "min": 1.0, "max": 3.0}
    one = bench.spread([0.4, float("nan")])  # non-finite values are left out; one seed has no spread
    assert one["n"] == 1 and one["mean"] == 0.4 and one["std"] == 0.0
    assert bench.spread([])["n"] == 0 and math.isnan(bench.spread([])["mean"])


def test_per_frame_absolute_errors_are_keyed_by_frame(bench) -> None:
    rows = [
        {"frame_id": "f1", "pose_world": [1.0, 0.5, 0.0], "gt_pose_world": [0.0, 0.0, 0.0]},
        {"frame_id": "f2", "pose_world": [0.0, -2.0, math.radians(-3.0)], "gt_pose_world": [0.0, 0.0, 0.0]},
        {"frame_id": "f3", "pose_world": [0.0, 0.0, 0.0], "gt_pose_world": None, "has_gt": False},
    ]
    e = bench.frame_abs_errors(rows)
    assert set(e["lateral_m"]) == {"f1", "f2"}  # the frame without ground truth is not scored
    assert e["longitudinal_m"]["f1"] == pytest.approx(1.0) and e["lateral_m"]["f1"] == pytest.approx(0.5)
    assert e["lateral_m"]["f2"] == pytest.approx(2.0) and e["orientation_deg"]["f2"] == pytest.approx(3.0)


def test_the_variants_are_the_demo_model_with_their_overlays(bench, tmp_path) -> None:
    import yaml

    assert bench.VARIANTS["uvilar-paper"] == ("uvilar", bench.PAPER_SWITCHES)
    assert bench.tag("uvilar", "fine") == "uvilar-fine" and bench.tag("uvilar", "fine", 2) == "uvilar-fine-s2"
    assert bench.row_key("baseline", 0) == "baseline" and bench.row_key("baseline", 1) == "baseline-s1"
    assert bench.chunk_stops(400, 100) == [100, 200, 300, 400] and bench.chunk_stops(250, 100) == [100, 200, 250]
    assert bench.chunk_stops(4, 0) == [4]
    seed0 = yaml.safe_load(bench.config_for("uvilar-paper", "fine", tmp_path).read_text())
    assert "train" not in seed0 and seed0["base"].endswith("configs/demo/uvilar.yaml")
    assert seed0["model"]["config"]["pose_range_m"] == 4.0 and seed0["model"]["config"]["w_joint"] == 0.0
    s1 = bench.config_for("baseline", "fine", tmp_path, seed=1)
    assert s1.name == "baseline-fine-s1.yaml" and yaml.safe_load(s1.read_text())["train"] == {"seed": 1}


def test_a_variant_switch_missing_from_the_model_config_is_named(bench, monkeypatch) -> None:
    monkeypatch.setitem(bench.VARIANTS, "uvilar-next", ("uvilar", {"no_such_switch": True, "w_ga": 1.0}))
    monkeypatch.setitem(bench.VARIANTS, "uvilar-bad", ("uvilar", {"w_ga": -1.0}))
    problems = bench.check_variants(["uvilar", "baseline", "uvilar-next", "uvilar-bad"])
    assert len(problems) == 2
    assert problems[0].startswith("uvilar-next: no_such_switch not (yet) a field of UViLARConfig")
    assert problems[1].startswith("uvilar-bad: UViLARConfig refuses")
