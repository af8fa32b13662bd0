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


def test_tracking_summary_counts_losses_recovery_time_and_drives_lost_for_good() -> None:
    from uvilar.metrics import format_tracking, tracking_summary

    def row(drive: str, k: int, err_m: float, status: str = "tracking") -> dict:
        return {
            "drive": drive,
            "step": k,
            "timestamp_s": 0.5 * k,
            "pose_world": [err_m, 0.0, 0.0],
            "gt_pose_world": [0.0, 0.0, 0.0],
            "filter_cov": np.diag([1.0, 1.0, 1.0]).tolist(),
            "accepted": err_m < 5,
            "status": status,
        }

    # drive a: lost at steps 2-4, found at 5 (recovery 1.5 s); drive b: lost from step 3 to its end
    rows = [row("a", k, 8.0 if 2 <= k <= 4 else 0.5, "relocalized" if k == 5 else "tracking") for k in range(8)]
    rows += [row("b", k, 9.0 if k >= 3 else 0.2) for k in range(6)]
    s = tracking_summary(rows)
    a, b, o = s["drives"]["a"], s["drives"]["b"], s["overall"]
    assert (a["losses"], a["recovered"], a["recovery_s"], a["lost_for_good"]) == (1, 1, [1.5], False)
    assert (b["losses"], b["recovered"], b["recovery_s"], b["lost_for_good"]) == (1, 0, [], True)
    assert o["drives_lost_for_good"] == 1 and o["recovery_s_max"] == 1.5 and o["relocalizations"] == 1
    assert a["lost_fraction"] == pytest.approx(3 / 8) and o["lost_fraction"] == pytest.approx(6 / 14)
    # NEES with P = I is the squared error; the per-frame 95 % interval is [0.216, 9.35]
    assert a["nees_mean"] == pytest.approx((5 * 0.25 + 3 * 64.0) / 8)
    assert a["nees_in_95"] == pytest.approx(5 / 8)
    lo, hi = o["nees_bounds_95"]
    assert lo < 3 < hi
    assert "1 drive(s) lost for good" in format_tracking(s)
