#!/usr/bin/env bash
# The main job on the bundled default data (Monaco, OSM 2016), start to finish on a CPU:
#   1. build the Monaco tile cache and render previews
#   2. simulate drives through Monaco with a KITTI-like front camera (training + held-out drives)
#   3. train U-ViLAR and the template-matching baseline briefly from scratch (training works)
#   4. evaluate the released weights (uvilar/weights/, `uvilar release list`: trained by
#      scripts/train_release.sh on other drives) and the brief runs on the held-out drives, track the
#      released models in closed loop (EKF + odometry) and write a Markdown report with figures
# Outputs go to ./out (override with OUT=...). Rerunning reuses what is there (the store, the
# sample set, finished runs); RETRAIN=1 trains both models again from scratch.
# Variants: --quick (fewer drives, 20 steps; about 4 min) and --full (more drives, 300 steps from scratch;
# about 25 min); the default: 331 s of demo clock, 5 min 37 s in all, on an idle 2-core CPU (setup done).
# Budget knobs: STEPS (from-scratch training steps per model, default 40), DRIVES (default 16, half held
# out), FRAMES (per drive, default 16).
# Input: the Monaco OSM extract DATA/osm/monaco-2016.osm.pbf, with DATA from --data-root DIR, else the DATA
# environment variable, else ../shared/data beside the repository. The camera rig's calibration ships with uvilar.
set -euo pipefail
DATA=${DATA:-}
VARIANT=default
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) VARIANT=quick; shift ;;
    --full) VARIANT=full; shift ;;
    --data-root) DATA=${2:?--data-root needs a folder}; shift 2 ;;
    --data-root=*) DATA=${1#--data-root=}; shift ;;
    *) echo "demo.sh: unknown argument '$1'; usage: bash scripts/demo.sh [--quick|--full] [--data-root DIR]" >&2; exit 2 ;;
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
case $VARIANT in
  quick) STEPS=${STEPS:-20}; DRIVES=${DRIVES:-8} ;;
  full) STEPS=${STEPS:-300}; DRIVES=${DRIVES:-32} ;;
  *) STEPS=${STEPS:-40}; DRIVES=${DRIVES:-16} ;;
esac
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
    --rig kitti --noise fine --crop-size-m 80 --split-fractions train=0.5,test=0.5 --seed "$SEED" \
    --workers 2
fi
uv datasets info "$SET" --plot "$OUT/sim-monaco.png"

for model in uvilar baseline; do
  run="$OUT/runs/$model"
  if [ "${RETRAIN:-0}" = "1" ]; then rm -rf "$run"; fi
  stamp "3/4 train $model from scratch ($STEPS steps, configs/demo/$model.yaml)"
  # rerunning resumes from RUN/checkpoints/last.pt, so a finished run is reused as it is
  uv train --data "$SET" --config "configs/demo/$model.yaml" --out "$run" --max-steps "$STEPS" --no-val
  uv evaluate --checkpoint "$run/checkpoints/last.pt" --data "$SET" --split test --out "$OUT/eval/$model-scratch" \
    --force -q
done

uv release verify
for model in uvilar baseline; do
  stamp "4/4 evaluate and track release:$model-demo"
  uv evaluate --checkpoint "release:$model-demo" --data "$SET" --split test --out "$OUT/eval/$model" --force -q
  # the held-out drives in closed loop: odometry + the model's pose and σ in an EKF
  uv track --checkpoint "release:$model-demo" --data "$SET" --split test --out "$OUT/track/$model" \
    --mode sigma --figures 1 --force -q > /dev/null
done

rsteps=$(.venv/bin/python -c "from uvilar.release import read_index; print(read_index()['uvilar-demo'].entry['recipe']['steps'])")
uv demo --set "$SET" --pred "U-ViLAR (released)=$OUT/eval/uvilar" --pred "baseline (released)=$OUT/eval/baseline" \
  --pred "U-ViLAR ($STEPS steps here)=$OUT/eval/uvilar-scratch" \
  --pred "baseline ($STEPS steps here)=$OUT/eval/baseline-scratch" \
  --track "U-ViLAR (released) + EKF=$OUT/track/uvilar" --track "baseline (released) + EKF=$OUT/track/baseline" \
  --out "$OUT/report" --title "U-ViLAR demo: simulated drives through Monaco" \
  --note "Released weights (\`uvilar release list\`, model cards in uvilar/weights/): configs/demo/*.yaml, $rsteps \
training steps each on 1152 frames simulated over Monaco, Berlin and Liechtenstein (scripts/train_release.sh); the \
held-out Monaco drives below are other drives (seed $SEED) than the release's Monaco training drives (seed 100), \
over the same city's streets. Trained here: the same configs from scratch for $STEPS \
steps on this set's training drives, to show that training works." \
  --metrics-note "Lower MAE and higher recall are better. The released models had the same data and budget \
($rsteps steps, batch 4), so their columns compare the two methods; the two '$STEPS steps here' columns show \
models early in training, not the methods; 'prior (input)' is the noisy GNSS pose every model starts from." \
  --note "Total demo time: $(( $(date +%s) - start )) s." > /dev/null
stamp "done"
echo "demo report: $OUT/report/report.md (figures beside it); previews: $OUT/monaco.png, $OUT/monaco-centre.png"
