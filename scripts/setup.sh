#!/usr/bin/env bash
# Create .venv and install uvilar into it (editable). Usage: scripts/setup.sh [--test]
#   (no flag)  the core: what `bash scripts/demo.sh` needs (OSM maps, the simulator, train / evaluate / track)
#   --test     also every optional feature the test suite exercises (extras `all`: nuscenes, dask, remote,
#              tensorboard, av2; then `onnx`: export / onnxruntime, `vector`: GeoPackage / Shapefile maps,
#              `lanelet2`: Lanelet2 validation) and the test tools (extra `test`: pytest, ruff, mypy)
# Safe to rerun: an existing .venv is reused and only what is missing is installed.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
# torch first, pinned: 2.13.0 is the CPU wheel on these machines; an unpinned torch would
# pull a multi-GB CUDA build. The project's range admits it, so pip keeps it afterwards.
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  .venv/bin/pip install --quiet --disable-pip-version-check "torch==2.13.0"
fi
extras=""
if [ "${1:-}" = "--test" ]; then extras="[all,test]"; fi
constraints=()
if [ "${1:-}" = "--test" ]; then constraints=(--constraint scripts/test-constraints.txt); fi
.venv/bin/pip install --quiet --disable-pip-version-check -e ".${extras}" ${constraints[@]+"${constraints[@]}"}
if [ "${1:-}" = "--test" ]; then
  # the deployment tests' extra (uvilar export, onnxruntime), the documentation site's (mkdocs) and the map
  # formats' (pyogrio, lanelet2), on the numpy the extras above resolved (nuscenes-devkit pins numpy<2, which a
  # second resolution would not know of)
  .venv/bin/pip install --quiet --disable-pip-version-check -e ".[onnx,docs,vector,lanelet2]" ${constraints[@]+"${constraints[@]}"} \
    --constraint <(.venv/bin/pip freeze --disable-pip-version-check | grep -i '^numpy==')
fi
