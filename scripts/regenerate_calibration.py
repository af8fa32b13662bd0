#!/usr/bin/env python
"""Rewrite the packaged camera calibration (``uvilar/sim/calibration/*.json``) from the original files.

    .venv/bin/python scripts/regenerate_calibration.py ../shared/data   # the folder with kitti/ and nuscenes/

A maintainer's step (the packaged files are committed); users point ``uvilar datasets simulate
--calib-root DIR`` at their own files instead.
"""

from __future__ import annotations

import argparse
import sys

from uvilar.errors import UvilarError
from uvilar.sim.rigs import write_packaged_calibration


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", help="the folder with kitti/ and nuscenes/ (their original calibration files)")
    p.add_argument("--out", help="write there instead of the package's calibration folder")
    args = p.parse_args(argv)
    try:
        for path in write_packaged_calibration(args.data, args.out):
            print(f"wrote {path}")
    except UvilarError as e:
        print(f"regenerate_calibration: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
