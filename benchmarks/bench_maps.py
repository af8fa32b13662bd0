"""Map benchmark: OSM tile-store builds and rotated-crop throughput.

    .venv/bin/python benchmarks/bench_maps.py [--maps monaco-2016 ...] [--workers 2] [--repeat 1]

For each extract of ../shared/data/osm: wall time (median of --repeat builds, each in a
fresh process with --force), km² of grid per second, peak RSS (the builder process and
its largest worker), CPU seconds of the process tree (steadier than wall time on a busy
machine), store size on disk and shards written. Then crop throughput on the
Monaco store, one thread: 120 m × 120 m crops at 0.25 m/px, rotated, (a) along a drive
(consecutive poses 1 m apart: the chunk cache is warm, as in training) and (b) at random
poses anywhere on mapped land (cold cache); median of 5 rounds. Targets (2 cores): Monaco
< 15 s, Liechtenstein < 60 s, each < 1.5 GB peak RSS; ≥ 500 crops/s.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OSM = REPO.parent / "shared" / "data" / "osm"
CHILD = r"""
import json, resource, sys, time
from uvilar.maps.build import build_store
from uvilar.maps.osm import OsmSource
from uvilar.maps.info import disk_bytes
if __name__ == "__main__":
    src, out, workers = sys.argv[1], sys.argv[2], int(sys.argv[3])
    t = time.perf_counter()
    r = build_store(OsmSource(src), out, workers=workers, force=True, quiet=True)
    wall = time.perf_counter() - t
    size, files = disk_bytes(out)
    g = r.metadata.grid
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime
    print(json.dumps({"wall_s": wall, "cpu_s": cpu, "area_km2": g.width_px * g.height_px * g.resolution_m ** 2 / 1e6,
        "rss_self_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_worker_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
        "disk_mb": size / 2**20, "files": files, "shards": r.metadata.stats["shards_written"],
        "blocks": r.metadata.stats["blocks_total"], "features": r.metadata.stats["features"]}))
"""


def bench_build(name: str, out_dir: Path, workers: int, repeat: int) -> dict:
    runs = []
    script = out_dir / "child.py"
    script.write_text(CHILD)
    for _ in range(repeat):
        res = subprocess.run([sys.executable, str(script), str(OSM / f"{name}.osm.pbf"),
                              str(out_dir / f"{name}.zarr"), str(workers)],
                             capture_output=True, text=True, check=True)
        runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
    best = dict(runs[0])
    best["wall_s"] = statistics.median(r["wall_s"] for r in runs)
    best["cpu_s"] = statistics.median(r["cpu_s"] for r in runs)
    best["rss_peak_mb"] = max(max(r["rss_self_mb"], r["rss_worker_mb"]) for r in runs)
    return best


def bench_crops(store_path: Path, rounds: int = 5, n: int = 200) -> dict:
    import cv2
    import numpy as np

    from uvilar.maps.store import open_store

    cv2.setNumThreads(1)  # one thread, as in a DataLoader worker
    store = open_store(store_path)
    rng = np.random.default_rng(0)
    # poses on mapped land: centres of written overview cells with road coverage
    ov = np.asarray(store.overview()[store.class_index("road")])
    rows, cols = np.nonzero(ov > 64)
    f = store.grid.resolution_m * 8
    xs = store.grid.origin_x_m + (cols + 0.5) * f
    ys = store.grid.origin_y_m - (rows + 0.5) * f
    drive, drive_half, cold = [], [], []
    for _ in range(rounds):
        i = rng.integers(len(xs))
        yaw = rng.uniform(-np.pi, np.pi)
        x0, y0 = xs[i], ys[i]
        t = time.perf_counter()
        for s in range(n):  # a straight drive, 1 m per frame, slowly turning
            store.crop(x0 + s * np.cos(yaw), y0 + s * np.sin(yaw), yaw + 0.002 * s, 120.0)
        drive.append(n / (time.perf_counter() - t))
        t = time.perf_counter()
        for s in range(n):  # the same drive, cropped at 0.5 m/px (a CPU model's input)
            store.crop(x0 + s * np.cos(yaw), y0 + s * np.sin(yaw), yaw + 0.002 * s, 120.0, resolution_m=0.5)
        drive_half.append(n / (time.perf_counter() - t))
        fresh = open_store(store_path)  # empty cache
        idx = rng.integers(len(xs), size=n // 4)
        t = time.perf_counter()
        for i in idx:
            fresh.crop(xs[i], ys[i], rng.uniform(-np.pi, np.pi), 120.0)
        cold.append(len(idx) / (time.perf_counter() - t))
    return {"drive_crops_per_s": statistics.median(drive),
            "drive_crops_per_s_at_0.5m": statistics.median(drive_half),
            "random_cold_crops_per_s": statistics.median(cold)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maps", nargs="+", default=["monaco-2016", "andorra-2019", "liechtenstein-2022"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    results: dict = {"machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]}, "builds": {}}
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = Path(tmp)
        print(f"{'map':<20} {'wall s':>8} {'CPU s':>7} {'km²':>8} {'km²/s':>8} {'peak RSS MB':>12} {'disk MB':>8} "
              f"{'shards':>7} {'features':>9}")
        for name in args.maps:
            r = bench_build(name, out_dir, args.workers, args.repeat)
            results["builds"][name] = r
            print(f"{name:<20} {r['wall_s']:8.1f} {r['cpu_s']:7.1f} {r['area_km2']:8.1f} {r['area_km2'] / r['wall_s']:8.2f} "
                  f"{r['rss_peak_mb']:12.0f} {r['disk_mb']:8.1f} {r['shards']:>7} {r['features']:>9}")
        if "monaco-2016" in args.maps:
            c = bench_crops(out_dir / "monaco-2016.zarr")
            results["crops"] = c
            print(f"crops 120 m @ 0.25 m/px, one thread: along a drive {c['drive_crops_per_s']:.0f}/s, "
                  f"random cold {c['random_cold_crops_per_s']:.0f}/s; "
                  f"@ 0.5 m/px along a drive {c['drive_crops_per_s_at_0.5m']:.0f}/s")
    print(f"(self peak RSS, this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
