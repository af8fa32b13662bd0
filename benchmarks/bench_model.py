"""Model benchmark: forward latency, peak memory and training-step time, U-ViLAR vs baseline.

    .venv/bin/python benchmarks/bench_model.py [--threads 2] [--repeat 5] [--crop-m 120]
        [--device cpu|cuda] [--json out.json] [--cases default|reloc|all] [--compare-code OTHER_CHECKOUT]

Configurations are the shipped defaults: ``configs/uvilar.yaml`` (1 camera, 128×256),
``configs/uvilar_6cam.yaml`` (6 cameras, 96×160) and ``configs/baseline.yaml`` (1 and 6
cameras, the same image sizes), on synthetic batches that follow the batch contract with a
``--crop-m`` map crop at 0.5 m/px (120 m = the ``fine`` preset: a 120×120-cell map BEV).
Each case runs in a fresh process so that its peak RSS (ru_maxrss; on CUDA, peak allocated
GPU memory) is its own. Reported: forward ms/frame (median of --repeat, batch 1, eval,
no_grad; and the minimum, robust to a shared machine's load), FPS, peak memory, and one training step
(forward + loss + backward + AdamW) at the
config's batch size, median of 3.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, statistics, sys, time
import torch
from uvilar.engine.config import load_run_config
from uvilar.datasets.loader import collate
try:
    from uvilar.sim.synthetic import SyntheticLocalizationDataset
except ImportError:  # a checkout from before the simulator was folded into uvilar.sim (--compare-code)
    from uvilar.engine.synthetic import SyntheticLocalizationDataset
import uvilar
from uvilar.engine.train import fill_from_data
from uvilar.model.registry import build_model

config, cams, threads, repeat = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
crop_m, device = float(sys.argv[5]), sys.argv[6]
overrides = json.loads(sys.argv[7]) if len(sys.argv) > 7 else {}
torch.set_num_threads(threads)
run = load_run_config(config)
model_cfg = {**run.model_config, **overrides.get("model", {})}
crop_m = float(overrides.get("crop_m", crop_m))
if cams == 6 and run.model_name == "template-matching":
    model_cfg.update(bev_x_range_m=[-16.0, 16.0])
hw = tuple(run.data.image_size) if cams == 1 else (96, 160)
ds = SyntheticLocalizationDataset(num_samples=max(4, run.train.batch_size), num_cameras=cams, image_hw=hw,
                                  crop_size_m=crop_m, map_resolution_m=run.data.map_resolution_m or 0.5)
cfg = fill_from_data(run.model_name, model_cfg, ds[0])
torch.manual_seed(0)
model = build_model(run.model_name, cfg).to(device)
dev = torch.device(device)
def to(b):
    return {k: v.to(dev) if isinstance(v, torch.Tensor) else v for k, v in b.items()}
def sync():
    if dev.type == "cuda":
        torch.cuda.synchronize()
one = to(collate([ds[0]]))
model.eval()
times = []
with torch.no_grad():
    model.predict(model(one))
    for _ in range(repeat):
        sync(); t = time.perf_counter()
        model.predict(model(one))
        sync(); times.append(time.perf_counter() - t)
fwd_peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
if dev.type == "cuda":
    fwd_peak_mb = torch.cuda.max_memory_allocated() / 2**20
    torch.cuda.reset_peak_memory_stats()
model.train()
bs = run.train.batch_size
batch = to(collate([ds[i] for i in range(bs)]))
opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
steps = []
for k in range(4):
    sync(); t = time.perf_counter()
    loss = model.loss(batch, model(batch))["total"]
    opt.zero_grad(); loss.backward(); opt.step()
    sync()
    if k:
        steps.append(time.perf_counter() - t)
train_peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
if dev.type == "cuda":
    train_peak_mb = torch.cuda.max_memory_allocated() / 2**20
ms = 1000 * statistics.median(times)
print(json.dumps({"uvilar_file": uvilar.__file__, "model": run.model_name + overrides.get("suffix", ""),
                  "cameras": cams, "image_hw": list(hw),
                  "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
                  "forward_ms_per_frame": ms, "forward_ms_min": 1000 * min(times), "fps": 1000 / ms,
                  "forward_peak_mb": fwd_peak_mb, "train_step_s_min": min(steps),
                  "train_batch": bs, "train_step_s": statistics.median(steps), "train_peak_mb": train_peak_mb}))
"""

CASES: tuple[tuple[str, int, dict[str, object]], ...] = (
    ("configs/uvilar.yaml", 1, {}),
    ("configs/baseline.yaml", 1, {}),
    ("configs/uvilar_6cam.yaml", 6, {}),
    ("configs/baseline.yaml", 6, {}),
)
# the accuracy benchmark's reloc setting (benchmarks/bench_accuracy.py): demo-sized models, 128 m crops at
# 1 m/px, ±32 m / ±32° histograms, batch 4
RELOC_CASES: tuple[tuple[str, int, dict[str, object]], ...] = (
    (
        "configs/demo/uvilar.yaml",
        1,
        {
            "suffix": "-reloc",
            "crop_m": 128.0,
            "model": {"pose_range_m": 32.0, "pose_range_deg": 32.0, "pose_bins_xy": 33, "pose_bins_yaw": 17},
        },
    ),
    (
        "configs/demo/baseline.yaml",
        1,
        {"suffix": "-reloc", "crop_m": 128.0, "model": {"yaw_range_deg": 32.0, "num_rotations": 33}},
    ),
    # the baseline on U-ViLAR's coarse reloc grid (2 m cells, as its association; 2° rotations)
    (
        "configs/demo/baseline.yaml",
        1,
        {
            "suffix": "-reloc-2m",
            "crop_m": 128.0,
            "model": {"yaw_range_deg": 32.0, "num_rotations": 33, "bev_resolution_m": 2.0},
        },
    ),
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--crop-m", type=float, default=120.0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", type=Path)
    ap.add_argument(
        "--cases",
        default="default",
        choices=["default", "reloc", "all"],
        help="shipped configs, the accuracy benchmark's reloc setting, or both",
    )
    ap.add_argument(
        "--compare-code",
        type=Path,
        default=None,
        help="another checkout of uvilar (e.g. `git worktree add /tmp/old <commit>`): every case also runs "
        "with that code, alternating with this one, for a before/after in the same run",
    )
    args = ap.parse_args()
    cases = {"default": CASES, "reloc": RELOC_CASES, "all": CASES + RELOC_CASES}[args.cases]
    rows = []
    # a shared machine's load distorts timings: record it next to them
    print(f"load average before: {os.getloadavg()[0]:.2f} (cores: {os.cpu_count()})", flush=True)
    codes: list[tuple[str, Path]] = [("this", REPO)]
    if args.compare_code is not None:
        codes.append(("compare", args.compare_code.resolve()))
    neutral = tempfile.mkdtemp(prefix="bench_model-")  # `python -c` puts the cwd first on sys.path
    for config, cams, overrides in cases:
        for label, code in codes:
            env = dict(os.environ)
            # each code's package first on the path (it shadows the installed one), run from a folder that
            # holds no package: from the repository `python -c` would import this checkout whatever PYTHONPATH says
            env["PYTHONPATH"] = str(code) + os.pathsep + env.get("PYTHONPATH", "")
            out = subprocess.run(
                [
                    sys.executable,
                    "-c",
                    CHILD,
                    str(REPO / config),
                    str(cams),
                    str(args.threads),
                    str(args.repeat),
                    str(args.crop_m),
                    args.device,
                    json.dumps(overrides),
                ],
                capture_output=True,
                text=True,
                cwd=neutral,
                check=False,
                env=env,
            )
            if out.returncode != 0:
                print(out.stderr, file=sys.stderr)
                return 1
            rows.append({**json.loads(out.stdout.strip().splitlines()[-1]), "code": label})
            r = rows[-1]
            if not r["uvilar_file"].startswith(str(code)):
                print(f"[{label}] ran {r['uvilar_file']}, not the code under {code}", file=sys.stderr)
                return 1
            tag = f"[{label}] " if len(codes) > 1 else ""
            print(
                f"{tag}{r['model']:<18} {r['cameras']} cam {r['image_hw'][0]}×{r['image_hw'][1]}  "
                f"params {r['params_m']:.2f} M  forward {r['forward_ms_per_frame']:.0f} ms/frame "
                f"(min {r['forward_ms_min']:.0f}; {r['fps']:.2f} FPS), peak {r['forward_peak_mb']:.0f} MB  |  "
                f"train step (B={r['train_batch']}) {r['train_step_s']:.2f} s (min {r['train_step_s_min']:.2f}), "
                f"peak {r['train_peak_mb']:.0f} MB",
                flush=True,
            )
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "device": args.device,
                    "threads": args.threads,
                    "crop_m": args.crop_m,
                    "load_average_after": os.getloadavg()[0],
                    "results": rows,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
