"""The picture at the top of the README and of the docs: one frame, its BEV and the prediction on the map.

Three panels of one held-out frame: the camera image; the bird's-eye view U-ViLAR predicts from it
(its road-structure head, the map classes in the visual BEV grid, heading up, the car at the bottom
centre); and the map crop around the GNSS prior (heading up) with the prior, the ground truth and
the prediction. Of the first ``--frames`` frames it draws the one whose prediction improves most on
its prior, counting a map with more classes in view as better (the picture shows what the model
does where there is something to see, and its title gives the frame's errors).

    .venv/bin/python scripts/readme_figure.py                       # the defaults below
    .venv/bin/python scripts/readme_figure.py --checkpoint release:uvilar-demo --set SET --split test

Defaults: the accuracy benchmark's `fine` U-ViLAR run and its held-out Bayreuth set
(`benchmarks/bench_accuracy.py`, under out/bench_accuracy/). Writes docs/assets/readme-figure.png
(about 100 KB; the README and docs/index.md show it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CHECKPOINT = REPO / "out" / "bench_accuracy" / "runs" / "uvilar-fine" / "checkpoints" / "best.pt"
DEFAULT_SET = REPO / "out" / "bench_accuracy" / "sets" / "bayreuth-fine-test"
DEFAULT_OUT = REPO / "docs" / "assets" / "readme-figure.png"
ZOOM_PX = 40  # the map panel shows about this many pixels of the crop's centre


def _position_error_m(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


def _arrow(ax: Any, pose: NDArray[np.float64], size_px: int, res_m: float, colour: str, label: str) -> None:
    from uvilar.maps.grid import vehicle_to_crop_pixel

    i, j = vehicle_to_crop_pixel(pose[0], pose[1], size_px, res_m)
    length = 0.12 * size_px  # heading: +x_vehicle points to −row, +y_vehicle to −column
    ax.arrow(
        float(j),
        float(i),
        float(-np.sin(pose[2]) * length),
        float(-np.cos(pose[2]) * length),
        color=colour,
        width=0.008 * size_px,
        label=label,
        length_includes_head=True,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="a .pt or release:NAME (U-ViLAR)")
    p.add_argument("--set", default=str(DEFAULT_SET), help="a sample set with ground truth")
    p.add_argument("--split", default="test")
    p.add_argument("--frames", type=int, default=48, help="how many of the split's first frames to consider")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args(argv)

    import torch
    from PIL import Image

    import uvilar
    from uvilar.datasets.samples import read_sample_set
    from uvilar.engine.viz import map_rgb
    from uvilar.figures import new_figure, save_figure

    torch.set_num_threads(1)
    model = uvilar.load_model(args.checkpoint)
    data = uvilar.open_dataset(args.set, args.split, model)
    samples = {s.frame.frame_id: s for s in read_sample_set(args.set).samples}
    best: tuple[float, dict[str, Any]] | None = None
    with torch.no_grad():
        for index in range(min(args.frames, len(data))):
            batch = data.collate([data[index]])
            out = model.model(batch)
            pred = model.model.predict(out)
            gt = batch["gt_pose_in_crop"][0].double().numpy()
            pose = pred.pose_in_crop[0].double().numpy()
            gain = _position_error_m(np.zeros(3), gt) - _position_error_m(pose, gt)
            classes = int((batch["map"][0].float().mean(dim=(1, 2)) > 0.02 * float(batch["map"].max())).sum())
            score = gain + 0.25 * classes
            if best is None or score > best[0]:
                best = (score, {"batch": batch, "out": out, "gt": gt, "pred": pose})
    if best is None:
        print(f"readme_figure: split {args.split!r} of {args.set} has no frames", file=sys.stderr)
        return 1
    f = best[1]
    batch, out = f["batch"], f["out"]
    frame_id = batch["frame_id"][0]
    sample = samples[frame_id]
    root = read_sample_set(args.set).data_root
    image_path = Path(sample.frame.cameras[0].image_path)
    image = np.asarray(Image.open(image_path if image_path.is_absolute() else Path(root or args.set) / image_path))

    crop = batch["map"][0].float().numpy() / (255.0 if batch["map"].dtype == torch.uint8 else 1.0)
    res = float(batch["map_resolution_m"][0])
    size = crop.shape[-1]
    bev = out["road_structure"][0].float().numpy()
    visible = out["visible"][0].float().numpy() > 0.5
    bev_rgb = map_rgb(bev)
    bev_rgb[~visible] = 0.85  # outside the camera's view: grey

    fig = new_figure(figsize=(11.0, 3.3))
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [2.2, 1.0, 1.0]})
    axes[0].imshow(image)
    axes[0].set_title("camera image (simulated drive, held-out city)", fontsize=9)
    axes[1].imshow(bev_rgb, extent=(-16, 16, 0, 32))
    axes[1].plot([0], [0.6], marker="^", color="black", ms=8)
    axes[1].set_title("predicted BEV (32 m, heading up)", fontsize=9)
    zoom = max(1, size // ZOOM_PX)  # the centre of the crop: the poses differ by metres
    keep = size // zoom
    lo = (size - keep) // 2
    axes[2].imshow(map_rgb(crop[:, lo : lo + keep, lo : lo + keep]))
    shift = np.array([0.0, 0.0, 0.0])
    for pose, colour, label in (
        (shift, "black", "GNSS prior"),
        (f["gt"], "tab:green", "ground truth"),
        (f["pred"], "tab:red", "U-ViLAR"),
    ):
        _arrow(axes[2], pose, keep, res, colour, label)
    axes[2].legend(loc="lower right", fontsize=7)
    prior_err, pred_err = _position_error_m(np.zeros(3), f["gt"]), _position_error_m(f["pred"], f["gt"])
    axes[2].set_title(f"map {keep * res:.0f} m: prior {prior_err:.1f} m, U-ViLAR {pred_err:.1f} m off", fontsize=9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, args.out, dpi=90)
    print(
        f"{args.out}: frame {frame_id} ({args.set}, {args.checkpoint}), "
        f"position error {prior_err:.2f} m (prior) → {pred_err:.2f} m, {args.out.stat().st_size // 1024} KB"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
