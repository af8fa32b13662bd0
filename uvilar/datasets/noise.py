"""Named, seeded GNSS noise models: ground-truth poses → prior poses.

Every model is deterministic given its parameters and a global seed:

- independent models (``fine``, ``reloc``, ``gaussian``) draw each frame from a generator
  seeded by ``(seed, hash(frame_id))``, so a frame's prior does not depend on which other
  frames are in the set or on their order;
- the correlated ``drift`` model walks along each drive (frames grouped by
  ``Frame.sequence``, ordered by timestamp) from a generator seeded by
  ``(seed, hash(sequence))``.

Translation offsets of the independent models are drawn in the ground-truth vehicle
frame (longitudinal, lateral), matching how the paper perturbs poses and how lateral /
longitudinal errors are reported; the drift model's bias lives in the world frame
(east, north), as a GNSS receiver's does. ``search_radius_m`` / ``search_yaw_deg`` bound
the prior error and become the model's search region.

Training redraws (:class:`FreshPriors`): a training run draws every item's prior afresh each
epoch from the noise model its set records (:func:`recorded_noise_model`), with the same model,
parameters and bounds as the set's own draws, from a generator seeded by ``(run seed, epoch,
item index)`` (``drift``: ``(run seed, epoch, hash(sequence))``, one walk per drive and epoch), so
that a model cannot memorise one offset per frame and a resumed run draws what an uninterrupted
one would. Sets whose priors were not drawn (``fixed``: a split file's; ``recorded``: a GNSS log's
fixes) have no model to redraw from and keep their stored priors.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from uvilar.config import parse_config
from uvilar.datasets.frames import Frame
from uvilar.errors import UvilarError
from uvilar.geometry import compose, wrap_angle


def stable_hash(text: str) -> int:
    """A 64-bit hash of a string that is the same in every process (unlike ``hash``)."""
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "little")


def frame_rng(seed: int, key: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), stable_hash(key)]))


class NoiseModel(Protocol):
    name: str

    @property
    def search_radius_m(self) -> float: ...

    @property
    def search_yaw_deg(self) -> float: ...

    def params(self) -> dict[str, float]: ...

    def draw(self, frames: Sequence[Frame], seed: int) -> NDArray[np.float64]:
        """Prior poses [N, 3] (x_m, y_m, yaw_rad) in the store CRS, one per frame."""
        ...


def _positive(cfg: Any, what: str) -> None:
    for k, v in asdict(cfg).items():
        if not (np.isfinite(v) and v >= 0):
            raise UvilarError(f"{what} parameter {k} must be a finite number ≥ 0, got {v}")


class _ConfiguredNoise:
    """What the noise models share: their parameters are their config, and by default the search
    region is the config's bound on the error (``max_translation_m``, ``max_yaw_deg``)."""

    config: Any

    @property
    def search_radius_m(self) -> float:
        return float(self.config.max_translation_m)

    @property
    def search_yaw_deg(self) -> float:
        return float(self.config.max_yaw_deg)

    def params(self) -> dict[str, float]:
        return asdict(self.config)


@dataclass(frozen=True)
class UniformConfig:
    max_translation_m: float = 2.0  # offsets ~ U(−max, max) along and across the heading
    max_yaw_deg: float = 2.0  # yaw offset ~ U(−max, max)


class UniformNoise(_ConfiguredNoise):
    """Uniform offsets in the vehicle frame: the paper's ``fine`` and ``reloc`` presets."""

    config: UniformConfig

    def __init__(self, name: str, config: UniformConfig) -> None:
        _positive(config, name)
        self.name, self.config = name, config

    def offset(self, rng: np.random.Generator) -> NDArray[np.float64]:
        t, y = self.config.max_translation_m, np.deg2rad(self.config.max_yaw_deg)
        return np.array([rng.uniform(-t, t), rng.uniform(-t, t), rng.uniform(-y, y)])

    def draw(self, frames: Sequence[Frame], seed: int) -> NDArray[np.float64]:
        return _independent(self, frames, seed)


@dataclass(frozen=True)
class GaussianConfig:
    sigma_m: float = 3.0  # per-axis standard deviation along and across the heading
    sigma_yaw_deg: float = 3.0
    truncate_sigma: float = 3.0  # draws beyond this many sigmas are redrawn (bounded search)


class GaussianNoise(_ConfiguredNoise):
    """Independent, truncated Gaussian offsets in the vehicle frame."""

    name = "gaussian"
    config: GaussianConfig

    def __init__(self, config: GaussianConfig) -> None:
        _positive(config, self.name)
        if config.truncate_sigma <= 0:
            raise UvilarError("gaussian parameter truncate_sigma must be > 0")
        self.config = config

    @property
    def search_radius_m(self) -> float:
        return self.config.sigma_m * self.config.truncate_sigma

    @property
    def search_yaw_deg(self) -> float:
        return self.config.sigma_yaw_deg * self.config.truncate_sigma

    def offset(self, rng: np.random.Generator) -> NDArray[np.float64]:
        sigma = np.array([self.config.sigma_m, self.config.sigma_m, np.deg2rad(self.config.sigma_yaw_deg)])
        k = self.config.truncate_sigma
        out = np.empty(3)
        for i in range(3):
            v = rng.normal()
            while abs(v) > k:  # rejection keeps the truncated normal exact
                v = rng.normal()
            out[i] = v * sigma[i]
        return out

    def draw(self, frames: Sequence[Frame], seed: int) -> NDArray[np.float64]:
        return _independent(self, frames, seed)


def _independent(model: UniformNoise | GaussianNoise, frames: Sequence[Frame], seed: int) -> NDArray[np.float64]:
    priors = np.empty((len(frames), 3))
    for i, f in enumerate(frames):
        priors[i] = compose(f.pose, model.offset(frame_rng(seed, f.frame_id)))
    return priors


def _sequence_key(sequence: str) -> int:
    """The stable hash that seeds a drive's drift walk (with the seed, and a training epoch)."""
    return stable_hash(f"sequence:{sequence}")


@dataclass(frozen=True)
class DriftConfig:
    bias_sigma_m: float = 2.0  # stationary std of the Gauss–Markov position bias (per axis)
    bias_tau_s: float = 60.0  # its correlation time
    white_sigma_m: float = 0.3  # per-fix white noise (per axis)
    yaw_bias_sigma_deg: float = 1.5  # stationary std of the heading bias
    yaw_tau_s: float = 30.0
    yaw_white_sigma_deg: float = 0.3
    jump_rate_hz: float = 0.02  # multipath events per second of driving
    jump_min_m: float = 5.0  # a jump displaces the fix by U(min, max) in a random direction
    jump_max_m: float = 15.0
    jump_duration_s: float = 5.0  # mean (exponential) duration of a jump
    max_translation_m: float = 30.0  # bound on the total error (the search region)
    max_yaw_deg: float = 10.0


class DriftNoise(_ConfiguredNoise):
    """Correlated error along a drive: Gauss–Markov bias + white noise + multipath jumps."""

    name = "drift"
    config: DriftConfig

    def __init__(self, config: DriftConfig) -> None:
        _positive(config, self.name)
        if config.bias_tau_s <= 0 or config.yaw_tau_s <= 0:
            raise UvilarError("drift parameters bias_tau_s and yaw_tau_s must be > 0")
        if config.jump_min_m > config.jump_max_m:
            raise UvilarError("drift parameter jump_min_m must be ≤ jump_max_m")
        self.config = config

    def errors(self, timestamps_s: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.float64]:
        """World-frame errors [T, 3] (east m, north m, yaw rad) at sorted timestamps."""
        c = self.config
        n = len(timestamps_s)
        out = np.zeros((n, 3))
        bias = rng.normal(0.0, c.bias_sigma_m, size=2)
        yaw_sigma, yaw_white = np.deg2rad(c.yaw_bias_sigma_deg), np.deg2rad(c.yaw_white_sigma_deg)
        yaw_bias = rng.normal(0.0, yaw_sigma)
        jump, jump_left_s = np.zeros(2), 0.0
        for k in range(n):
            dt = 0.0 if k == 0 else max(0.0, float(timestamps_s[k] - timestamps_s[k - 1]))
            if k > 0:
                a, b = np.exp(-dt / c.bias_tau_s), np.exp(-dt / c.yaw_tau_s)
                bias = a * bias + np.sqrt(1 - a * a) * rng.normal(0.0, c.bias_sigma_m, size=2)
                yaw_bias = b * yaw_bias + np.sqrt(1 - b * b) * rng.normal(0.0, yaw_sigma)
                jump_left_s -= dt
                if jump_left_s <= 0:
                    jump = np.zeros(2)
            if jump_left_s <= 0 and rng.uniform() < 1.0 - np.exp(-c.jump_rate_hz * max(dt, 1e-3)):
                angle = rng.uniform(-np.pi, np.pi)
                jump = rng.uniform(c.jump_min_m, c.jump_max_m) * np.array([np.cos(angle), np.sin(angle)])
                jump_left_s = rng.exponential(c.jump_duration_s)
            xy = bias + jump + rng.normal(0.0, c.white_sigma_m, size=2)
            norm = float(np.hypot(*xy))
            if norm > c.max_translation_m:
                xy *= c.max_translation_m / norm
            yaw = np.clip(yaw_bias + rng.normal(0.0, yaw_white), -np.deg2rad(c.max_yaw_deg), np.deg2rad(c.max_yaw_deg))
            out[k] = (xy[0], xy[1], yaw)
        return out

    def sequence_priors(
        self, frames: Sequence[Frame], idx: Sequence[int], rng: np.random.Generator
    ) -> dict[int, NDArray[np.float64]]:
        """Priors of one drive's frames ``frames[i]`` (``i`` in ``idx``): one walk from ``rng``."""
        # order by time (ties by id) so the walk is the same whatever order frames come in
        order = sorted(idx, key=lambda i: (frames[i].timestamp_s, frames[i].frame_id))
        times = np.array([frames[i].timestamp_s for i in order], dtype=np.float64)
        err = self.errors(times, rng)
        out: dict[int, NDArray[np.float64]] = {}
        for k, i in enumerate(order):
            gt = frames[i].pose
            out[i] = np.array([gt[0] + err[k, 0], gt[1] + err[k, 1], float(wrap_angle(gt[2] + err[k, 2]))])
        return out

    def draw(self, frames: Sequence[Frame], seed: int) -> NDArray[np.float64]:
        priors = np.empty((len(frames), 3))
        for seq, idx in _by_sequence(frames).items():
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), _sequence_key(seq)]))
            for i, prior in self.sequence_priors(frames, idx, rng).items():
                priors[i] = prior
        return priors


def _by_sequence(frames: Sequence[Frame]) -> dict[str, list[int]]:
    by_sequence: dict[str, list[int]] = defaultdict(list)
    for i, f in enumerate(frames):
        by_sequence[f.sequence].append(i)
    return by_sequence


NOISE_MODELS: dict[str, Callable[[dict[str, Any]], NoiseModel]] = {
    "fine": lambda p: UniformNoise(
        "fine", parse_config(UniformConfig, {"max_translation_m": 2.0, "max_yaw_deg": 2.0, **p}, "fine", "parameter")
    ),
    "reloc": lambda p: UniformNoise(
        "reloc",
        parse_config(UniformConfig, {"max_translation_m": 30.0, "max_yaw_deg": 30.0, **p}, "reloc", "parameter"),
    ),
    "gaussian": lambda p: GaussianNoise(parse_config(GaussianConfig, p, "gaussian", "parameter")),
    "drift": lambda p: DriftNoise(parse_config(DriftConfig, p, "drift", "parameter")),
}

# the paper's crop (search region) side per preset; other models default to the larger one
CROP_SIZE_M = {"fine": 120.0, "reloc": 128.0}
DEFAULT_CROP_SIZE_M = 128.0


def crop_size_for(noise: str, crop_size_m: float | None, search_radius_m: float) -> float:
    """The map crop side (m) of a set: ``crop_size_m``, or the preset's (:data:`CROP_SIZE_M`) when
    None; a UvilarError unless it is finite and holds the search region (side ≥ 2 × radius)."""
    crop = CROP_SIZE_M.get(noise, DEFAULT_CROP_SIZE_M) if crop_size_m is None else float(crop_size_m)
    if not np.isfinite(crop) or crop <= 0:
        raise UvilarError(
            f"--crop-size-m must be a finite number > 0, got {crop_size_m}; pass a side in metres "
            f"≥ {2 * search_radius_m:g} (the search region)"
        )
    if crop / 2.0 < search_radius_m:
        raise UvilarError(
            f"crop size {crop:g} m is smaller than the search region (±{search_radius_m:g} m): the "
            f"ground truth could fall outside the crop; pass --crop-size-m ≥ {2 * search_radius_m:g}"
        )
    return crop


def get_noise_model(name: str, params: dict[str, Any] | None = None) -> NoiseModel:
    """The registered noise model ``name`` with ``params`` overriding its defaults."""
    try:
        factory = NOISE_MODELS[name]
    except KeyError:
        raise UvilarError(f"unknown noise model {name!r}; choose one of {sorted(NOISE_MODELS)}") from None
    return factory(dict(params or {}))


def recorded_noise_model(
    record: Mapping[str, Any] | None, search_radius_m: float, search_yaw_deg: float
) -> tuple[NoiseModel | None, str]:
    """The noise model a sample set's manifest records (``noise {name, seed, params}``), to redraw its
    priors from, and a line saying what training does with it: (model, why) or (None, why not).

    None, keeping the stored priors, for priors that were not drawn (``recorded``: a GNSS log's
    fixes; ``fixed``: a split file's), a model this uvilar does not have (``uniform`` of an exported
    synthetic set) or parameters it cannot read, and a model whose bounds exceed the set's search
    region (``search_radius_m`` / ``search_yaw_deg``; a drawn prior could then leave the ground truth
    outside the region the crop was sized for)."""
    if not record or not record.get("name"):
        return None, "the set records no noise model"
    name = str(record["name"])
    if name == "recorded":
        return None, "its priors are the recorded GNSS fixes (noise 'recorded')"
    if name == "fixed":
        return None, "its priors are fixed by the preparer (noise 'fixed', e.g. a split file's)"
    if name not in NOISE_MODELS:
        return None, f"its noise model {name!r} is not one of {sorted(NOISE_MODELS)}"
    try:
        model = get_noise_model(name, dict(record.get("params") or {}))
    except (UvilarError, TypeError, ValueError) as e:
        return None, f"its noise parameters cannot be read ({e})"
    if model.search_radius_m > search_radius_m + 1e-9 or model.search_yaw_deg > search_yaw_deg + 1e-9:
        return None, (
            f"its noise model {name!r} (±{model.search_radius_m:g} m / ±{model.search_yaw_deg:g}°) reaches "
            f"beyond the set's search region (±{search_radius_m:g} m / ±{search_yaw_deg:g}°)"
        )
    if not isinstance(model, (UniformNoise, GaussianNoise, DriftNoise)):
        return None, f"its noise model {name!r} cannot be redrawn per item"
    return model, (
        f"noise {name!r} (±{model.search_radius_m:g} m / ±{model.search_yaw_deg:g}°), redrawn per item and epoch"
    )


class FreshPriors:
    """Training priors drawn afresh per (epoch, item) from a set's noise model (module docstring).

    ``frames``: the items' frames, in item order; ``seed``: the run's seed (≥ 0). An independent
    model (``fine``, ``reloc``, ``gaussian``) draws item ``index``'s offset from a generator seeded by
    ``SeedSequence([seed, epoch, index])``; ``drift`` walks each drive once per epoch from
    ``SeedSequence([seed, epoch, hash(sequence)])`` (cached for the current epoch). A prior depends
    on nothing else: not on the order items are asked for, the process (loader workers, DDP ranks)
    or what was drawn before.
    """

    def __init__(self, model: NoiseModel, frames: Sequence[Frame], seed: int) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise UvilarError(
                f"train.seed = {seed!r}: fresh training priors need a whole number ≥ 0; set one, or "
                "keep the stored priors with --set data.fresh_priors=false"
            )
        if not isinstance(model, (UniformNoise, GaussianNoise, DriftNoise)):
            raise UvilarError(f"noise model {model.name!r} cannot be redrawn per item")
        if any(not f.has_gt for f in frames):
            raise UvilarError("fresh priors are drawn around the ground truth; this set has frames without it")
        self.model, self.frames, self.seed = model, list(frames), int(seed)
        self._sequences = _by_sequence(self.frames) if isinstance(model, DriftNoise) else {}
        self._epoch: int | None = None
        self._walks: dict[str, dict[int, NDArray[np.float64]]] = {}

    def prior(self, epoch: int, index: int) -> NDArray[np.float64]:
        """The prior (x_m, y_m, yaw_rad) of item ``index`` in ``epoch``."""
        if epoch < 0 or not 0 <= index < len(self.frames):
            raise IndexError(f"epoch {epoch}, item {index} of {len(self.frames)}")
        model, frame = self.model, self.frames[index]
        if isinstance(model, DriftNoise):
            if self._epoch != epoch:
                self._epoch, self._walks = epoch, {}
            seq = frame.sequence
            if seq not in self._walks:
                rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(epoch), _sequence_key(seq)]))
                self._walks[seq] = model.sequence_priors(self.frames, self._sequences[seq], rng)
            return self._walks[seq][index].copy()
        assert isinstance(model, (UniformNoise, GaussianNoise))
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(epoch), int(index)]))
        return compose(frame.pose, model.offset(rng))


def parse_params(items: Sequence[str]) -> dict[str, float]:
    """``["sigma_m=2", "truncate_sigma=3"]`` (CLI ``--noise-param``) → dict."""
    out: dict[str, float] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise UvilarError(f"noise parameter {item!r} must look like KEY=VALUE")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            raise UvilarError(f"noise parameter {key!r} must be a number, got {value!r}") from None
    return out
