"""The demo report's statistics and map windows, and scripts/demo.sh's data location."""

from __future__ import annotations

import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from uvilar.errors import UvilarError
from uvilar.metrics import rank_average, spearman
from uvilar.report import map_panels, square_box

REPO = Path(__file__).resolve().parents[1]


def test_ranks_average_ties() -> None:
    np.testing.assert_array_equal(rank_average([10, 20, 20, 30]), [1, 2.5, 2.5, 4])
    np.testing.assert_array_equal(rank_average([3.0, 1.0, 2.0, 1.0, 1.0]), [5, 2, 4, 2, 2])
    assert rank_average([]).shape == (0,)


def test_spearman_matches_known_values() -> None:
    # reference values from scipy.stats.spearmanr 1.17
    assert spearman([1, 2, 3, 4, 5], [5, 6, 7, 8, 7]) == pytest.approx(0.8207826816681233, abs=1e-12)
    assert spearman([3.1, 1.2, 1.2, 5.0, 2.2, 2.2, 2.2], [1, 2, 3, 4, 5, 6, 7]) == pytest.approx(
        0.05613608914238399, abs=1e-12
    )
    assert spearman([1, 2, 3], [30, 20, 10]) == pytest.approx(-1.0)
    x = np.random.default_rng(0).normal(size=50)
    assert spearman(x, np.exp(x)) == pytest.approx(1.0)  # any increasing map keeps the ranks
    assert math.isnan(spearman([1, 1, 1], [1, 2, 3]))
    with pytest.raises(ValueError, match="one length"):
        spearman([1, 2], [1, 2, 3])


def _drive(x0: float, y0: float, length_m: float = 100.0, heading: float = 0.3) -> np.ndarray:
    s = np.linspace(0, length_m, 16)
    return np.stack([x0 + s * math.cos(heading), y0 + s * math.sin(heading)], 1)


def _covers(box: tuple[float, float, float, float], pts: np.ndarray, margin_m: float) -> bool:
    x0, y0, x1, y1 = box
    return bool(
        (pts[:, 0] >= x0 + margin_m - 1e-9).all()
        and (pts[:, 0] <= x1 - margin_m + 1e-9).all()
        and (pts[:, 1] >= y0 + margin_m - 1e-9).all()
        and (pts[:, 1] <= y1 - margin_m + 1e-9).all()
    )


def test_square_box_covers_the_points_with_a_bounded_margin() -> None:
    pts = _drive(500.0, -200.0)
    x0, y0, x1, y1 = square_box(pts, 40.0)
    assert x1 - x0 == pytest.approx(y1 - y0)
    assert _covers((x0, y0, x1, y1), pts, 40.0)
    extent = pts.max(0) - pts.min(0)
    assert x1 - x0 == pytest.approx(max(extent) + 80.0)  # no wider than the drive plus the margins


def test_far_apart_drives_get_panels_of_their_own_and_near_ones_share() -> None:
    drives = {"a": _drive(0, 0), "b": _drive(30, 40), "c": _drive(3000, 1500), "d": _drive(-2500, 800)}
    panels = map_panels(drives, margin_m=40.0, max_panel_m=400.0)
    assert [p.drives for p in panels] == [("a", "b"), ("c",), ("d",)]
    for p in panels:
        pts = np.concatenate([drives[d] for d in p.drives])
        assert _covers(p.box_m, pts, 40.0)
        assert p.size_m <= max(pts.max(0) - pts.min(0)) + 80.0 + 1e-9
        assert p.size_m < 400.0  # a 100 m drive fills a good part of its panel, not a dot
    # a city-wide bounding box would have been ~5.5 km wide
    assert max(p.size_m for p in panels) < 0.05 * 5500


def test_panel_count_is_bounded() -> None:
    rng = np.random.default_rng(0)
    drives = {f"d{k:02d}": _drive(*rng.uniform(-5000, 5000, 2)) for k in range(30)}
    panels = map_panels(drives, max_panels=6)
    assert len(panels) <= 6
    assert sorted(d for p in panels for d in p.drives) == sorted(drives)  # every drive once
    for p in panels:
        assert _covers(p.box_m, np.concatenate([drives[d] for d in p.drives]), 40.0)
    with pytest.raises(UvilarError, match="no drives"):
        map_panels({})


def test_demo_script_says_where_its_data_is_missing(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "DATA"}
    r = subprocess.run(
        ["bash", str(REPO / "scripts" / "demo.sh"), "--data-root", str(tmp_path)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1
    assert f"{tmp_path}/osm/monaco-2016.osm.pbf is missing; pass --data-root DIR" in r.stderr
    r = subprocess.run(
        ["bash", str(REPO / "scripts" / "demo.sh"), "--bogus"], env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and "usage: bash scripts/demo.sh [--quick|--full] [--data-root DIR]" in r.stderr


def test_uvilar_demo_passes_its_options_to_write_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from uvilar.cli.main import main

    import uvilar.report

    seen: dict[str, object] = {}

    def fake_report(out: Path, set_dir: Path, preds: dict[str, str], **kwargs: object) -> Path:
        seen.update(out=out, set_dir=set_dir, preds=preds, **kwargs)
        return out / "report.md"

    monkeypatch.setattr(uvilar.report, "write_report", fake_report)
    rc = main(
        [
            "demo",
            "--set",
            str(tmp_path / "set"),
            "--pred",
            "U-ViLAR=a/pred",
            "--pred",
            "base=b=c",
            "--track",
            "U-ViLAR + EKF=t",
            "--out",
            str(tmp_path / "r"),
            "--title",
            "T",
            "--note",
            "n1",
            "--note",
            "n2",
            "--metrics-note",
            "m1",
        ]
    )
    assert rc == 0 and capsys.readouterr().out.strip() == str(tmp_path / "r" / "report.md")
    assert seen == {
        "out": tmp_path / "r",
        "set_dir": tmp_path / "set",
        "preds": {"U-ViLAR": "a/pred", "base": "b=c"},
        "title": "T",
        "notes": ["n1", "n2"],
        "tracks": {"U-ViLAR + EKF": "t"},
        "metrics_notes": ["m1"],
    }


def test_uvilar_demo_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from uvilar.cli.main import main

    assert main(["demo", "--set", str(tmp_path), "--pred", "no-equals", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err == "uvilar: error: --pred 'no-equals' must be NAME=DIR\n"
    assert main(["demo", "--set", str(tmp_path / "none"), "--pred", "m=p", "--out", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("uvilar: error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "r").exists()


def test_the_sigma_multiple_makes_the_median_ellipse_readable_and_stays_1_when_it_already_is() -> None:
    from uvilar.report import SIGMA_MULTIPLES, sigma_multiple

    assert sigma_multiple([1.0, 2.0, 0.8], 16.0) == 1  # 1 m σ in a 16 m window is already visible
    assert sigma_multiple([0.1, 0.12, 0.15], 16.0) == 10  # 0.12 m × 10 ≥ 4 % of 16 m
    assert sigma_multiple([0.001], 16.0) == SIGMA_MULTIPLES[-1]
    assert sigma_multiple([float("nan"), 0.0], 16.0) == 1
