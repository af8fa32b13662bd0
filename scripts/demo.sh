#!/usr/bin/env bash
# The main job on the bundled default data (Monaco, OSM 2016), start to finish on a CPU:
#   1. build the Monaco tile cache and render previews
#   2. simulate drives through Monaco with a KITTI-like front camera (training + held-out drives)
#   3. train U-ViLAR and the template-matching baseline with the same small budget
#   4. evaluate both on the held-out drives, track them in closed loop (EKF + odometry) and write a
#      Markdown report with figures
# Outputs go to ./out (override with OUT=...). Rerunning reuses what is there (the store, the
# sample set, finished runs); RETRAIN=1 trains both models again from scratch.
# Measured: 8 min 34 s from a fresh clone on the 2-core CPU machine, idle, setup included (demo clock 479 s; STEPS=120, 80 m crops, 2 loader workers, with tracking); far longer when shared.
# Budget knobs: STEPS (training steps per model, default 120), DRIVES (default 12), FRAMES (per drive, default 16).
# Input: the Monaco OSM extract DATA/osm/monaco-2016.osm.pbf, with DATA from --data-root DIR, else the DATA
# environment variable, else ../shared/data beside the repository. The camera rig's calibration ships with uvilar.
set -euo pipefail
DATA=${DATA:-}
while [ $# -gt 0 ]; do
  case "$1" in
    --data-root) DATA=${2:?--data-root needs a folder}; shift 2 ;;
    --data-root=*) DATA=${1#--data-root=}; shift ;;
    *) echo "demo.sh: unknown argument '$1'; usage: bash scripts/demo.sh [--data-root DIR]" >&2; exit 2 ;;
  esac
done
# a folder given by the caller is relative to the caller's directory; the default to the repository
if [ -n "$DATA" ] && [ -d "$DATA" ]; then DATA=$(cd "$DATA" && pwd); fi
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data}
MONACO="$DATA/osm/monaco-2016.osm.pbf"
if [ ! -f "$MONACO" ]; then
  echo "demo.sh: the Monaco extract $MONACO is missing; pass --data-root DIR (or DATA=DIR) for a folder" \
    "holding osm/monaco-2016.osm.pbf (the repository's ../shared/data)" >&2
  exit 1
fi
bash scripts/setup.sh
OUT=${OUT:-out}
STEPS=${STEPS:-120}
DRIVES=${DRIVES:-12}
FRAMES=${FRAMES:-16}
SEED=${SEED:-0}
mkdir -p "$OUT"
start=$(date +%s)
uv() { .venv/bin/uvilar "$@"; }
stamp() { echo "[demo $(( $(date +%s) - start )) s] $*"; }

stamp "1/4 tile store"
uv maps build "$MONACO" --out "$OUT/monaco.zarr" --workers 2
uv maps info "$OUT/monaco.zarr"
uv maps render "$OUT/monaco.zarr" --out "$OUT/monaco.png"
uv maps render "$OUT/monaco.zarr" --center-lonlat 7.4246,43.7384 --size 400 --out "$OUT/monaco-centre.png"

SET="$OUT/sim-monaco"
stamp "2/4 simulate $DRIVES drives x $FRAMES frames"
if [ ! -f "$SET/manifest.json" ]; then
  uv datasets simulate --store "$OUT/monaco.zarr" --out "$SET" --drives "$DRIVES" --frames-per-drive "$FRAMES" \
    --rig kitti --noise fine --crop-size-m 80 --split-fractions train=0.75,test=0.25 --seed "$SEED" \
    --workers 2
fi
uv datasets info "$SET" --plot "$OUT/sim-monaco.png"

for model in uvilar baseline; do
  run="$OUT/runs/$model"
  if [ "${RETRAIN:-0}" = "1" ]; then rm -rf "$run"; fi
  stamp "3/4 train $model ($STEPS steps, configs/demo/$model.yaml)"
  # rerunning resumes from RUN/checkpoints/last.pt, so a finished run is reused as it is
  uv train --data "$SET" --config "configs/demo/$model.yaml" --out "$run" --max-steps "$STEPS" --no-val
  stamp "4/4 evaluate $model"
  uv evaluate --checkpoint "$run/checkpoints/last.pt" --data "$SET" --split test --out "$OUT/eval/$model" --force -q
  # the held-out drives in closed loop: odometry + the model's pose and σ in an EKF
  uv track --checkpoint "$run/checkpoints/last.pt" --data "$SET" --split test --out "$OUT/track/$model" \
    --mode sigma --figures 1 --force -q > /dev/null
done

uv demo --set "$SET" --pred "U-ViLAR=$OUT/eval/uvilar" --pred "baseline=$OUT/eval/baseline" \
  --track "U-ViLAR + EKF=$OUT/track/uvilar" --track "baseline + EKF=$OUT/track/baseline" \
  --out "$OUT/report" --title "U-ViLAR demo: simulated drives through Monaco" \
  --note "Both models: configs/demo/*.yaml, $STEPS training steps each, trained by scripts/demo.sh on a CPU." \
  --note "Total demo time: $(( $(date +%s) - start )) s." > /dev/null
stamp "done"
echo "demo report: $OUT/report/report.md (figures beside it); previews: $OUT/monaco.png, $OUT/monaco-centre.png"
