#!/usr/bin/env bash
# The main job on the bundled default data: build the Monaco tile cache and render previews.
# Outputs go to ./out (override with OUT=...).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${OUT:-out}
DATA=${DATA:-../shared/data}
mkdir -p "$OUT"
uv() { .venv/bin/uvilar "$@"; }
uv maps build "$DATA/osm/monaco-2016.osm.pbf" --out "$OUT/monaco.zarr" --workers 2
uv maps info "$OUT/monaco.zarr"
uv maps render "$OUT/monaco.zarr" --out "$OUT/monaco.png"
uv maps render "$OUT/monaco.zarr" --center-lonlat 7.4246,43.7384 --size 400 --out "$OUT/monaco-centre.png"
echo "demo outputs: $OUT/monaco.zarr, $OUT/monaco.png, $OUT/monaco-centre.png"
