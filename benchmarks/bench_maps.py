"""Map benchmark: OSM tile-store builds and rotated-crop throughput.

    .venv/bin/python benchmarks/bench_maps.py [--maps monaco-2016 ...] [--workers 2] [--repeat 1]

For each extract of ../shared/data/osm: wall time (median of --repeat builds, each in a
fresh process with --force), km² of grid per second, peak RSS (the builder process and
its largest worker), CPU seconds of the process tree (steadier than wall time on a busy
machine), store size on disk and shards written. Then crop throughput on the
Monaco store (13 classes; or ``--crops-store STORE``, with ``--maps`` and nothing else to
skip the builds), one thread: 120 m × 120 m crops, rotated, at 0.25, 0.5 and 1 m/px, exact
area averages (the default) and the faster ``sampling="box"`` and ``"level"``, (a) along a
drive (consecutive poses 1 m apart: the chunk cache is warm, as in training) and (b) at
random poses anywhere on mapped land (cold cache); median of 5 rounds. Targets (2 cores):
Monaco < 15 s, Liechtenstein < 60 s, each < 1.5 GB peak RSS; crops along a drive ≥ 300/s
at 0.25 m/px, ≥ 1,000/s at 0.5 m/px, ≥ 2,000/s at 1 m/px.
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


# (resolution_m, sampling): "exact" (the default), "box", "level"; see TileStore.crop
CROP_MODES = ((0.25, "exact"), (0.5, "exact"), (0.5, "box"), (0.5, "level"),
              (1.0, "exact"), (1.0, "box"), (1.0, "level"))
TARGETS = {0.25: 300, 0.5: 1000, 1.0: 2000}  # crops/s along a drive, one thread (issue 12)


def bench_crops(store_path: Path, rounds: int = 5, n: int = 200,
                modes: tuple[tuple[float, str], ...] = CROP_MODES, seed: int = 0) -> dict:
    """Crops/s for 120 m crops, one thread: along a drive (200 poses 1 m apart, slowly
    turning: warm cache, as in training on sequences) and at random poses on mapped land with
    an empty cache (cold: every crop decodes its chunks); median of ``rounds``."""
    import inspect

    import cv2
    import numpy as np

    from uvilar.maps.store import open_store

    cv2.setNumThreads(1)  # one thread, as in a DataLoader worker
    store = open_store(store_path)
    # a store reader from before format 2 has no ``sampling``: it point-samples coarse crops
    levels = "sampling" in inspect.signature(store.crop).parameters
    rng = np.random.default_rng(seed)
    # poses on mapped land: centres of written overview cells with road coverage
    ov = np.asarray(store.overview()[store.class_index("road")])
    rows, cols = np.nonzero(ov > 64)
    f = store.grid.resolution_m * 8
    xs = store.grid.origin_x_m + (cols + 0.5) * f
    ys = store.grid.origin_y_m - (rows + 0.5) * f
    drive: dict[str, list[float]] = {}
    drive_cpu: dict[str, list[float]] = {}  # per CPU second of this process: steadier on a busy machine
    cold: dict[str, list[float]] = {}
    for _ in range(rounds):
        i = rng.integers(len(xs))
        yaw = rng.uniform(-np.pi, np.pi)
        x0, y0 = xs[i], ys[i]
        idx = rng.integers(len(xs), size=n // 4)
        yaws = rng.uniform(-np.pi, np.pi, size=len(idx))
        for res, sampling in modes:
            if sampling != "exact" and not levels:
                continue
            kw = {"sampling": sampling} if levels else {}
            key = f"{res} m {sampling}"
            store.crop(x0, y0, yaw, 120.0, resolution_m=res, **kw)
            t, cpu = time.perf_counter(), time.process_time()
            for s in range(n):  # a straight drive, 1 m per frame, slowly turning
                store.crop(x0 + s * np.cos(yaw), y0 + s * np.sin(yaw), yaw + 0.002 * s, 120.0,
                           resolution_m=res, **kw)
            drive.setdefault(key, []).append(n / (time.perf_counter() - t))
            drive_cpu.setdefault(key, []).append(n / (time.process_time() - cpu))
            fresh = open_store(store_path)  # empty cache
            t = time.perf_counter()
            for i, a in zip(idx, yaws, strict=True):
                fresh.crop(xs[i], ys[i], a, 120.0, resolution_m=res, **kw)
            cold.setdefault(key, []).append(len(idx) / (time.perf_counter() - t))
    return {"drive_crops_per_s": {k: statistics.median(v) for k, v in drive.items()},
            "drive_crops_per_cpu_s": {k: statistics.median(v) for k, v in drive_cpu.items()},
            "random_cold_crops_per_s": {k: statistics.median(v) for k, v in cold.items()}}


def print_crops(c: dict) -> None:
    print(f"{'crops 120 m, one thread':<24} {'drive /s':>9} {'/CPU s':>7} {'cold /s':>8} {'target':>7}")
    for key, rate in c["drive_crops_per_s"].items():
        target = TARGETS.get(float(key.split()[0]), 0)
        print(f"{key:<24} {rate:9.0f} {c['drive_crops_per_cpu_s'][key]:7.0f} "
              f"{c['random_cold_crops_per_s'][key]:8.0f} {target:>7}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maps", nargs="*", default=["monaco-2016", "andorra-2019", "liechtenstein-2022"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--crops-store", type=Path, metavar="STORE",
                    help="measure crops on this store (with --maps and no builds: crops only)")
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
        if args.crops_store is not None:
            results["crops"] = bench_crops(args.crops_store)
        elif "monaco-2016" in args.maps:
            results["crops"] = bench_crops(out_dir / "monaco-2016.zarr")
        if "crops" in results:
            print_crops(results["crops"])
    print(f"(self peak RSS, this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
