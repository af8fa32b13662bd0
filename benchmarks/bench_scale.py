"""Scale benchmark: what the paper-sized configs cost, measured at batch 1 and 2 and extrapolated to a GPU.

    .venv/bin/python benchmarks/bench_scale.py [--cases paper,demo,assoc,bev] [--only NAME] [--threads 2]
        [--device cpu|cuda] [--amp] [--steps K] [--batches 1,2] [--out benchmarks/results/scale] [--no-flops]
    .venv/bin/python benchmarks/bench_scale.py --render benchmarks/results/scale/results.json   # redo the .md

For each case — ``configs/paper/*.yaml`` at their data's crop, noise and cameras; ``configs/demo/uvilar.yaml``
and ``configs/demo/baseline.yaml`` for reference; with ``assoc`` each paper config at a second association
cell, from which its cost at 0.5 m (the BEV's own cells, paper-literal) is extrapolated; with ``bev`` (not
in the default) the paper configs at 0.5 m measured, where memory allows (a GPU) — it builds the model on a
synthetic batch of the config's shape (``uvilar.sim.synthetic``: images, cameras, map crop at
``data.map_resolution_m``) and, in a fresh subprocess per (case, batch) so that one out-of-memory kill loses
only that row, measures:

* **parameters**;
* **FLOPs** per frame (batch 1) of an inference (eval, no_grad forward + predict) and of a training
  step (forward + loss + backward) with ``torch.utils.flop_counter.FlopCounterMode``. It counts
  matrix products, convolutions and attention (2 FLOPs a multiply-add), not element-wise work,
  ``grid_sample`` or the optimizer: a lower bound on the work;
* **peak memory**: CPU — the process's resident-set high-water mark (``VmHWM`` of
  /proc/self/status, reset before each phase through /proc/self/clear_refs; ``ru_maxrss`` where
  that is unavailable), with glibc's ``MALLOC_MMAP_THRESHOLD_`` at 1 MiB so that freed tensors leave
  the resident set (the default threshold grows to 32 MiB and keeps them in the heap); it includes the
  interpreter, libtorch, the model, the batch, all activations, gradients and the AdamW state. CUDA —
  ``torch.cuda.max_memory_allocated`` (reset per phase), without the CUDA context (~0.5–1 GB) and the
  caching allocator's slack;
* **time**: an inference at batch 1 (median of ``--repeat`` after a warm-up that the FLOP counter
  watches) and one training step (forward + loss + backward + gradient clipping + AdamW, after the
  AdamW state has been created, so that its memory is in the peak; at batch 1 timed with the FLOP
  counter on); ``--steps K``: K more steps timed together (steps/s, samples/s).

From the batch-1 and batch-2 training peaks: memory = fixed + per_sample · B (a line through the
two points), the largest batch that fits an 80 GB GPU keeping ``--margin`` (20 %) free for the
CUDA context, the caching allocator's fragmentation and cuDNN workspaces; the CPU fit is fp32, AMP
on a GPU stores most activations in half precision, so the prediction is conservative. And the
time per nuScenes epoch (28 000 training frames, paper §4) and the inference FPS at an assumed
fraction (``--util``, 30 %) of a GPU's dense peak: A100 312 / V100 125 TFLOP/s fp16 tensor cores
(AMP), V100 15.7 TFLOP/s fp32. Counted FLOPs only: the element-wise and sampling work comes on top.

Output: ``OUT/results.md`` (a Markdown table) and ``OUT/results.json``, written atomically.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

EPOCH_FRAMES = 28_000  # nuScenes training frames (paper §4 "Datasets")
GPUS_TFLOPS = {  # dense peaks (vendor data sheets, SXM parts)
    "A100 fp16": 312.0,
    "V100 fp16": 125.0,
    "V100 fp32": 15.7,
}
PAPER_FPS_V100 = 28.0  # paper §4 "Runtime Analysis"

FINE = "configs/paper/nuscenes_6cam_hdmap_fine.yaml"
NUS_RELOC = "configs/paper/nuscenes_6cam_osm_reloc.yaml"
KITTI_RELOC = "configs/paper/kitti_mono_osm_reloc.yaml"


@dataclass(frozen=True)
class Case:
    name: str
    config: str
    cameras: int
    crop_m: float  # the set's crop_size_m (--crop-size-m at `datasets prepare`)
    search: tuple[float, float]  # the noise: ± m, ± °
    overrides: dict[str, Any] = field(default_factory=dict)  # model-config keys
    batches: tuple[int, ...] = (1, 2)
    timed: bool = True  # time the inference (else only its FLOPs and peak)
    cell_of: str | None = None  # another association cell of this case: extrapolates it to the BEV's cells


CASES: dict[str, list[Case]] = {
    "paper": [
        Case("paper-nus-6cam-hdmap-fine", FINE, 6, 120.0, (2.0, 2.0)),
        Case("paper-nus-6cam-osm-reloc", NUS_RELOC, 6, 128.0, (30.0, 30.0)),
        Case("paper-kitti-mono-osm-reloc", KITTI_RELOC, 1, 128.0, (30.0, 30.0)),
    ],
    "demo": [
        Case("demo-uvilar", "configs/demo/uvilar.yaml", 1, 64.0, (2.0, 2.0)),
        Case("demo-baseline", "configs/demo/baseline.yaml", 1, 64.0, (2.0, 2.0)),
    ],
    # each paper config at a second association cell (batch 1): the association's memory and FLOPs
    # (∝ 1 / cell⁴) separate from the rest, and extrapolate to 0.5 m, the BEV's own cells
    "assoc": [
        Case(
            "paper-nus-6cam-hdmap-fine@2m",
            FINE,
            6,
            120.0,
            (2.0, 2.0),
            {"assoc_cell_m": 2.0},
            (1,),
            False,
            "paper-nus-6cam-hdmap-fine",
        ),
        Case(
            "paper-nus-6cam-osm-reloc@1m",
            NUS_RELOC,
            6,
            128.0,
            (30.0, 30.0),
            {"assoc_cell_m": 1.0},
            (1,),
            False,
            "paper-nus-6cam-osm-reloc",
        ),
        Case(
            "paper-kitti-mono-osm-reloc@2m",
            KITTI_RELOC,
            1,
            128.0,
            (30.0, 30.0),
            {"assoc_cell_m": 2.0},
            (1,),
            False,
            "paper-kitti-mono-osm-reloc",
        ),
    ],
    # each paper config at the BEV's own cells (paper-literal), measured where memory allows (a GPU)
    "bev": [
        Case("paper-nus-6cam-hdmap-fine@0.5m", FINE, 6, 120.0, (2.0, 2.0), {"assoc_cell_m": 0.5}),
        Case("paper-kitti-mono-osm-reloc@0.5m", KITTI_RELOC, 1, 128.0, (30.0, 30.0), {"assoc_cell_m": 0.5}),
        Case("paper-nus-6cam-osm-reloc@0.5m", NUS_RELOC, 6, 128.0, (30.0, 30.0), {"assoc_cell_m": 0.5}, (1,)),
    ],
}


# --- the child: one (case, batch) in a fresh process ------------------------------------------------


def _reset_peak() -> bool:
    """Reset the resident-set high-water mark (Linux ≥ 4.0); False where it cannot be."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def child(spec: dict[str, Any]) -> dict[str, Any]:
    import statistics

    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from uvilar.datasets.loader import collate
    from uvilar.engine.config import load_run_config
    from uvilar.engine.train import fill_from_data
    from uvilar.model.registry import build_model
    from uvilar.sim.synthetic import SyntheticLocalizationDataset

    torch.set_num_threads(int(spec["threads"]))
    dev = torch.device(spec["device"])
    cuda = dev.type == "cuda"
    bsz = int(spec["batch"])
    run = load_run_config(REPO / spec["config"])
    model_cfg = {**run.model_config, **spec["overrides"]}
    hw = tuple(run.data.image_size)
    ds = SyntheticLocalizationDataset(
        num_samples=max(2, bsz),
        num_cameras=int(spec["cameras"]),
        image_hw=hw,
        crop_size_m=float(spec["crop_m"]),
        map_resolution_m=run.data.map_resolution_m or 0.25,
        search_radius_m=float(spec["search"][0]),
        search_yaw_deg=float(spec["search"][1]),
    )
    cfg = fill_from_data(run.model_name, model_cfg, ds[0])
    torch.manual_seed(0)
    model = build_model(run.model_name, cfg).to(dev)

    def to(b: dict[str, Any]) -> dict[str, Any]:
        return {k: v.to(dev) if isinstance(v, torch.Tensor) else v for k, v in b.items()}

    def sync() -> None:
        if cuda:
            torch.cuda.synchronize()

    def reset() -> bool:
        if cuda:
            torch.cuda.reset_peak_memory_stats()
            return True
        return _reset_peak()

    def peak() -> float:
        return torch.cuda.max_memory_allocated() / 2**20 if cuda else _peak_rss_mb()

    out: dict[str, Any] = {
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "batch": bsz,
        "image_hw": list(hw),
        "cameras": int(spec["cameras"]),
        "crop_m": float(spec["crop_m"]),
    }
    if hasattr(model, "describe"):
        out["describe"] = {k: list(v) if isinstance(v, tuple) else v for k, v in model.describe().items()}
    if hasattr(model, "stride"):
        out["assoc_cell_m"] = float(cfg.get("bev_resolution_m", 1.0)) * int(model.stride)
    batch = to(collate([ds[i] for i in range(bsz)]))
    out["rss_before_mb"] = _rss_mb() if not cuda else torch.cuda.memory_allocated() / 2**20
    amp = bool(spec.get("amp")) and cuda

    count = bool(spec.get("flops")) and bsz == 1

    # inference (batch 1 only): a warm-up under the FLOP counter, then `repeat` clean timed runs (median);
    # the peak covers them all (the counter itself holds no tensors)
    if bsz == 1:
        model.eval()
        out["peak_reset"] = reset()
        times = []
        with torch.no_grad(), torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=amp):
            fc = FlopCounterMode(display=False) if count else None
            with fc if fc is not None else _null():
                model.predict(model(batch))
            if fc is not None:
                out["infer_gflops"] = fc.get_total_flops() / 1e9
                out["infer_gflops_by_module"] = _top_modules(fc)
            for _ in range(int(spec["repeat"])):
                sync()
                t = time.perf_counter()
                model.predict(model(batch))
                sync()
                times.append(time.perf_counter() - t)
        if times:
            out["infer_s"] = statistics.median(times)
            out["infer_s_min"] = min(times)
        out["infer_peak_mb"] = peak()

    # a training step as uvilar.engine.train runs it: forward + loss + backward + clip + AdamW. The AdamW
    # state is created first (a step on zero gradients), so the measured step is a steady-state one.
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, weight_decay=0.01)
    for p in params:
        p.grad = torch.zeros_like(p)
    opt.step()
    opt.zero_grad(set_to_none=True)
    scaler = torch.amp.GradScaler("cuda", enabled=amp)

    def train_step() -> torch.Tensor:
        """One step as uvilar.engine.train runs it: autocast forward + loss, scaled backward, clip, AdamW."""
        with torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=amp):
            loss = model.loss(batch, model(batch))["total"]
        scaler.scale(loss).backward()
        scaler.unscale_(opt)
        torch.nn.utils.clip_grad_norm_(params, run.train.grad_clip_norm or float("inf"))
        scaler.step(opt)
        scaler.update()
        opt.zero_grad(set_to_none=True)
        return loss.detach()

    out["peak_reset"] = reset()
    fc = FlopCounterMode(display=False) if count else None
    sync()
    t = time.perf_counter()
    with fc if fc is not None else _null():
        loss = train_step()
    sync()
    out["train_step_s"] = time.perf_counter() - t
    out["train_step_counted"] = fc is not None  # timed with the FLOP counter on
    out["train_peak_mb"] = peak()
    out["loss"] = float(loss)
    if not math.isfinite(out["loss"]):
        raise RuntimeError(f"non-finite loss {out['loss']}")
    if fc is not None:
        out["train_gflops"] = fc.get_total_flops() / 1e9
    if int(spec.get("steps", 0)) > 0:  # throughput: more steps, timed together (the first one above excluded)
        sync()
        t = time.perf_counter()
        for _ in range(int(spec["steps"])):
            loss = train_step()
        sync()
        out["steps_per_s"] = int(spec["steps"]) / (time.perf_counter() - t)
        out["samples_per_s"] = out["steps_per_s"] * bsz
        out["train_peak_mb"] = max(out["train_peak_mb"], peak())
    if spec.get("clean_step"):  # a second step without the counter: its overhead
        sync()
        t = time.perf_counter()
        loss = model.loss(batch, model(batch))["total"]
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        sync()
        out["train_step_s_clean"] = time.perf_counter() - t
    return out


class _null:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def _top_modules(fc: Any) -> dict[str, float]:
    """GFLOPs of the model's direct children (``backbone``, ``view``, ``map_encoder``, …)."""
    out: dict[str, float] = {}
    for name, counts in fc.get_flop_counts().items():
        parts = name.split(".")
        if len(parts) == 2:  # "UViLAR.backbone"
            out[parts[1]] = round(sum(counts.values()) / 1e9, 3)
    return out


# --- the parent ---------------------------------------------------------------------------------------


def run_case(case: Case, batch: int, args: argparse.Namespace) -> dict[str, Any]:
    spec = {
        "config": case.config,
        "cameras": case.cameras,
        "crop_m": case.crop_m,
        "search": list(case.search),
        "overrides": case.overrides,
        "batch": batch,
        "threads": args.threads,
        "device": args.device,
        "repeat": args.repeat if case.timed else 0,
        "flops": not args.no_flops,
        "amp": args.amp,
        "clean_step": args.clean_step,
        "steps": args.steps,
    }
    env = dict(
        os.environ,
        PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
        OMP_NUM_THREADS=str(args.threads),
    )
    if args.device == "cpu":
        # glibc: every block ≥ 1 MiB is its own mapping, returned to the OS when freed (the default threshold
        # grows up to 32 MiB and freed tensors stay in the heap), so the resident set follows the live tensors
        env.setdefault("MALLOC_MMAP_THRESHOLD_", str(1 << 20))
    t = time.perf_counter()
    try:
        proc = subprocess.run(
            [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(spec)],
            capture_output=True,
            text=True,
            timeout=args.timeout,
            env=env,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {args.timeout} s", "wall_s": time.perf_counter() - t}
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        why = "killed (out of memory?)" if proc.returncode in (-9, 137) else f"exit {proc.returncode}"
        tail = (proc.stderr or "").strip().splitlines()[-3:]
        return {"error": f"{why}: {' | '.join(tail)}", "wall_s": wall}
    res: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    res["wall_s"] = wall
    return res


def summarize(name: str, rows: dict[int, dict[str, Any]], args: argparse.Namespace) -> dict[str, Any]:
    """The linear memory fit, the GPU batch and the time predictions of one case."""
    r1, r2 = rows.get(1, {}), rows.get(2, {})
    s: dict[str, Any] = {"name": name}
    if "error" in r1:
        s["error"] = r1["error"]
        return s
    s.update(
        {
            k: r1[k]
            for k in (
                "params_m",
                "image_hw",
                "cameras",
                "crop_m",
                "infer_s",
                "train_step_s",
                "infer_peak_mb",
                "train_peak_mb",
                "describe",
                "assoc_cell_m",
            )
            if k in r1
        }
    )
    if "error" not in r2 and "train_peak_mb" in r2:
        per = r2["train_peak_mb"] - r1["train_peak_mb"]
        fixed = r1["train_peak_mb"] - per
        s.update(per_sample_mb=per, fixed_mb=fixed, train_step_s_b2=r2["train_step_s"])
        usable = args.gpu_mem_gb * 1024 * (1 - args.margin)
        s["gpu_max_batch"] = max(0, math.floor((usable - fixed) / per)) if per > 0 else None
    elif "error" in r2:
        s["b2_error"] = r2["error"]
    if "train_gflops" in r1:
        s["infer_gflops"], s["train_gflops"] = r1["infer_gflops"], r1["train_gflops"]
        s["infer_gflops_by_module"] = r1.get("infer_gflops_by_module", {})
        s["train_gflops_by_module"] = r1.get("train_gflops_by_module", {})
        s["cpu_train_gflops_per_s"] = r1["train_gflops"] / r1["train_step_s"]
        eff = {g: p * 1e12 * args.util for g, p in GPUS_TFLOPS.items()}
        s["epoch_h"] = {g: EPOCH_FRAMES * r1["train_gflops"] * 1e9 / f / 3600 for g, f in eff.items()}
        s["infer_fps"] = {g: f / (r1["infer_gflops"] * 1e9) for g, f in eff.items()}
    return s


def extrapolate_assoc(
    case: Case, other: dict[str, Any], base: dict[str, Any], args: argparse.Namespace, bev_res_m: float
) -> dict[str, Any] | None:
    """A paper config at the BEV's own cells (assoc_cell_m = bev_resolution_m), from two association cells.

    The association (similarity matrix, soft targets, log P, votes, the pooled fusion) costs A·(2 m / c)⁴ at
    cells of c metres, on top of a rest R that does not depend on c; A is all per-sample (∝ B). Two batch-1
    training peaks (and FLOP counts) at c₀ (the config's) and c₁ give A = (M(c₁) − M(c₀)) / (s₁ − s₀) with
    s = (2 / c)⁴; then per-sample(c) = per-sample(c₀) + A·(s − s₀), and the same for the FLOPs."""
    c0, c1 = base.get("assoc_cell_m"), other.get("assoc_cell_m")
    if not c0 or not c1 or c0 == c1 or "per_sample_mb" not in base or "train_peak_mb" not in other:
        return None
    sc = lambda c: (2.0 / c) ** 4  # noqa: E731
    s0, s1, st = sc(c0), sc(c1), sc(bev_res_m)
    out: dict[str, Any] = {
        "name": f"{base['name']}@{bev_res_m:g}m (extrapolated)",
        "assoc_cell_m": bev_res_m,
        "from_cells_m": [c0, c1],
    }
    a_mb = (other["train_peak_mb"] - base["train_peak_mb"]) / (s1 - s0)
    out["assoc_mb_per_sample_at_2m"] = a_mb
    out["per_sample_mb"] = base["per_sample_mb"] + a_mb * (st - s0)
    out["fixed_mb"] = base["fixed_mb"]
    out["train_peak_mb"] = out["fixed_mb"] + out["per_sample_mb"]
    usable = args.gpu_mem_gb * 1024 * (1 - args.margin)
    out["gpu_max_batch"] = max(0, math.floor((usable - out["fixed_mb"]) / out["per_sample_mb"]))
    for key in ("train_gflops", "infer_gflops"):
        if key in base and key in other:
            unit = (other[key] - base[key]) / (s1 - s0)
            out[key] = base[key] + unit * (st - s0)
    return out


def fmt(v: Any, spec: str = ".1f") -> str:
    if v is None:
        return "–"
    if isinstance(v, float) and not math.isfinite(v):
        return "–"
    return format(v, spec)


def markdown(
    summaries: list[dict[str, Any]], extras: list[dict[str, Any]], meta: dict[str, Any], args: argparse.Namespace
) -> str:
    dev = "GPU" if args.device != "cpu" else "CPU"
    gb = f"{args.gpu_mem_gb:.0f} GB"
    lines = [
        "# Scale benchmark: paper-sized configs",
        "",
        *(
            []
            if meta.get("complete", True)
            else ["**Incomplete: the run was stopped; the cases measured so far.**", ""]
        ),
        f"`{meta['command']}` — {meta['machine']}, torch {meta['torch']}, {args.threads} threads, "
        f"{meta['date']}, {meta['total_s']:.0f} s in all; load average {meta['load_average_before']:.1f} before, "
        f"{meta['load_average_after']:.1f} after (a shared machine: the times are indicative only). Synthetic "
        "batches of each config's shape (uvilar.sim.synthetic, the config's images, cameras, crop and map "
        "resolution); one fresh process per (config, batch).",
        "",
        f"Memory: {meta['memory_method']}. Fit over batch 1 and 2: peak = fixed + per-sample · B. "
        f"Max batch: the largest B with fixed + per-sample · B ≤ {gb} × (1 − {args.margin:.0%}) "
        "(fp32 as measured; AMP keeps most activations in half precision, so it is conservative). FLOPs: "
        "torch.utils.flop_counter (matrix products, convolutions, attention; element-wise work, grid_sample, "
        "FFTs and the optimizer not counted), per frame at batch 1; train = forward + loss + backward. "
        f"Predictions at {args.util:.0%} of the dense peak: A100 312 / V100 125 TFLOP/s fp16 (AMP), V100 "
        f"15.7 TFLOP/s fp32; an epoch = {EPOCH_FRAMES:,} nuScenes training frames; the paper reports "
        f"{PAPER_FPS_V100:.0f} FPS on a V100. Counted FLOPs only: the times are lower bounds, and the FPS of the "
        "small demo models are not meaningful (latency-bound). The batch-1 training step is timed with the FLOP "
        "counter on.",
        "",
        f"| config | params M | images | crop m | assoc cell m | {dev} infer s (B=1) | {dev} train step s "
        f"(B=1 / 2) | infer GFLOP | train GFLOP | peak infer MB | peak train MB (B=1 / 2) | fixed + per-sample MB "
        f"| max batch {gb} | epoch min A100 fp16 | epoch min V100 fp16 | FPS V100 fp16 / fp32 |",
        "|" + "---|" * 16,
    ]
    for s in summaries:
        if "error" in s:
            lines.append(f"| {s['name']} | failed: {s['error']} |" + " |" * 14)
            continue
        hw = s.get("image_hw", [0, 0])
        em, fps = s.get("epoch_h", {}), s.get("infer_fps", {})
        b2 = s.get("train_step_s_b2")
        p2 = (s["fixed_mb"] + 2 * s["per_sample_mb"]) if "per_sample_mb" in s else None
        lines.append(
            f"| {s['name']} | {fmt(s.get('params_m'), '.2f')} | {s.get('cameras')}×{hw[0]}×{hw[1]} | "
            f"{fmt(s.get('crop_m'), '.0f')} | {fmt(s.get('assoc_cell_m'), '.1f')} | {fmt(s.get('infer_s'), '.1f')} | "
            f"{fmt(s.get('train_step_s'), '.1f')} / {fmt(b2, '.1f') if b2 is not None else s.get('b2_error', '–')} | "
            f"{fmt(s.get('infer_gflops'))} | {fmt(s.get('train_gflops'))} | {fmt(s.get('infer_peak_mb'), '.0f')} | "
            f"{fmt(s.get('train_peak_mb'), '.0f')} / {fmt(p2, '.0f')} | "
            f"{fmt(s.get('fixed_mb'), '.0f')} + {fmt(s.get('per_sample_mb'), '.0f')} | "
            f"{fmt(s.get('gpu_max_batch'), 'd')} | "
            f"{fmt(60 * em['A100 fp16'] if em else None, '.1f')} | "
            f"{fmt(60 * em['V100 fp16'] if em else None, '.1f')} | "
            f"{fmt(fps.get('V100 fp16'), '.0f')} / {fmt(fps.get('V100 fp32'), '.0f')} |"
        )
    if extras:
        lines += [
            "",
            "**At the BEV's own cells (assoc_cell_m = bev_resolution_m = 0.5 m, paper-literal), extrapolated** from "
            "each config's row and its row at another association cell (batch 1): the association's memory and "
            "FLOPs scale as (2 m / cell)⁴ and are all per-sample, A = (M(c₁) − M(c₀)) / ((2/c₁)⁴ − (2/c₀)⁴), "
            "per-sample(0.5 m) = per-sample(c₀) + A·(256 − (2/c₀)⁴).",
            "",
            f"| config | from cells m | association MB / sample at 2 m | per-sample MB | batch-1 train peak MB "
            f"| max batch {gb} | train GFLOP | infer GFLOP | epoch min A100 fp16 | FPS V100 fp16 |",
            "|" + "---|" * 10,
        ]
        for e in extras:
            tg, ig = e.get("train_gflops"), e.get("infer_gflops")
            eff = GPUS_TFLOPS["A100 fp16"] * 1e12 * args.util
            ep = EPOCH_FRAMES * tg * 1e9 / eff / 60 if tg else None
            fps = GPUS_TFLOPS["V100 fp16"] * 1e12 * args.util / (ig * 1e9) if ig else None
            lines.append(
                f"| {e['name']} | {' → '.join(f'{c:g}' for c in e['from_cells_m'])} | "
                f"{fmt(e.get('assoc_mb_per_sample_at_2m'), '.1f')} | {fmt(e.get('per_sample_mb'), '.0f')} | "
                f"{fmt(e.get('train_peak_mb'), '.0f')} | {fmt(e.get('gpu_max_batch'), 'd')} | {fmt(tg)} | {fmt(ig)} | "
                f"{fmt(ep, '.1f')} | {fmt(fps, '.0f')} |"
            )
    lines += ["", "GFLOP by module (inference forward, batch 1; the counter cannot split the backward by module):", ""]
    for s in summaries:
        if s.get("infer_gflops_by_module"):
            parts = ", ".join(
                f"{k} {v:.1f}" for k, v in sorted(s["infer_gflops_by_module"].items(), key=lambda kv: -kv[1])
            )
            lines.append(f"- {s['name']}: {parts}")
    return "\n".join(lines) + "\n"


def memory_method(device: str) -> str:
    if device != "cpu":
        return (
            "peak torch.cuda.max_memory_allocated per phase (the CUDA context and the allocator's cached slack "
            "not included)"
        )
    return (
        "peak resident set (VmHWM, reset per phase via /proc/self/clear_refs) of a fresh process per (config, "
        "batch), with glibc's MALLOC_MMAP_THRESHOLD_=1 MiB so that freed tensors go back to the OS and the "
        "resident set follows the live ones: interpreter + libtorch + model + batch + activations + gradients "
        "+ AdamW state"
    )


def render(path: Path) -> int:
    """Rewrite results.md beside ``path`` (a results.json) from its numbers."""
    from uvilar.io import write_text_atomic

    data = json.loads(path.read_text())
    meta = data["meta"]
    meta["memory_method"] = memory_method(meta["device"])
    meta["command"] = meta["command"].strip()
    args = argparse.Namespace(
        device=meta["device"],
        threads=meta["threads"],
        gpu_mem_gb=meta["gpu_mem_gb"],
        margin=meta["margin"],
        util=meta["util"],
    )
    md = markdown(data["summary"], data.get("at_bev_cells_extrapolated") or [], meta, args)
    write_text_atomic(path.with_name("results.md"), md)
    write_text_atomic(path, json.dumps(data, indent=2))
    print(md)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--cases", default="paper,demo,assoc", help="comma list of: " + ", ".join(CASES))
    ap.add_argument("--only", action="append", default=[], help="run only the case(s) of this name (repeatable)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1, help="timed inferences at batch 1 after a warm-up (median)")
    ap.add_argument(
        "--steps",
        type=int,
        default=0,
        help="also time this many more training steps together: steps/s, samples/s (throughput)",
    )
    ap.add_argument(
        "--clean-step",
        action="store_true",
        help="also time a second training step without the FLOP counter (its overhead)",
    )
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--amp", action="store_true", help="fp16 autocast + GradScaler (CUDA only)")
    ap.add_argument(
        "--batches", default=None, help="batch sizes measured, for every case (default: 1,2; the association sweeps 1)"
    )
    ap.add_argument("--no-flops", action="store_true")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per (case, batch) process")
    ap.add_argument("--gpu-mem-gb", type=float, default=80.0)
    ap.add_argument("--margin", type=float, default=0.2, help="fraction of GPU memory kept free")
    ap.add_argument("--util", type=float, default=0.3, help="assumed fraction of the GPU's dense peak")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "scale")
    ap.add_argument("--render", type=Path, metavar="RESULTS_JSON", help="only rewrite results.md from a results.json")
    args = ap.parse_args()
    if args.render:
        return render(args.render)
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return 0

    t0 = time.perf_counter()
    batches = [int(b) for b in args.batches.split(",")] if args.batches else None
    cases = [c for group in args.cases.split(",") for c in CASES[group.strip()]]
    if args.only:
        cases = [c for c in cases if c.name in args.only]
    load_before = os.getloadavg()[0]
    print(f"load average before: {load_before:.2f} (cores: {os.cpu_count()})", flush=True)
    raw: dict[str, dict[int, dict[str, Any]]] = {}
    summaries: list[dict[str, Any]] = []
    for case in cases:
        name = case.name
        raw[name] = {}
        for b in batches or case.batches:
            print(f"{name} batch {b} …", end=" ", flush=True)
            r = run_case(case, b, args)
            raw[name][b] = r
            if "error" in r:
                print(f"FAILED ({r['wall_s']:.0f} s): {r['error']}", flush=True)
            else:
                gf = f", train {r['train_gflops']:.1f} GFLOP" if "train_gflops" in r else ""
                inf = f"infer {r['infer_s']:.2f} s (peak {r['infer_peak_mb']:.0f} MB), " if "infer_s" in r else ""
                clean = f" (without the counter {r['train_step_s_clean']:.2f} s)" if "train_step_s_clean" in r else ""
                if "steps_per_s" in r:
                    clean += f"; {r['steps_per_s']:.2f} steps/s = {r['samples_per_s']:.1f} samples/s"
                print(
                    f"{r['wall_s']:.0f} s: {inf}train step {r['train_step_s']:.2f} s{clean}, "
                    f"peak {r['train_peak_mb']:.0f} MB{gf}",
                    flush=True,
                )
        summaries.append(summarize(name, raw[name], args))
        write_outputs(args, cases, raw, summaries, t0, load_before, final=False)  # what is done so far
    write_outputs(args, cases, raw, summaries, t0, load_before, final=True)
    return 0 if all("error" not in s for s in summaries) else 1


def write_outputs(
    args: argparse.Namespace,
    cases: list[Case],
    raw: dict[str, dict[int, dict[str, Any]]],
    summaries: list[dict[str, Any]],
    t0: float,
    load_before: float,
    final: bool,
) -> None:
    """results.json and results.md of the cases measured so far (after each case: a killed run keeps them)."""
    import torch

    from uvilar.engine.config import load_run_config
    from uvilar.io import write_text_atomic

    by_name = {s["name"]: s for s in summaries}
    extras = []
    for case in cases:
        if case.cell_of and case.cell_of in by_name and case.name in by_name:
            bev = float(load_run_config(REPO / case.config).model_config.get("bev_resolution_m", 1.0))
            e = extrapolate_assoc(case, by_name[case.name], by_name[case.cell_of], args, bev)
            if e is not None:
                extras.append(e)
    cpu_name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu_name = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    machine = (
        f"{torch.cuda.get_device_name(0)}"
        if args.device.startswith("cuda") and torch.cuda.is_available()
        else f"{cpu_name}, {os.cpu_count()} cores visible"
    )
    meta = {
        "command": " ".join(["python benchmarks/bench_scale.py", *sys.argv[1:]]),
        "machine": machine,
        "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d"),
        "total_s": time.perf_counter() - t0,
        "complete": final,
        "memory_method": memory_method(args.device),
        "device": args.device,
        "threads": args.threads,
        "amp": args.amp,
        "gpu_mem_gb": args.gpu_mem_gb,
        "margin": args.margin,
        "util": args.util,
        "gpus_tflops": GPUS_TFLOPS,
        "epoch_frames": EPOCH_FRAMES,
        "load_average_before": load_before,
        "load_average_after": os.getloadavg()[0],
        "cases": [asdict(c) for c in cases],
    }
    md = markdown(summaries, extras, meta, args)
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(
        args.out / "results.json",
        json.dumps(
            {
                "meta": meta,
                "summary": summaries,
                "at_bev_cells_extrapolated": extras,
                "raw": {n: {str(b): r for b, r in rs.items()} for n, rs in raw.items()},
            },
            indent=2,
        ),
    )
    write_text_atomic(args.out / "results.md", md)
    if final:
        print(md)
        print(f"wrote {args.out / 'results.md'} and results.json ({meta['total_s']:.0f} s)")


if __name__ == "__main__":
    sys.exit(main())
