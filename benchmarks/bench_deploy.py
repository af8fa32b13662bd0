"""Deployment benchmark: PyTorch eager vs onnxruntime fp32 vs onnxruntime INT8, per model.

    .venv/bin/python benchmarks/bench_deploy.py [--uvilar CKPT] [--baseline CKPT] [--test SET]
        [--calibration SET] [--threads 2] [--repeat 15] [--cams 1,6] [--out benchmarks/results/deploy]

For each model (the demo-sized checkpoints, ``configs/demo/*.yaml``; by default those the accuracy
benchmark trained, ``out/bench_s100/runs/{uvilar,baseline}-fine``; ``release:NAME`` for released
weights) and each camera count:

1. export fp32 (``uvilar.deploy.export``; the crop of the test set, the checkpoint's image size;
   1 camera: traced on two test frames, 6 cameras: on synthetic frames — the demo checkpoints are
   single-camera models, so the 6-camera rows measure the cost of six images through the same
   BEV, not a 6-camera accuracy) and INT8 (``uvilar.deploy.quantize``: static, QDQ, the image
   encoder, view transform and map encoder; 1 camera calibrated on ``--calibration-frames`` frames
   of the calibration set, 6 cameras on synthetic frames);
2. latency at batch 1 in ONE process, the runtimes interleaved round by round on the same
   frame (the CPU is shared: only the ratios of the same run compare): median and minimum
   ms/frame, FPS, the ratio to eager; onnxruntime with its default session (intra-op threads
   busy-wait between kernels) and with ``session.intra_op.allow_spinning`` off (``-nospin``);
3. peak memory: each runtime alone in a fresh process (ru_maxrss after loading and 3 frames; the
   onnxruntime child does not import torch, as a deployed runtime would not);
4. the model file size (eager: the weights' bytes; onnx: the file);
5. 1 camera: accuracy on the held-out test frames (lateral / longitudinal / orientation MAE) of
   the three runtimes and the parity of onnxruntime fp32 with eager (max |Δ| over the frames);
6. the onnxruntime profile of U-ViLAR (fp32, INT8; 1 camera): the operator types that hold the time.

Writes ``--out``/results.json and results.md.

``--gpu OUT.json`` (scripts/gpu-check.sh): the execution-provider rows instead — untrained models of
``configs/demo/*.yaml`` (latency does not depend on the weights), 1 and 6 cameras, batch 1: PyTorch
eager on ``--device``, and onnxruntime with each of the CUDA and TensorRT execution providers this
onnxruntime has (fp32; TensorRT also the INT8 QDQ model), else the CPU provider; one JSON row each,
interleaved as above. A provider onnxruntime lacks is a row saying so.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

MODELS = {
    "uvilar": "out/bench_s100/runs/uvilar-fine/checkpoints/best.pt",
    "baseline": "out/bench_s100/runs/baseline-fine/checkpoints/best.pt",
}

CHILD_ORT = r"""
import sys
import numpy as np
import onnxruntime as ort
path, inputs, threads, spin = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
o = ort.SessionOptions(); o.intra_op_num_threads = threads
o.add_session_config_entry("session.intra_op.allow_spinning", spin)
s = ort.InferenceSession(path, sess_options=o, providers=["CPUExecutionProvider"])
feed = dict(np.load(inputs))
feed = {i.name: feed[i.name] for i in s.get_inputs()}
for _ in range(3):
    s.run(None, feed)
print([int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")][0] / 1024)
"""

CHILD_TORCH = r"""
import sys
import numpy as np
import torch
from uvilar.engine.checkpoint import model_from_checkpoint
ckpt, inputs, threads = sys.argv[1], sys.argv[2], int(sys.argv[3])
torch.set_num_threads(threads)
model, _ = model_from_checkpoint(ckpt)
batch = {k: torch.from_numpy(v) for k, v in np.load(inputs).items()}
with torch.no_grad():
    for _ in range(3):
        model.predict(model(batch))
print([int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")][0] / 1024)
"""


def peak_mb(code: str, *args: str) -> float:
    r = subprocess.run(
        [sys.executable, "-c", code, *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-2000:])
    return float(r.stdout.strip().splitlines()[-1])


def weights_mb(model: Any) -> float:
    return sum(t.numel() * t.element_size() for t in model.state_dict().values()) / 2**20


def synthetic_batches(meta: dict[str, Any], in_channels: int, n: int, seed: int = 0) -> list[dict[str, Any]]:
    from uvilar.deploy.export import synthetic_inputs

    return [
        synthetic_inputs(
            tuple(meta["image_size"]),
            meta["num_cameras"],
            meta["crop_px"],
            in_channels,
            meta["map_resolution_m"],
            batch=1,
            seed=seed + i,
        )
        for i in range(n)
    ]


def ort_profiles(
    paths: dict[str, Path], batch: dict[str, Any], threads: int, runs: int, prefix: Path
) -> dict[str, dict[str, list[tuple[str, float]]]]:
    """Per model (``paths``: label → ONNX file), the shares of the kernel time over ``runs`` profiled
    runs, largest first: ``ops`` by operator type, ``parts`` by the model part a node was traced in
    (its name's first component: backbone, view, map_encoder, reg, …; the INT8 scope is the first
    three), ``nodes``, and ``ms`` the kernel milliseconds per run. The models' runs are interleaved
    (one of each per round, who goes first alternating), so that on a shared CPU their kernel times
    compare."""
    from uvilar.deploy.runtime import OnnxModel

    models = {
        k: OnnxModel(p, threads=threads, profile_prefix=f"{prefix}-{i}") for i, (k, p) in enumerate(paths.items())
    }
    order = list(models)
    for r in range(runs + 1):  # the first round is the warm-up (left out below)
        for kind in order if r % 2 == 0 else order[::-1]:
            models[kind].run(batch)
    out = {}
    for kind, m in models.items():
        trace = Path(m.session.end_profiling())
        events = json.loads(trace.read_text())
        trace.unlink(missing_ok=True)
        by_op: dict[str, float] = defaultdict(float)
        by_part: dict[str, float] = defaultdict(float)
        by_node: dict[str, float] = defaultdict(float)
        first = min((e for e in events if e.get("name") == "model_run"), key=lambda e: float(e["ts"]))
        warm_end = float(first["ts"]) + float(first.get("dur", 0))
        for e in events:
            if float(e.get("ts", 0)) < warm_end:
                continue
            if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
                by_op[e.get("args", {}).get("op_name", "?")] += float(e.get("dur", 0))
                node = e["name"][: -len("_kernel_time")]
                part = node.split("/")[1] if node.startswith("/") else "(top level)"
                by_part[part] += float(e.get("dur", 0))
                by_node[f"{node.split('/')[-1]} ({part if node.startswith('/') else '-'})"] += float(e.get("dur", 0))

        def shares(d: dict[str, float]) -> list[tuple[str, float]]:
            total = sum(d.values()) or 1.0
            return sorted(((k, v / total) for k, v in d.items()), key=lambda kv: -kv[1])

        per_run_ms = sum(by_op.values()) / 1000 / runs
        out[kind] = {
            "ops": shares(by_op),
            "parts": shares(by_part),
            "nodes": shares(by_node),
            "ms": [("kernel", per_run_ms)],
        }
    return out


def accuracy(model: Any, dataset: Any, collate: Any) -> tuple[dict[str, float], list[dict[str, Any]]]:
    from uvilar.engine.infer import predict_dataset
    from uvilar.metrics import pose_errors, summarize

    rows = predict_dataset(model, dataset, collate, batch_size=4, quiet=True)
    err = pose_errors([r["pose_world"] for r in rows], [r["gt_pose_world"] for r in rows])
    s = summarize(err)
    return {k: s[f"{k}_mae"] for k in ("lateral_m", "longitudinal_m", "orientation_deg")}, rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--uvilar", default=MODELS["uvilar"])
    ap.add_argument("--baseline", default=MODELS["baseline"])
    ap.add_argument("--test", default="out/bench_s100/sets/bayreuth-fine-test", help="held-out sample set")
    ap.add_argument("--test-split", default="test")
    ap.add_argument(
        "--test-data-root",
        default="out/bench_accuracy/sets/bayreuth-fine-test",
        help="where the test set's images are (its subset's source)",
    )
    ap.add_argument("--calibration", default="out/bench_s100/sets/train-fine", help="INT8 calibration set")
    ap.add_argument("--calibration-split", default="train")
    ap.add_argument(
        "--calibration-data-root",
        default="out/bench_accuracy/sets",
        help="where the calibration set's images are (the merged set's sources)",
    )
    ap.add_argument("--calibration-frames", type=int, default=32)
    ap.add_argument("--calibration-method", default="minmax", help="minmax, percentile or entropy")
    ap.add_argument(
        "--int8-scope",
        default="uvilar=backbone,view,map_encoder;baseline=backbone,view,map_encoder",
        help="per model, the parts quantized to INT8 (MODEL=PART,PART;…)",
    )
    ap.add_argument("--threads", type=int, default=2, help="torch and onnxruntime intra-op threads")
    ap.add_argument("--repeat", type=int, default=15, help="interleaved timing rounds")
    ap.add_argument("--cams", default="1,6")
    ap.add_argument("--models", default="uvilar,baseline")
    ap.add_argument("--work", default="out/deploy", help="where the exports go")
    ap.add_argument("--out", default="benchmarks/results/deploy")
    ap.add_argument("--no-accuracy", action="store_true")
    ap.add_argument(
        "--repeats",
        default="",
        help="comma-separated results.json of repeat runs (--no-accuracy --json-only --out DIR) whose latency "
        "rows results.md lists too",
    )
    ap.add_argument(
        "--json-only",
        action="store_true",
        help="write results.json only (a repeat run: every .md under benchmarks/results is a docs page)",
    )
    ap.add_argument(
        "--profile-before",
        metavar="MODEL.onnx",
        help="also profile this U-ViLAR export (e.g. one made before a change) on the same frame",
    )
    ap.add_argument(
        "--gpu", metavar="OUT.json", help="the execution-provider rows (scripts/gpu-check.sh) into OUT.json"
    )
    ap.add_argument("--device", default="cpu", help="--gpu: PyTorch eager's device (cuda on the GPU machine)")
    args = ap.parse_args()
    if args.gpu:
        return provider_rows(args)

    import numpy as np
    import torch

    from uvilar.deploy.export import export_checkpoint, graph_inputs
    from uvilar.deploy.quantize import (
        FrameReader,
        int8_path,
        quantize_checkpoint_export,
        quantize_model,
    )
    from uvilar.deploy.runtime import OnnxModel
    from uvilar.engine.checkpoint import model_from_checkpoint
    from uvilar.engine.config import DataConfig
    from uvilar.engine.data import open_dataset

    torch.set_num_threads(args.threads)
    scopes = dict(item.split("=", 1) for item in args.int8_scope.split(";"))
    work, out = REPO / args.work, REPO / args.out
    work.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    crop_m = float(json.loads((REPO / args.test / "manifest.json").read_text())["crop_size_m"])
    ckpts = {"uvilar": args.uvilar, "baseline": args.baseline}
    results: dict[str, Any] = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "threads": args.threads,
            "torch": torch.__version__,
            "onnxruntime": __import__("onnxruntime").__version__,
            "load_start": os.getloadavg(),
        },
        "test": args.test,
        "calibration": args.calibration,
        "latency": [],
        "accuracy": {},
        "parity": {},
        "profile": {},
        "bev_cells": {},
        "int8": {},
    }
    for name in args.models.split(","):
        ckpt = ckpts[name] if ckpts[name].startswith("release:") else str(REPO / ckpts[name])
        model, ck = model_from_checkpoint(ckpt)
        test_root = str(REPO / args.test_data_root) if args.test_data_root else None
        dataset, collate = open_dataset(
            str(REPO / args.test), args.test_split, DataConfig.from_dict(ck.get("data_config")), data_root=test_root
        )
        for cams in (int(c) for c in args.cams.split(",")):
            fp32 = work / f"{name}-{cams}cam.onnx"
            t0 = time.perf_counter()
            if cams == 1:
                _, rep = export_checkpoint(
                    ckpt, fp32, data=str(REPO / args.test), split=args.test_split, data_root=test_root
                )
            else:
                _, rep = export_checkpoint(ckpt, fp32, num_cameras=cams, crop_m=crop_m)
            t_export = time.perf_counter() - t0
            results["bev_cells"][f"{name}-{cams}"] = rep["metadata"]["bev_cells"]
            meta = rep["metadata"] | {
                "num_cameras": cams,
                "crop_px": int(rep["metadata"]["crop_px"]),
                "map_resolution_m": float(rep["metadata"]["map_resolution_m"]),
            }
            t0 = time.perf_counter()
            if cams == 1:
                calib_root = str(REPO / args.calibration_data_root) if args.calibration_data_root else None
                int8, _ = quantize_checkpoint_export(
                    fp32,
                    str(REPO / args.calibration),
                    split=args.calibration_split,
                    frames=args.calibration_frames,
                    data_root=calib_root,
                    scope=scopes[name],
                    method=args.calibration_method,
                )
                results["int8"][name] = {"scope": scopes[name], "method": args.calibration_method}
                batch = collate([dataset[0]])
            else:
                calib = synthetic_batches(meta, int(model.config.in_channels or 0), args.calibration_frames, seed=100)
                int8, _ = quantize_model(
                    fp32,
                    int8_path(fp32),
                    FrameReader(iter(calib), OnnxModel(fp32).input_names),
                    scopes[name].split(","),
                    extra_metadata={"quantization": "int8 static, synthetic calibration"},
                    method=args.calibration_method,
                )
                batch = synthetic_batches(meta, int(model.config.in_channels or 0), 1)[0]
            t_quant = time.perf_counter() - t0
            print(f"{name} {cams} cam: exported in {t_export:.0f} s, quantized in {t_quant:.0f} s", flush=True)
            runtimes = {
                "eager": None,
                "ort-fp32": OnnxModel(fp32, threads=args.threads),
                "ort-int8": OnnxModel(int8, threads=args.threads),
                "ort-fp32-nospin": OnnxModel(fp32, threads=args.threads, spinning=False),
                "ort-int8-nospin": OnnxModel(int8, threads=args.threads, spinning=False),
            }
            args_t = graph_inputs(model, batch)

            def call(
                kind: str, model: Any = model, args_t: Any = args_t, runtimes: Any = runtimes, batch: Any = batch
            ) -> None:
                if kind == "eager":
                    with torch.no_grad():
                        model.export_forward(*args_t)
                else:
                    runtimes[kind].run(batch)

            for kind in runtimes:  # warm-up
                call(kind)
                call(kind)
            times: dict[str, list[float]] = {k: [] for k in runtimes}
            order = list(runtimes)
            for r in range(args.repeat):
                for kind in order[r % len(order) :] + order[: r % len(order)]:  # rotate who goes first
                    t0 = time.perf_counter()
                    call(kind)
                    times[kind].append(1000 * (time.perf_counter() - t0))
            inputs_npz = work / f"{name}-{cams}cam-inputs.npz"
            np.savez(inputs_npz, **{k: torch.as_tensor(batch[k]).numpy() for k in model.export_inputs})
            eager_ms = statistics.median(times["eager"])
            for kind in runtimes:
                med = statistics.median(times[kind])
                if kind == "eager":
                    mem = peak_mb(CHILD_TORCH, ckpt, str(inputs_npz), str(args.threads))
                    size = weights_mb(model)
                else:
                    path = fp32 if kind.startswith("ort-fp32") else int8
                    spin = "0" if kind.endswith("-nospin") else "1"
                    mem = peak_mb(CHILD_ORT, str(path), str(inputs_npz), str(args.threads), spin)
                    size = path.stat().st_size / 2**20
                row = {
                    "model": name,
                    "cameras": cams,
                    "runtime": kind,
                    "median_ms": med,
                    "min_ms": min(times[kind]),
                    "fps": 1000 / med,
                    "speedup": eager_ms / med,
                    "peak_rss_mb": mem,
                    "model_mb": size,
                }
                results["latency"].append(row)
                print(json.dumps(row), flush=True)
            if cams == 1 and not args.no_accuracy:
                acc, per = {}, {}
                acc["eager"], per["eager"] = accuracy(model, dataset, collate)
                acc["ort-fp32"], per["ort-fp32"] = accuracy(runtimes["ort-fp32"], dataset, collate)
                acc["ort-int8"], per["ort-int8"] = accuracy(runtimes["ort-int8"], dataset, collate)
                results["accuracy"][name] = acc
                a, b = per["ort-fp32"], per["eager"]
                dxy = max(
                    float(np.abs(np.subtract(x["pose_in_crop"][:2], y["pose_in_crop"][:2])).max())
                    for x, y in zip(a, b, strict=True)
                )
                dyaw = max(
                    math.degrees(abs(x["pose_in_crop"][2] - y["pose_in_crop"][2])) for x, y in zip(a, b, strict=True)
                )
                dsig = max(
                    float(np.max(np.abs(np.subtract(x["sigma"], y["sigma"])) / np.abs(y["sigma"])))
                    for x, y in zip(a, b, strict=True)
                )
                results["parity"][name] = {
                    "frames": len(a),
                    "max_xy_m": dxy,
                    "max_yaw_deg": dyaw,
                    "max_sigma_rel": dsig,
                }
                print(name, acc, results["parity"][name], flush=True)
                if name == "uvilar":
                    profiled = [("ort-fp32", fp32), ("ort-int8", int8)]
                    if args.profile_before:
                        profiled.insert(0, (f"before: {args.profile_before}", Path(args.profile_before)))
                    profs = ort_profiles(dict(profiled), batch, args.threads, 8, work / "profile")
                    for kind, prof in profs.items():
                        results["profile"][kind] = {k: v[:10] for k, v in prof.items()}
    results["machine"]["load_end"] = os.getloadavg()
    (out / "results.json").write_text(json.dumps(results, indent=1))
    if not args.json_only:
        (out / "results.md").write_text(markdown(results, args))
    print(f"written: {out / 'results.md'}")
    return 0


def provider_rows(args: argparse.Namespace) -> int:
    """``--gpu``: eager on ``--device`` vs onnxruntime's CUDA / TensorRT providers (see the module docstring)."""
    import tempfile

    import onnxruntime as ort
    import torch

    from uvilar.deploy.export import export_checkpoint, graph_inputs, synthetic_inputs
    from uvilar.deploy.quantize import FrameReader, int8_path, quantize_model
    from uvilar.deploy.runtime import OnnxModel
    from uvilar.engine.checkpoint import model_from_checkpoint, save_checkpoint
    from uvilar.engine.config import load_run_config
    from uvilar.engine.train import fill_from_data
    from uvilar.model.registry import build_model
    from uvilar.sim.synthetic import CLASS_NAMES, SyntheticLocalizationDataset

    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    have = ort.get_available_providers()
    rows: list[dict[str, Any]] = []
    crop_m = 80.0
    with tempfile.TemporaryDirectory() as tmp:
        for name, config in (("uvilar", "configs/demo/uvilar.yaml"), ("baseline", "configs/demo/baseline.yaml")):
            if name not in args.models.split(","):
                continue
            run = load_run_config(str(REPO / config))
            res = run.data.map_resolution_m or 0.5
            ds = SyntheticLocalizationDataset(
                num_samples=1, image_hw=tuple(run.data.image_size), crop_size_m=crop_m, map_resolution_m=res
            )
            torch.manual_seed(0)
            model = build_model(run.model_name, fill_from_data(run.model_name, run.model_config, ds[0]))
            ckpt = Path(tmp) / f"{name}.pt"
            save_checkpoint(
                ckpt,
                {
                    "model_name": run.model_name,
                    "model_config": model.config.to_dict(),
                    "data_config": run.data.to_dict(),
                    "state_dict": model.state_dict(),
                    "step": 0,
                    "class_names": list(CLASS_NAMES),
                },
            )
            eager, _ = model_from_checkpoint(ckpt, args.device)
            for cams in (int(c) for c in args.cams.split(",")):
                fp32 = Path(tmp) / f"{name}-{cams}.onnx"
                export_checkpoint(ckpt, fp32, num_cameras=cams, crop_m=crop_m)
                shape = (tuple(run.data.image_size), cams, round(crop_m / res), len(CLASS_NAMES), res)
                calib = [synthetic_inputs(*shape, batch=1, seed=100 + i) for i in range(8)]  # type: ignore[arg-type]
                int8, _ = quantize_model(fp32, int8_path(fp32), FrameReader(iter(calib), OnnxModel(fp32).input_names))
                batch = synthetic_inputs(*shape, batch=1)  # type: ignore[arg-type]
                args_t = tuple(t.to(dev) for t in graph_inputs(eager, batch))
                cases: dict[str, Any] = {f"eager-{dev.type}": None}
                wanted = [
                    ("ort-cuda-fp32", "CUDAExecutionProvider", fp32),
                    ("ort-tensorrt-fp32", "TensorrtExecutionProvider", fp32),
                    ("ort-tensorrt-int8", "TensorrtExecutionProvider", int8),
                ]
                for label, provider, path in wanted:
                    if provider not in have:
                        rows.append(
                            {
                                "model": name,
                                "cameras": cams,
                                "runtime": label,
                                "error": f"{provider} not in this onnxruntime ({', '.join(have)})",
                            }
                        )
                        continue
                    try:
                        cases[label] = OnnxModel(path, providers=[provider, "CPUExecutionProvider"])
                    except Exception as e:  # a provider that does not start (no TensorRT libraries)
                        rows.append({"model": name, "cameras": cams, "runtime": label, "error": str(e)[:300]})
                if len(cases) == 1:  # no GPU provider: the CPU one, so that the rows say what this machine does
                    cases["ort-cpu-fp32"] = OnnxModel(fp32, threads=args.threads)
                    cases["ort-cpu-int8"] = OnnxModel(int8, threads=args.threads)

                def call(
                    kind: str, cases: Any = cases, args_t: Any = args_t, batch: Any = batch, eager: Any = eager
                ) -> None:
                    if cases[kind] is None:
                        with torch.no_grad():
                            eager.export_forward(*args_t)
                        if dev.type == "cuda":
                            torch.cuda.synchronize()
                    else:
                        cases[kind].run(batch)

                times: dict[str, list[float]] = {k: [] for k in cases}
                for kind in cases:
                    for _ in range(3):
                        call(kind)
                order = list(cases)
                for r in range(args.repeat):
                    for kind in order[r % len(order) :] + order[: r % len(order)]:
                        t0 = time.perf_counter()
                        call(kind)
                        times[kind].append(1000 * (time.perf_counter() - t0))
                base = statistics.median(times[order[0]])
                for kind in order:
                    med = statistics.median(times[kind])
                    rows.append(
                        {
                            "model": name,
                            "cameras": cams,
                            "runtime": kind,
                            "median_ms": med,
                            "fps": 1000 / med,
                            "speedup": base / med,
                            "providers": cases[kind].providers if cases[kind] else [],
                        }
                    )
                    print(json.dumps(rows[-1]), flush=True)
    Path(args.gpu).write_text(json.dumps({"available_providers": have, "rows": rows}, indent=1))
    return 0


def fmt_load(load: Any) -> str:
    return " / ".join(f"{x:.1f}" for x in load) if load else "?"


def markdown(res: dict[str, Any], args: argparse.Namespace) -> str:
    m = res["machine"]
    lines = [
        "# Deployment benchmark (benchmarks/bench_deploy.py)",
        "",
        f"CPU: {m['cpu']}, {m['cores']} cores (shared with other work), {m['threads']} intra-op threads for torch "
        f"and onnxruntime; torch {m['torch']}, onnxruntime {m['onnxruntime']}. Batch 1; the runtimes timed "
        f"interleaved in one process ({args.repeat} rounds): compare the ratios, not the absolute times. "
        f"Load average (1, 5, 15 min) {fmt_load(m.get('load_start'))} at the start, {fmt_load(m.get('load_end'))} "
        "at the end. `-nospin`: onnxruntime's intra-op threads do not busy-wait between kernels "
        "(`session.intra_op.allow_spinning = 0`).",
        "",
        "| model | cameras | runtime | median ms/frame | min ms | FPS | × eager FPS | peak RSS MB | model MB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["latency"]:
        lines.append(
            f"| {r['model']} | {r['cameras']} | {r['runtime']} | {r['median_ms']:.1f} | {r['min_ms']:.1f} | "
            f"{r['fps']:.2f} | {r['speedup']:.2f} | {r['peak_rss_mb']:.0f} | {r['model_mb']:.1f} |"
        )
    lines += [
        "",
        "Peak RSS: each runtime alone in a fresh process (the onnxruntime one without torch). "
        "Model MB: eager = the weights, onnx = the file.",
        "",
    ]
    for rep_path in [p for p in getattr(args, "repeats", "").split(",") if p]:
        rep = json.loads((REPO / rep_path).read_text())
        rm = rep["machine"]
        lines += [
            f"Repeat ({rep_path}): {rm['threads']} intra-op thread(s), load average {fmt_load(rm.get('load_start'))} "
            f"at the start, {fmt_load(rm.get('load_end'))} at the end.",
            "",
            "| model | cameras | runtime | median ms/frame | min ms | FPS | × eager FPS |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in rep["latency"]:
            lines.append(
                f"| {r['model']} | {r['cameras']} | {r['runtime']} | {r['median_ms']:.1f} | {r['min_ms']:.1f} | "
                f"{r['fps']:.2f} | {r['speedup']:.2f} |"
            )
        lines.append("")
    for key, cells in res.get("bev_cells", {}).items():
        if cells.get("mode") == "cameras":
            lines.append(
                f"- {key} cam(s): the graph matches {cells['kept']} of {cells['of']} BEV cells (seen by the cameras of "
                f"{cells['frames']} frame(s), +{cells['margin_cells']} cell margin)"
            )
    for name, q in res.get("int8", {}).items():
        lines.append(f"- {name} INT8: {q['scope']} quantized, {q['method']} calibration")
    lines.append("")
    if res["accuracy"]:
        lines += [
            f"## Accuracy on the held-out frames ({res['test']}, 1 camera)",
            "",
            "| model | runtime | lateral MAE m | longitudinal MAE m | orientation MAE ° | Δ vs ort-fp32 |",
            "|---|---|---|---|---|---|",
        ]
        for name, acc in res["accuracy"].items():
            ref = acc["ort-fp32"]
            for kind, a in acc.items():
                rel = " / ".join(f"{100 * (a[k] / ref[k] - 1):+.1f} %" for k in a)
                lines.append(
                    f"| {name} | {kind} | {a['lateral_m']:.3f} | {a['longitudinal_m']:.3f} | "
                    f"{a['orientation_deg']:.3f} | {rel} |"
                )
        lines += [
            "",
            "## Parity, onnxruntime fp32 vs PyTorch eager (every held-out frame)",
            "",
            "| model | frames | max Δ x,y m | max Δ yaw ° | max Δσ relative |",
            "|---|---|---|---|---|",
        ]
        for name, p in res["parity"].items():
            lines.append(
                f"| {name} | {p['frames']} | {p['max_xy_m']:.2e} | {p['max_yaw_deg']:.2e} | {p['max_sigma_rel']:.2e} |"
            )
    if res["profile"]:
        lines += ["", "## Where onnxruntime spends the time (U-ViLAR, 1 camera; share of kernel time)", ""]
        for kind, prof in res["profile"].items():
            ms = dict(prof.get("ms", [])).get("kernel")
            lines.append(f"- **{kind}**" + (f" ({ms:.0f} ms of kernel time per run)" if ms else ""))
            lines.append("  - by operator: " + ", ".join(f"{op} {100 * s:.0f} %" for op, s in prof["ops"][:8]))
            lines.append("  - by model part: " + ", ".join(f"{p} {100 * s:.0f} %" for p, s in prof["parts"][:6]))
            if "nodes" in prof:
                lines.append("  - top nodes: " + ", ".join(f"{n} {100 * s:.0f} %" for n, s in prof["nodes"][:6]))
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
