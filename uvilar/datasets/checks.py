"""Checks of what a sample set is made from, run at ``prepare`` / ``simulate`` time, before any work.

Numbers given on the command line must be finite (and positive where they must be): a NaN
would otherwise be written into a set, or fail with a traceback deep in the writer. Cameras
need finite pinhole intrinsics with fx, fy > 0 and a finite rigid mount. Images must decode:
each is decoded once (at 1/8 scale where the codec allows, which JPEG decodes cheaply), so a
zero-byte, text or foreign file is found now, not at train time. Frames that fail the camera or
image check are skipped and counted (reasons ``invalid_camera``, ``unreadable_image``), as
frames with a missing image are: one bad row of a large table does not stop the others.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from uvilar.datasets.frames import Camera, pose_problem
from uvilar.errors import UvilarError
from uvilar.io import read_image, short

# the smallest image side (px) a camera image may have: below it no feature survives the backbone
# (a 1×1 or 4×4 file is a placeholder or a damaged export), so the frame is skipped and counted
MIN_IMAGE_SIDE_PX = 16


def check_number(flag: str, value: float, *, minimum: float | None = 0.0, inclusive: bool = False) -> float:
    """``value`` as a float when finite and above ``minimum`` (≥ with ``inclusive``); else a
    UvilarError naming ``flag``, the value and the range. ``minimum`` None: any finite number."""
    v = float(value)
    if not math.isfinite(v):
        raise UvilarError(f"{flag} must be a finite number, got {value}")
    if minimum is not None and (v < minimum if inclusive else v <= minimum):
        raise UvilarError(f"{flag} must be {'≥' if inclusive else '>'} {minimum:g}, got {value}")
    return v


def camera_problem(camera: Camera) -> str | None:
    """Why a camera cannot be used (``None`` when it can): its intrinsics, mount or size."""
    k = camera.intrinsics
    if not np.all(np.isfinite(k)):
        return f"camera {camera.name!r}: intrinsics are not finite: {k.tolist()}"
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        return f"camera {camera.name!r}: fx and fy must be > 0, got fx={k[0, 0]:g}, fy={k[1, 1]:g}"
    if not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[1, 0] != 0:
        return f"camera {camera.name!r}: intrinsics are not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
    mount = pose_problem(camera.cam_to_vehicle)
    if mount is not None:
        return f"camera {camera.name!r}: mount (cam_to_vehicle) is not a rigid transform: {mount}"
    if camera.width_px <= 0 or camera.height_px <= 0:
        return f"camera {camera.name!r}: image size must be > 0, got {camera.width_px}×{camera.height_px} px"
    if camera.timestamp_s is not None and not math.isfinite(camera.timestamp_s):
        return f"camera {camera.name!r}: timestamp_s is not finite ({camera.timestamp_s})"
    return None


def image_problem(path: str | Path) -> str | None:
    """Why an image file cannot be used (``None`` when it can): not a regular file, larger than an
    image may be, empty, not decodable, or smaller than :data:`MIN_IMAGE_SIDE_PX` on a side. The
    bytes are read by uvilar and decoded from memory (any path works)."""
    import cv2  # here, not at module level: the CLI's parser imports this module through the dataset adapters

    p = Path(path)
    try:
        img = read_image(p, cv2.IMREAD_REDUCED_GRAYSCALE_8)  # None for a few-pixel image, too
        if img is None or min(img.shape[:2]) * 8 < 2 * MIN_IMAGE_SIDE_PX:  # small at 1/8: its true size decides
            full = read_image(p, cv2.IMREAD_GRAYSCALE)
            if full is None:
                return (
                    f"{short(p)} is empty (0 bytes)"
                    if p.stat().st_size == 0
                    else f"{short(p)} is not an image OpenCV can decode"
                )
            h, w = (0, 0) if full is None else full.shape[:2]
            if min(h, w) < MIN_IMAGE_SIDE_PX:
                return f"{short(p)} is {w}×{h} px, smaller than the {MIN_IMAGE_SIDE_PX} px a side an image needs"
    except UvilarError as e:
        return short(e)
    except OSError as e:
        return f"{short(p)} cannot be read ({e.strerror})"
    return None


def image_problems(paths: Sequence[str | Path], workers: int = 4, quiet: bool = True) -> list[str | None]:
    """:func:`image_problem` of each path, decoded in ``workers`` threads (cv2 releases the GIL;
    a 1600×900 JPEG takes ≈ 2.5 ms at 1/8 scale), with a progress bar unless ``quiet``."""
    bar = tqdm(total=len(paths), desc="check images", unit="image", disable=quiet or not paths)
    try:
        if len(paths) < 2 * workers:
            out = []
            for p in paths:
                out.append(image_problem(p))
                bar.update()
            return out
        with ThreadPoolExecutor(workers) as pool:
            results = []
            for r in pool.map(image_problem, paths):
                results.append(r)
                bar.update()
            return results
    finally:
        bar.close()
