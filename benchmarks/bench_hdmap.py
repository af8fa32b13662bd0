"""HD-map build benchmark: a generated nuScenes map expansion (≥ 1 km²) → tile store.

Generates a map with ``tests/data/nuscenes_map/generate.py`` (seeded, the real schema),
then, each in a fresh process so that peak RSS is per step:

* ``load``: ``NuScenesMapSource`` (the devkit parses the JSON) and streaming every feature;
* ``build wN``: ``build_store`` at ``--resolution`` with N worker processes (time, store size
  on disk, peak RSS of the main process and peak of the summed RSS of its whole process
  tree, workers included);
* ``devkit``: for scale, the devkit's own ``get_map_mask`` of the seven polygon layers over
  the same extent at the same resolution (one in-memory array, no store).

    .venv/bin/python benchmarks/bench_hdmap.py [--size-m 1100] [--map singapore-onenorth] [--workers 1,2]
                                               [--no-devkit] [--json out.json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
POLYGON_LAYERS = ["drivable_area", "road_segment", "lane", "ped_crossing", "walkway", "stop_line", "carpark_area"]


def _generator() -> Any:
    path = REPO / "tests" / "data" / "nuscenes_map" / "generate.py"
    spec = importlib.util.spec_from_file_location("bench_generate_nuscenes_map", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _TreeRss:
    """Peak of the summed RSS of this process and all its children, sampled every 20 ms.

    (``getrusage(RUSAGE_CHILDREN)`` cannot serve: on Linux a child inherits its parent's
    peak across fork/exec, and importing the devkit starts a helper process.)
    """

    def __init__(self) -> None:
        import psutil  # a dependency of dask.distributed

        self._proc = psutil.Process()
        self.peak_mib = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _sample(self) -> None:
        import psutil

        total = 0
        for proc in [self._proc, *self._proc.children(recursive=True)]:
            try:
                total += proc.memory_info().rss
            except psutil.Error:  # a worker that just exited
                pass
        self.peak_mib = max(self.peak_mib, total / 2**20)

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            self._sample()

    def __enter__(self) -> _TreeRss:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()


def _du_mib(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def step(kind: str, map_name: str, root: Path, store: Path, resolution_m: float, workers: int) -> dict[str, Any]:
    """One measured step (runs in its own process)."""
    sys.path.insert(0, str(REPO))
    from uvilar.maps.nuscenes import NuScenesMapSource

    with _TreeRss() as tree:
        t0 = time.perf_counter()
        source = NuScenesMapSource(root, map_name)
        t_load = time.perf_counter() - t0
        t1 = time.perf_counter()
        if kind == "load":
            n = sum(1 for _ in source.features())
            out: dict[str, Any] = {"features": n, "features_s": time.perf_counter() - t1}
        elif kind == "build":
            from uvilar.maps.build import build_store

            result = build_store(source, store, resolution_m=resolution_m, workers=workers, force=True, quiet=True)
            g = result.metadata.grid
            out = {
                "build_s": time.perf_counter() - t1,
                "store_mib": _du_mib(store),
                "grid_px": [g.width_px, g.height_px],
                "shards": result.metadata.stats.get("shards_written"),
            }
        else:
            x0, y0, x1, y1 = source.bounds()
            w, h = x1 - x0, y1 - y0
            canvas = (round(h / resolution_m), round(w / resolution_m))
            masks = source.map.get_map_mask(((x0 + x1) / 2, (y0 + y1) / 2, h, w), 0.0, POLYGON_LAYERS, canvas)
            out = {
                "devkit_mask_s": time.perf_counter() - t1,
                "canvas_px": list(canvas),
                "mask_mib": masks.nbytes / 2**20,
            }
    return {
        "load_s": t_load,
        **out,
        "peak_rss_main_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "peak_rss_tree_mib": tree.peak_mib,
    }


def _run(kind: str, map_name: str, root: Path, out: Path, resolution_m: float, workers: int) -> dict[str, Any]:
    cmd = [
        sys.executable,
        __file__,
        "--step",
        kind,
        "--map",
        map_name,
        "--root",
        str(root),
        "--out",
        str(out),
        "--resolution",
        str(resolution_m),
        "--workers",
        str(workers),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"step {kind} failed:\n{proc.stderr}")
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size-m", type=float, default=1100.0, help="side of the generated street grid (m)")
    p.add_argument("--map", default="singapore-onenorth", help="map name the expansion is written under")
    p.add_argument("--resolution", type=float, default=0.25)
    p.add_argument("--workers", default="1,2", help="worker counts to time, comma-separated")
    p.add_argument("--no-devkit", action="store_true", help="skip the devkit get_map_mask comparison")
    p.add_argument("--json", type=Path, help="also write the results here")
    p.add_argument("--step", help=argparse.SUPPRESS)
    p.add_argument("--root", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.step:
        print(json.dumps(step(a.step, a.map, a.root, a.out, a.resolution, int(a.workers))))
        return

    with tempfile.TemporaryDirectory(prefix="bench_hdmap_") as tmp:
        root = Path(tmp) / "nuscenes"
        t0 = time.perf_counter()
        gen = _generator()
        width, height = gen.MAP_DIMS_M[a.map]
        # the grid centred on the map's canvas, turned 17° (streets off the pixel grid)
        origin = ((width - a.size_m) / 2, (height - a.size_m) / 2)
        path = gen.generate(root, a.map, size_m=a.size_m, seed=0, origin_m=origin, rotation_deg=17.0)
        t_gen = time.perf_counter() - t0
        sys.path.insert(0, str(REPO))
        import shapely
        from nuscenes.map_expansion.map_api import NuScenesMap

        nmap = NuScenesMap(str(root), a.map)
        drivable = shapely.unary_union(
            [nmap.extract_polygon(t) for r in nmap.drivable_area for t in r["polygon_tokens"]]
        )
        x0, y0, x1, y1 = drivable.bounds
        results: dict[str, Any] = {
            "map": {
                "name": a.map,
                "size_m": a.size_m,
                "extent_km2": round((x1 - x0) * (y1 - y0) / 1e6, 3),
                "drivable_km2": round(drivable.area / 1e6, 3),
                "json_mib": round(path.stat().st_size / 2**20, 1),
                "nodes": len(nmap.node),
                "lanes": len(nmap.lane) + len(nmap.lane_connector),
                "generate_s": round(t_gen, 2),
            },
            "resolution_m": a.resolution,
        }
        del nmap
        results["load"] = _run("load", a.map, root, Path(tmp) / "unused", a.resolution, 1)
        for w in (int(x) for x in a.workers.split(",")):
            results[f"build_w{w}"] = _run("build", a.map, root, Path(tmp) / f"store_w{w}.zarr", a.resolution, w)
        if not a.no_devkit:
            results["devkit_get_map_mask"] = _run("devkit", a.map, root, Path(tmp) / "unused", a.resolution, 1)
    text = json.dumps(results, indent=2, default=lambda v: round(v, 3))
    print(text)
    if a.json:
        a.json.write_text(text)


if __name__ == "__main__":
    main()
