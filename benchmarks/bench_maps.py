"""Map benchmark: OSM tile-store builds (and against an earlier commit), scaling, crop throughput.

    .venv/bin/python benchmarks/bench_maps.py [--maps monaco-2016 ...] [--workers 2 [1 ...]] [--repeat 1]
        [--resolution 0.25] [--compare-code REV] [--dask 1 2 4] [--codecs] [--no-crops] [--fresh] [--json out.json]
        [--around RADIUS_M [--around-drives 4] [--around-frames 20]]

For each extract of ../shared/data/osm: wall time (median of --repeat builds, each in a
fresh process with --force), km² of grid per second, peak RSS (the builder process and
its largest worker), CPU seconds of the process tree (steadier than wall time on a busy
machine), store size on disk and shards written, and the stage breakdown (CPU seconds of the working thread in
each stage, summed over the processes: read = the OSM file and tag matching, geometry =
projection, clipping and buffering into the spill, raster = spill read-back and drawing,
pyramid = the 2×/4×/8× levels and the pixel and area counts, encode = zstd, shard index and file writes).

``--workers 1 2``: each count in turn, with the speedup over the first. ``--compare-code REV``:
every build also runs with the code of REV (a commit, checked out as a ``git worktree`` in a
temporary folder, or the path of another checkout), alternating A B A B so that both see the
same machine load; prints the ratio of the medians and whether the two stores' decoded rasters
(every level, every class) are bit-identical. ``--dask 1 2 4``: the build on a Dask
``LocalCluster`` of that many single-threaded worker processes (the ``--scheduler`` path), each
store compared with the first. ``--codecs``: the Monaco store's chunks re-encoded with other
zstd levels and blosc-lz4 (size, encode and decode CPU time per chunk). Then crop throughput on the
Monaco store (13 classes; or ``--crops-store STORE``, with ``--maps`` and nothing else to
skip the builds), one thread: 120 m × 120 m crops, rotated, at 0.25, 0.5 and 1 m/px, exact
area averages (the default) and the faster ``sampling="box"`` and ``"level"``, (a) along a
drive (consecutive poses 1 m apart: the chunk cache is warm, as in training) and (b) at
random poses anywhere on mapped land (cold cache); median of 5 rounds. Targets (2 cores):
Monaco < 15 s, Liechtenstein < 60 s, each < 1.5 GB peak RSS; crops along a drive ≥ 300/s
at 0.25 m/px, ≥ 1,000/s at 0.5 m/px, ≥ 2,000/s at 1 m/px.

``--around R``: corridor builds instead (``maps build --around SET --radius-m R``). Per map: one full
build, a simulated sample set driven over it (``uvilar datasets simulate``, ``--around-drives`` drives of
``--around-frames`` frames), then full and corridor builds alternating (A B A B, ``--repeat`` each), each
in a fresh process; prints both, the corridor / full ratios of wall time, CPU time and disk (goal: ≤ 1/4
of both), and checks that crops at every pose of the set are identical in the two stores.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OSM = REPO.parent / "shared" / "data" / "osm"
# the build's imports are under the guard, as the `uvilar` script's are in uvilar.cli.main: a worker process
# re-runs this file as its __main__ (multiprocessing's spawn), and should load no more than the CLI's workers do
CHILD = r"""
import json, resource, sys, time
if __name__ == "__main__":
    import uvilar
    from uvilar.maps.build import build_store
    from uvilar.maps.osm import OsmSource
    from uvilar.maps.info import disk_bytes
    src, out, workers, res, dask = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
    scheduler, cluster = None, None
    if dask:
        from distributed import LocalCluster
        cluster = LocalCluster(n_workers=dask, threads_per_worker=1, processes=True, dashboard_address=None)
        scheduler = cluster.scheduler_address
    t = time.perf_counter()
    kw = {}
    source = OsmSource(src)
    if len(sys.argv) > 7:  # a corridor build: --around SET --radius-m R (this code only)
        from uvilar.maps.build import corridor_around
        kw["around"] = corridor_around(sys.argv[6], float(sys.argv[7]), source.crs, res)
    r = build_store(source, out, workers=workers, force=True, quiet=True, resolution_m=res,
                    scheduler=scheduler, **kw)
    wall = time.perf_counter() - t
    if cluster is not None:
        cluster.close()
    size, files = disk_bytes(out)
    g = r.metadata.grid
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime
    try:  # this process's own peak (ru_maxrss would count the image of the parent it was forked from)
        hwm = [ln for ln in open("/proc/self/status") if ln.startswith("VmHWM:")]
        self_mb = int(hwm[0].split()[1]) / 1024
    except (OSError, IndexError):
        self_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"uvilar_file": uvilar.__file__, "wall_s": wall, "cpu_s": cpu,
        "area_km2": g.width_px * g.height_px * g.resolution_m ** 2 / 1e6,
        "rss_self_mb": self_mb,
        "rss_worker_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
        "disk_mb": size / 2**20, "files": files, "shards": r.metadata.stats["shards_written"],
        "blocks": r.metadata.stats["blocks_total"], "features": r.metadata.stats["features"],
        "stages_s": getattr(r, "stage_seconds", {})}))
"""
STAGES = ("read", "geometry", "raster", "pyramid", "encode")


def _run_build(
    code: Path,
    name: str,
    out: Path,
    workers: int,
    resolution_m: float,
    dask: int,
    neutral: Path,
    around: tuple[Path, float] | None = None,
) -> dict:
    """One build in a fresh process with ``code``'s uvilar first on the path (run from a folder that
    holds no package, so that the checkout it names is the one imported)."""
    script = neutral / "child.py"
    script.write_text(CHILD)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(code) + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run(
        [
            sys.executable,
            str(script),
            str(OSM / f"{name}.osm.pbf"),
            str(out),
            str(workers),
            str(resolution_m),
            str(dask),
            *([str(around[0]), str(around[1])] if around else []),
        ],
        capture_output=True,
        text=True,
        cwd=neutral,
        env=env,
        check=False,
    )
    if res.returncode != 0:
        raise SystemExit(f"build of {name} with the code at {code} failed:\n{res.stderr[-3000:]}")
    run = json.loads(res.stdout.strip().splitlines()[-1])
    if not run["uvilar_file"].startswith(str(code)):
        raise SystemExit(f"ran {run['uvilar_file']}, not the code under {code}")
    return run


def _summary(runs: list[dict]) -> dict:
    best = dict(runs[0])
    best["runs"] = len(runs)
    best["wall_s"] = statistics.median(r["wall_s"] for r in runs)
    best["wall_s_all"] = [round(r["wall_s"], 2) for r in runs]
    best["cpu_s"] = statistics.median(r["cpu_s"] for r in runs)
    best["rss_peak_mb"] = max(max(r["rss_self_mb"], r["rss_worker_mb"]) for r in runs)
    best["stages_s"] = {
        k: statistics.median(r["stages_s"].get(k, 0.0) for r in runs)
        for k in STAGES
        if any(k in r["stages_s"] for r in runs)
    }
    return best


def bench_build(
    name: str,
    out_dir: Path,
    workers: int,
    repeat: int,
    resolution_m: float = 0.25,
    codes: dict[str, Path] | None = None,
    dask: int = 0,
    fresh: bool = False,
) -> dict[str, dict]:
    """{code label: summary} of ``repeat`` builds with each code, alternating (A B A B …). ``fresh``:
    the previous build's store is removed before each build, outside its timing (otherwise the build
    replaces it with --force, and removing the old store's files is part of its time)."""
    codes = codes or {"this": REPO}
    runs: dict[str, list[dict]] = {label: [] for label in codes}
    neutral = out_dir / "neutral"
    neutral.mkdir(exist_ok=True)
    for _ in range(repeat):
        for label, code in codes.items():
            out = out_dir / f"{name}-{label}.zarr"
            if fresh and out.exists():
                shutil.rmtree(out)
                os.sync()  # the removal's writes done before the timed build starts
            runs[label].append(_run_build(code, name, out, workers, resolution_m, dask, neutral))
    return {label: _summary(r) for label, r in runs.items()}


def same_rasters(a: Path, b: Path) -> str | None:
    """None if stores ``a`` and ``b`` decode to the same uint8 rasters on every level, else where
    they differ (read through zarr itself, block by block)."""
    import numpy as np
    import zarr

    ga, gb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    if ga.attrs["uvilar"]["grid"] != gb.attrs["uvilar"]["grid"]:
        return "the grids differ"
    for name in ("coverage", "coverage_2x", "coverage_4x", "overview"):
        xa, xb = ga[name], gb[name]
        if xa.shape != xb.shape:
            return f"{name}: shape {xa.shape} vs {xb.shape}"
        step = 2048  # a block at a time: the comparison holds ~2 × 54 MB
        for r in range(0, xa.shape[1], step):
            for c in range(0, xa.shape[2], step):
                pa = np.asarray(xa[:, r : r + step, c : c + step])
                pb = np.asarray(xb[:, r : r + step, c : c + step])
                if not np.array_equal(pa, pb):
                    return f"{name}: {int((pa != pb).sum())} pixels differ in the window at row {r}, col {c}"
    return None


def checkout(rev: str, where: Path) -> Path:
    """The code of ``rev``: an existing folder as it is, else a detached ``git worktree`` of it."""
    if Path(rev).is_dir():
        return Path(rev).resolve()
    path = where / f"code-{rev.replace('/', '_')}"
    subprocess.run(
        ["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), rev], check=True, capture_output=True
    )
    return path


def print_build(name: str, label: str, r: dict) -> None:
    stages = " ".join(f"{k} {v:.1f}" for k, v in r["stages_s"].items())
    print(
        f"{name:<20} {label:<12} {r['wall_s']:8.1f} {r['cpu_s']:7.1f} {r['area_km2']:8.1f} "
        f"{r['area_km2'] / r['wall_s']:8.2f} {r['rss_peak_mb']:12.0f} {r['disk_mb']:8.1f} {r['shards']:>7} "
        f"{r['features']:>9}  {stages}",
        flush=True,
    )


# (resolution_m, sampling): "exact" (the default), "box", "level"; see TileStore.crop
CROP_MODES = (
    (0.25, "exact"),
    (0.5, "exact"),
    (0.5, "box"),
    (0.5, "level"),
    (1.0, "exact"),
    (1.0, "box"),
    (1.0, "level"),
)
TARGETS = {0.25: 300, 0.5: 1000, 1.0: 2000}  # crops/s along a drive, one thread (issue 12)


def bench_crops(
    store_path: Path, rounds: int = 5, n: int = 200, modes: tuple[tuple[float, str], ...] = CROP_MODES, seed: int = 0
) -> dict:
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
                store.crop(x0 + s * np.cos(yaw), y0 + s * np.sin(yaw), yaw + 0.002 * s, 120.0, resolution_m=res, **kw)
            drive.setdefault(key, []).append(n / (time.perf_counter() - t))
            drive_cpu.setdefault(key, []).append(n / (time.process_time() - cpu))
            fresh = open_store(store_path)  # empty cache
            t = time.perf_counter()
            for i, a in zip(idx, yaws, strict=True):
                fresh.crop(xs[i], ys[i], a, 120.0, resolution_m=res, **kw)
            cold.setdefault(key, []).append(len(idx) / (time.perf_counter() - t))
    return {
        "drive_crops_per_s": {k: statistics.median(v) for k, v in drive.items()},
        "drive_crops_per_cpu_s": {k: statistics.median(v) for k, v in drive_cpu.items()},
        "random_cold_crops_per_s": {k: statistics.median(v) for k, v in cold.items()},
    }


CODEC_LEVELS = (-5, -3, -1, 1, 3, 5)  # zstd levels tried (the store writes level 1)


def bench_codecs(store_path: Path, every: int = 3) -> list[dict]:
    """The inner chunks of every ``every``-th written shard of a store, re-encoded with zstd at each
    of ``CODEC_LEVELS`` (frame checksum on, as the store writes them) and with blosc-lz4: MiB, ratio
    and ms per chunk to encode and to decode. The numbers behind the store's codec choice."""
    import numcodecs
    import numpy as np

    from uvilar.maps.shards import chunk_path, read_planes, read_shard_index
    from uvilar.maps.store import open_store

    store = open_store(store_path)
    chunks = []
    for r, c in store.metadata.stats["shards"][::every]:
        path = chunk_path(store.path, "coverage", r, c)
        index = read_shard_index(path, store.num_classes, 2048)
        assert index is not None
        for i in range(4):
            for j in range(4):
                chunks += [np.ascontiguousarray(v) for v in read_planes(path, index, i, j).values()]
    raw = sum(c.nbytes for c in chunks)
    codecs = [(f"zstd {lv}", numcodecs.Zstd(level=lv, checksum=True)) for lv in CODEC_LEVELS]
    codecs.append(("blosc lz4 5", numcodecs.Blosc(cname="lz4", clevel=5, shuffle=0)))
    rows = []
    for name, codec in codecs:
        t = time.process_time()
        encoded = [codec.encode(ch) for ch in chunks]
        enc = time.process_time() - t
        t = time.process_time()
        for e in encoded:
            codec.decode(e)
        dec = time.process_time() - t
        size = sum(len(e) for e in encoded)
        rows.append(
            {
                "codec": name,
                "chunks": len(chunks),
                "mib": size / 2**20,
                "ratio": raw / size,
                "encode_ms_per_chunk": 1e3 * enc / len(chunks),
                "decode_ms_per_chunk": 1e3 * dec / len(chunks),
            }
        )
        print(
            f"{name:<14} {rows[-1]['mib']:8.2f} MiB {rows[-1]['ratio']:6.1f}×  encode "
            f"{rows[-1]['encode_ms_per_chunk']:.3f} ms  decode {rows[-1]['decode_ms_per_chunk']:.3f} ms per chunk "
            f"(CPU, {len(chunks)} chunks of 512²)",
            flush=True,
        )
    return rows


def print_crops(c: dict) -> None:
    print(f"{'crops 120 m, one thread':<24} {'drive /s':>9} {'/CPU s':>7} {'cold /s':>8} {'target':>7}")
    for key, rate in c["drive_crops_per_s"].items():
        target = TARGETS.get(float(key.split()[0]), 0)
        print(
            f"{key:<24} {rate:9.0f} {c['drive_crops_per_cpu_s'][key]:7.0f} "
            f"{c['random_cold_crops_per_s'][key]:8.0f} {target:>7}"
        )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maps", nargs="*", default=["monaco-2016", "andorra-2019", "liechtenstein-2022"])
    ap.add_argument("--workers", type=int, nargs="+", default=[2], help="worker counts, each in turn")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--resolution", type=float, default=0.25, help="metres per pixel (0.25)")
    ap.add_argument(
        "--compare-code",
        metavar="REV",
        help="a commit (checked out as a temporary git worktree) or another checkout's folder: every "
        "build also runs with that code, alternating, for a before/after in the same run",
    )
    ap.add_argument(
        "--dask",
        type=int,
        nargs="*",
        default=[],
        metavar="N",
        help="also build on a Dask LocalCluster of N single-threaded workers (each N in turn)",
    )
    ap.add_argument("--no-crops", action="store_true", help="builds only")
    ap.add_argument(
        "--fresh",
        action="store_true",
        help="remove the previous repeat's store before each build, outside the timing (by default each "
        "build replaces it with --force and pays for removing its files)",
    )
    ap.add_argument(
        "--codecs",
        action="store_true",
        help="also re-encode the Monaco store's chunks with other zstd levels and blosc (size, time)",
    )
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument(
        "--around",
        type=float,
        metavar="RADIUS_M",
        help="corridor builds around a simulated set, with this --radius-m, against the full build",
    )
    ap.add_argument("--around-drives", type=int, default=4, help="drives of the simulated set (4)")
    ap.add_argument("--around-frames", type=int, default=20, help="frames per drive of the simulated set (20)")
    ap.add_argument(
        "--crops-store",
        type=Path,
        metavar="STORE",
        help="measure crops on this store (with --maps and no builds: crops only)",
    )
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    results: dict = {
        "machine": {
            "cpus": os.cpu_count(),
            "python": sys.version.split()[0],
            "load_average_before": os.getloadavg()[0],
        },
        "command": " ".join(sys.argv),
        "resolution_m": args.resolution,
        "builds": {},
    }
    print(f"load average before: {os.getloadavg()[0]:.2f} (cores: {os.cpu_count()})", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = Path(tmp)
        codes = {"this": REPO}
        if args.compare_code:
            codes["compare"] = checkout(args.compare_code, out_dir)
            results["compare_code"] = args.compare_code
        try:
            if args.around is not None:
                print(
                    f"{'map':<20} {'build':<12} {'wall s':>8} {'CPU s':>7} {'km²':>8} {'km²/s':>8} "
                    f"{'peak RSS MB':>12} {'disk MB':>8} {'shards':>7} {'features':>9}  stages (CPU s)",
                    flush=True,
                )
                bench_around(args, out_dir, results)
                args.no_crops = True
                args.maps = []
            else:
                _builds(args, out_dir, codes, results)
            if args.codecs and "monaco-2016" in args.maps:
                results["codecs"] = bench_codecs(out_dir / "monaco-2016-this.zarr")
            crops_store = args.crops_store
            if crops_store is None and "monaco-2016" in args.maps and not args.no_crops:
                crops_store = out_dir / "monaco-2016-this.zarr"
            if crops_store is not None:
                results["crops"] = bench_crops(crops_store)
                print_crops(results["crops"])
        finally:
            for label, code in codes.items():
                if label != "this" and code.is_relative_to(out_dir):
                    subprocess.run(
                        ["git", "-C", str(REPO), "worktree", "remove", "--force", str(code)],
                        check=False,
                        capture_output=True,
                    )
    results["machine"]["load_average_after"] = os.getloadavg()[0]
    print(
        f"(self peak RSS, this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; "
        f"load average after: {os.getloadavg()[0]:.2f})"
    )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


def simulate_set(store: Path, out: Path, drives: int, frames: int) -> Path:
    """A simulated sample set driven over ``store`` (the CLI, seed 0)."""
    cmd = [sys.executable, "-m", "uvilar.cli.main", "datasets", "simulate", "--store", str(store), "--out", str(out)]
    cmd += ["--drives", str(drives), "--frames-per-drive", str(frames), "--quiet"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"uvilar datasets simulate failed:\n{res.stderr[-3000:]}")
    return out


def same_crops(full: Path, corridor: Path, set_dir: Path, size_m: float = 120.0) -> tuple[int, int]:
    """(crops compared, crops that differ) at every pose and prior of the set, in both stores."""
    import numpy as np

    from uvilar.datasets.samples import read_sample_set
    from uvilar.maps.store import open_store

    a, b = open_store(full), open_store(corridor)
    differ = n = 0
    for s in read_sample_set(set_dir, stores={"default": full}).samples:
        for x, y, yaw in (s.frame.pose, s.prior_pose):
            n += 1
            differ += not np.array_equal(a.crop(x, y, yaw, size_m), b.crop(x, y, yaw, size_m))
    return n, differ


def bench_around(args: argparse.Namespace, out_dir: Path, results: dict) -> None:
    """Full vs corridor builds of each map around a simulated set (see the module docstring)."""
    neutral = out_dir / "neutral"
    neutral.mkdir(exist_ok=True)
    workers = args.workers[0]
    for name in args.maps:
        full = out_dir / f"{name}-full.zarr"
        _run_build(REPO, name, full, workers, args.resolution, 0, neutral)
        set_dir = simulate_set(full, out_dir / f"{name}-set", args.around_drives, args.around_frames)
        runs: dict[str, list[dict]] = {"full": [], "corridor": []}
        for _ in range(args.repeat):
            runs["full"].append(_run_build(REPO, name, full, workers, args.resolution, 0, neutral))
            corridor = out_dir / f"{name}-corridor.zarr"
            runs["corridor"].append(
                _run_build(REPO, name, corridor, workers, args.resolution, 0, neutral, (set_dir, args.around))
            )
        by = {label: _summary(r) for label, r in runs.items()}
        for label, r in by.items():
            print_build(name, label, r)
        n, differ = same_crops(full, out_dir / f"{name}-corridor.zarr", set_dir)
        ratio = {k: by["corridor"][k] / by["full"][k] for k in ("wall_s", "cpu_s", "disk_mb")}
        print(
            f"{'':<20} corridor / full: wall {ratio['wall_s']:.3f}×, CPU {ratio['cpu_s']:.3f}×, disk "
            f"{ratio['disk_mb']:.3f}× (goal ≤ 0.25); {by['corridor']['shards']} of {by['full']['shards']} shards; "
            f"{n} crops at the set's poses and priors, {differ} differ",
            flush=True,
        )
        results["builds"][name] = {
            **by,
            "radius_m": args.around,
            "set": {"drives": args.around_drives, "frames_per_drive": args.around_frames},
            "ratio_corridor_over_full": ratio,
            "crops_compared": n,
            "crops_differing": differ,
        }


def _builds(args: argparse.Namespace, out_dir: Path, codes: dict[str, Path], results: dict) -> None:
    print(
        f"{'map':<20} {'code':<12} {'wall s':>8} {'CPU s':>7} {'km²':>8} {'km²/s':>8} {'peak RSS MB':>12} "
        f"{'disk MB':>8} {'shards':>7} {'features':>9}  stages (CPU s)",
        flush=True,
    )
    for name in args.maps:
        entry: dict = {}
        first: dict | None = None
        for workers in args.workers:
            by_code = bench_build(name, out_dir, workers, args.repeat, args.resolution, codes, fresh=args.fresh)
            for label, r in by_code.items():
                print_build(name, f"{label} w{workers}" if len(args.workers) > 1 else label, r)
            this = by_code["this"]
            row: dict = {"this": this}
            if len(codes) > 1:
                label = next(k for k in codes if k != "this")
                other = by_code[label]
                diff = same_rasters(out_dir / f"{name}-this.zarr", out_dir / f"{name}-{label}.zarr")
                row.update(
                    {
                        "compare": other,
                        "wall_ratio_this_over_compare": this["wall_s"] / other["wall_s"],
                        "cpu_ratio_this_over_compare": this["cpu_s"] / other["cpu_s"],
                        "decoded_rasters_identical": diff is None,
                        "difference": diff,
                    }
                )
                print(
                    f"{'':<20} this / {label}: wall {row['wall_ratio_this_over_compare']:.2f}×, CPU "
                    f"{row['cpu_ratio_this_over_compare']:.2f}×; decoded rasters "
                    f"{'bit-identical' if diff is None else 'DIFFER: ' + diff}",
                    flush=True,
                )
            if first is None:
                first = this
                shutil.copytree(out_dir / f"{name}-this.zarr", out_dir / f"{name}-reference.zarr")
            else:
                row["speedup_over_first"] = first["wall_s"] / this["wall_s"]
                diff = same_rasters(out_dir / f"{name}-reference.zarr", out_dir / f"{name}-this.zarr")
                row["same_as_first"] = diff is None
                print(
                    f"{'':<20} {workers} workers: {row['speedup_over_first']:.2f}× the wall time of "
                    f"{args.workers[0]}; store {'bit-identical' if diff is None else 'DIFFERS: ' + diff}",
                    flush=True,
                )
            entry[f"workers_{workers}"] = row
        for n in args.dask:
            r = bench_build(name, out_dir, 1, args.repeat, args.resolution, {"this": REPO}, dask=n)["this"]
            print_build(name, f"dask {n}", r)
            diff = same_rasters(out_dir / f"{name}-reference.zarr", out_dir / f"{name}-this.zarr")
            r["same_as_first"] = diff is None
            print(
                f"{'':<20} dask {n}: store {'bit-identical' if diff is None else 'DIFFERS: ' + diff} "
                f"to the --workers {args.workers[0]} one",
                flush=True,
            )
            entry[f"dask_{n}"] = r
        results["builds"][name] = entry
        shutil.rmtree(out_dir / f"{name}-reference.zarr", ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
