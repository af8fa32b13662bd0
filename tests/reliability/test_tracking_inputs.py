"""A shared set's odometry record, read for `uvilar track --odometry-states`: a value that is not a finite
non-negative number is one line naming the field and the fix, never a NaN prior or an internal error."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import pytest

from uvilar.errors import UvilarError
from uvilar.tracking.run import _odometry_errors


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -0.01, "fast", [0.01], {"sd": 1}, True, None], ids=repr)
def test_a_bad_odometry_prior_is_one_line(value: Any) -> None:
    sset = SimpleNamespace(manifest={"odometry": {"params": {"speed_scale_sd": value}}})
    with pytest.raises(UvilarError) as e:
        _odometry_errors(sset)
    text = str(e.value)
    assert "\n" not in text and "speed_scale_sd" in text and "--odometry-states" in text


@pytest.mark.parametrize("record", [[], "wheel_gyro", {"params": [1, 2]}, {"params": None}], ids=repr)
def test_an_odometry_record_of_another_shape_reads_as_unknown_origin(record: Any) -> None:
    got = _odometry_errors(SimpleNamespace(manifest={"odometry": record}))
    assert (got.scale_sd, got.gyro_bias_sd_rps) == (0.01, 0.002)
