"""Noise models: bounds, statistics, determinism and independence."""

from __future__ import annotations

import numpy as np
import pytest

from uvilar.datasets.frames import Frame, rotation_rpy
from uvilar.datasets.noise import NOISE_MODELS, get_noise_model, parse_params
from uvilar.errors import UvilarError
from uvilar.geometry import relative, wrap_angle


def frames(n: int, sequences: int = 1, dt_s: float = 0.5) -> list[Frame]:
    out = []
    for i in range(n):
        yaw = 0.3 * i
        pose = np.eye(4)
        pose[:3, :3] = rotation_rpy(0, 0, yaw)
        pose[:3, 3] = (10.0 * i, -3.0 * i, 0.0)
        seq = f"drive{i % sequences}"
        out.append(Frame(f"f{i:05d}", "test", (), pose, 100.0 + dt_s * (i // sequences), seq, "here"))
    return out


@pytest.fixture(scope="module")
def many() -> list[Frame]:
    return frames(4000)


@pytest.mark.parametrize(("name", "t_m", "yaw_deg"), [("fine", 2.0, 2.0), ("reloc", 30.0, 30.0)])
def test_uniform_presets_bounds_and_statistics(many: list[Frame], name: str, t_m: float, yaw_deg: float) -> None:
    model = get_noise_model(name)
    priors = model.draw(many, seed=1)
    gt = np.array([f.pose for f in many])
    # offsets in the ground-truth vehicle frame (longitudinal, lateral) are U(−t, t)
    off = relative(gt, priors)
    err = np.stack([off[:, 0], off[:, 1], wrap_angle(priors[:, 2] - gt[:, 2])], 1)
    bounds = np.array([t_m, t_m, np.deg2rad(yaw_deg)])
    assert np.all(np.abs(err) <= bounds + 1e-9)
    np.testing.assert_allclose(err.mean(0) / bounds, 0.0, atol=0.05)
    np.testing.assert_allclose(err.std(0) / bounds, 1 / np.sqrt(3), atol=0.02)  # uniform std
    assert np.all(np.abs(err).max(0) > 0.98 * bounds)  # the whole range is used
    assert (model.search_radius_m, model.search_yaw_deg) == (t_m, yaw_deg)


def test_independent_models_are_deterministic_and_order_free(many: list[Frame]) -> None:
    for name in ("fine", "reloc", "gaussian"):
        model = get_noise_model(name)
        a = model.draw(many[:200], seed=7)
        np.testing.assert_array_equal(a, model.draw(many[:200], seed=7))
        # a frame's draw does not depend on the other frames or their order
        rev = model.draw(many[:200][::-1], seed=7)[::-1]
        np.testing.assert_array_equal(a, rev)
        np.testing.assert_array_equal(a[50:60], model.draw(many[50:60], seed=7))
        assert not np.allclose(a, model.draw(many[:200], seed=8))


def test_independent_draws_are_uncorrelated_across_frames(many: list[Frame]) -> None:
    gt = np.array([f.pose for f in many])
    off = relative(gt, get_noise_model("reloc").draw(many, seed=3))
    lag1 = np.corrcoef(off[:-1, 0], off[1:, 0])[0, 1]
    assert abs(lag1) < 0.06


def test_gaussian_statistics_and_truncation(many: list[Frame]) -> None:
    model = get_noise_model("gaussian", {"sigma_m": 1.5, "sigma_yaw_deg": 2.0, "truncate_sigma": 2.0})
    gt = np.array([f.pose for f in many])
    priors = model.draw(many, seed=2)
    off = relative(gt, priors)
    dyaw = np.rad2deg(wrap_angle(priors[:, 2] - gt[:, 2]))
    assert np.abs(off[:, :2]).max() <= 3.0 + 1e-9 and np.abs(dyaw).max() <= 4.0 + 1e-9
    # std of a normal truncated at ±2σ is 0.880σ
    np.testing.assert_allclose(off[:, :2].std(0), 0.880 * 1.5, rtol=0.05)
    assert dyaw.std() == pytest.approx(0.880 * 2.0, rel=0.05)
    assert model.search_radius_m == 3.0


def test_drift_is_correlated_bounded_jumpy_and_reproducible() -> None:
    fs = frames(3000, sequences=2, dt_s=0.5)  # two interleaved drives of 1500 fixes over 750 s
    model = get_noise_model("drift", {"jump_rate_hz": 0.05})
    priors = model.draw(fs, seed=11)
    gt = np.array([f.pose for f in fs])
    err = priors[:, :2] - gt[:, :2]  # world-frame error
    d0 = err[0::2]  # drive0, in time order
    assert np.hypot(*err.T).max() <= 30.0 + 1e-9
    assert np.corrcoef(d0[:-1, 0], d0[1:, 0])[0, 1] > 0.8  # slowly varying, unlike independent draws
    steps = np.hypot(*np.diff(d0, axis=0).T)
    assert np.sum(steps > 4.0) >= 5  # multipath jumps (≥ 5 m) occur, white noise alone never does this
    assert np.median(steps) < 1.0
    np.testing.assert_array_equal(priors, model.draw(fs, seed=11))
    # drive-level seeding: the walk does not depend on the order the frames come in
    perm = np.random.default_rng(0).permutation(len(fs))
    np.testing.assert_array_equal(priors[perm], model.draw([fs[i] for i in perm], seed=11))
    # and different drives get different walks
    assert not np.allclose(err[0::2][:100], err[1::2][:100])


def test_bad_names_and_parameters_list_the_valid_ones() -> None:
    with pytest.raises(UvilarError, match="unknown noise model 'uniform'; choose one of"):
        get_noise_model("uniform")
    with pytest.raises(UvilarError, match=r"unknown gaussian parameter\(s\) \['sigma'\]; valid parameters: sigma_m, "):
        get_noise_model("gaussian", {"sigma": 1.0})
    with pytest.raises(UvilarError, match="must be a finite number ≥ 0"):
        get_noise_model("fine", {"max_translation_m": -1})
    with pytest.raises(UvilarError, match="KEY=VALUE"):
        parse_params(["sigma_m"])
    assert parse_params(["sigma_m=2.5"]) == {"sigma_m": 2.5}
    assert set(NOISE_MODELS) == {"fine", "reloc", "gaussian", "drift"}
