"""Plotting never changes matplotlib's backend: importing uvilar in a notebook keeps its inline
backend, and the figures are still written as PNG files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPT = """
import sys
from pathlib import Path
import matplotlib
matplotlib.use("svg")  # the user's choice, e.g. a notebook's inline backend
import numpy as np
import uvilar.datasets.plot, uvilar.report, uvilar.engine.train, uvilar.engine.viz, uvilar.maps.preview
import uvilar.tracking.plot, uvilar.engine.runlog, uvilar.maps.colours
assert matplotlib.get_backend() == "svg", ("an import changed the backend", matplotlib.get_backend())
out = Path(sys.argv[1])
from uvilar.engine.viz import plot_drive, plot_frame
errors = {"lateral_m": np.ones(5), "longitudinal_m": np.ones(5), "orientation_deg": np.ones(5)}
plot_drive(errors, np.ones((5, 3)), out / "drive.png")
plot_frame(out / "frame.png", np.zeros((3, 16, 16), np.float32), 0.5, np.zeros(3), np.ones(3),
           uncertainty_field=np.zeros((8, 8), np.float32), hists={"x": np.ones(9, np.float32)})
from uvilar.report import drive_figure as report_drive
rows = [{"frame_id": f"d/{k}", "pose_world": [k, 0, 0], "gt_pose_world": [0, 0, 0], "sigma": [1, 1, 0.1]}
        for k in range(4)]
report_drive({"model": rows}, out / "report-drive.png")
from uvilar.tracking.plot import plot_tracked_drive
track = [{"step": k, "timestamp_s": float(k), "gt_pose_world": [k, 0, 0], "pose_world": [k, 0.1, 0],
          "measurement_world": [k, 0.2, 0], "gnss_prior": [k, 1, 0], "filter_cov": np.eye(3).tolist()}
         for k in range(4)]
plot_tracked_drive(track, out / "track.png")
from uvilar.maps.grid import Grid
from uvilar.maps.preview import render_png
from uvilar.maps.store import StoreMetadata, write_store
from uvilar.maps.taxonomy import ClassInfo
meta = StoreMetadata(crs="EPSG:32632", grid=Grid(0.0, 64.0, 0.5, 128, 128), classes=(ClassInfo("road", "area"),),
                     source={"kind": "osm"}, builder_version="t", build_time="", options={})
store = write_store(out / "s.zarr", np.full((1, 128, 128), 255, np.uint8), meta)
render_png(store, out / "map.png")
import json
from uvilar.engine.runlog import plot_log
log = out / "log.jsonl"
rows = [{"kind": "epoch", "epoch": k, "train": {"total": 1.0 / k}, "val": {"lateral_m_mae": 0.5}} for k in (1, 2)]
log.write_text("".join(json.dumps(r) + chr(10) for r in rows))
plot_log(log, out / "loss.png")
assert matplotlib.get_backend() == "svg", ("plotting changed the backend", matplotlib.get_backend())
import matplotlib.pyplot as plt
assert plt.get_fignums() == [], "figures were left open in pyplot's registry"
print("backend kept")
"""


def test_plotting_keeps_the_users_backend_and_writes_pngs(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "backend kept" in r.stdout
    for name in ("drive", "frame", "report-drive", "track", "map", "loss"):
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
