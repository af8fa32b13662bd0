"""The paper's metrics against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uvilar.metrics import format_tables, pose_errors, recall, summarize


def test_lateral_and_longitudinal_on_a_45_degree_heading() -> None:
    gt = [[10.0, 20.0, math.pi / 4]]
    e = pose_errors([[11.0, 20.0, math.pi / 4]], gt)  # 1 m east of a vehicle heading north-east
    assert e["longitudinal_m"][0] == pytest.approx(math.sqrt(0.5))
    assert e["lateral_m"][0] == pytest.approx(-math.sqrt(0.5))  # to its right
    e = pose_errors([[11.0, 21.0, math.pi / 4]], gt)  # straight ahead
    assert e["longitudinal_m"][0] == pytest.approx(math.sqrt(2)) and e["lateral_m"][0] == pytest.approx(0, abs=1e-12)
    e = pose_errors([[9.0, 21.0, math.pi / 4]], gt)  # straight to its left
    assert e["lateral_m"][0] == pytest.approx(math.sqrt(2)) and e["longitudinal_m"][0] == pytest.approx(0, abs=1e-12)
    assert e["position_m"][0] == pytest.approx(math.sqrt(2))


def test_orientation_is_the_smallest_absolute_difference() -> None:
    e = pose_errors(
        [[0, 0, math.radians(179)], [0, 0, math.radians(-10)]], [[0, 0, math.radians(-179)], [0, 0, math.radians(15)]]
    )
    np.testing.assert_allclose(e["orientation_deg"], [2.0, 25.0])


def test_recall_is_strictly_below_the_threshold() -> None:
    assert recall([0.5, 1.0, 2.9, 3.0, -0.2], 1.0) == pytest.approx(40.0)
    assert recall([0.5, 1.0, 2.9, 3.0, -0.2], 3.0) == pytest.approx(80.0)


def test_summary_by_hand() -> None:
    s = summarize(
        {
            "lateral_m": [0.5, -1.5],
            "longitudinal_m": [3.0, 4.0],
            "orientation_deg": [1.0, 7.0],
            "position_m": [3.0, 5.0],
        }
    )
    assert s["num_frames"] == 2
    assert s["lateral_m_mae"] == pytest.approx(1.0)
    assert s["lateral_m_rmse"] == pytest.approx(math.sqrt((0.25 + 2.25) / 2))
    assert s["longitudinal_m_rmse"] == pytest.approx(math.sqrt(12.5))
    assert s["orientation_deg_mae"] == pytest.approx(4.0)
    assert s["lateral_recall@1m"] == 50.0 and s["lateral_recall@3m"] == 100.0
    assert s["longitudinal_recall@3m"] == 0.0 and s["longitudinal_recall@5m"] == 100.0
    assert s["orientation_recall@1deg"] == 0.0 and s["orientation_recall@5deg"] == 50.0
    assert s["position_recall@5m"] == 50.0
    md = format_tables(s, markdown=True)
    assert "| lateral (m) | 1.000 |" in md and "| position (m) | 0.00 | 0.00 | 50.00 |" in md
    assert "longitudinal (m)" in format_tables(s)
