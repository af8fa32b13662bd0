#!/usr/bin/env bash
# The recipe of the released weights (uvilar/weights/, `uvilar release list`): U-ViLAR and the
# template-matching baseline trained the same way, then packed with their model cards.
#   1. data: the accuracy benchmark's `fine` setting (benchmarks/bench_accuracy.py --data-only): 48 drives
#      x 8 frames simulated in each of Monaco, Berlin and Liechtenstein (KITTI-like front camera, `fine`
#      priors of +-2 m / +-2 deg, 80 m crops), and 24 held-out drives x 8 frames in north Bayreuth
#   2. train: configs/demo/uvilar.yaml and configs/demo/baseline.yaml, STEPS steps each at batch 4,
#      seed 0, no validation (the last step is released); both at once, one core each
#   3. pack: model-only checkpoints, their held-out figures on Bayreuth and on the fixed check subset
#      (uvilar.release.CHECK_SUBSET), the cards and uvilar/weights/index.json
# Budget: STEPS=400 (default); the released pair took about 80 min on the 2-core CPU while it was shared with
# other work (see the cards for the measured training time).
# Resumable: rerunning continues the runs from OUT/runs/*/checkpoints/last.pt and reuses the data.
# Knobs: DATA (folder holding osm/, default ../shared/data), BENCH (the data cache, default
# out/bench_accuracy), OUT (runs, default out/release), STEPS, RELEASE (its name).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data}
BENCH=${BENCH:-out/bench_accuracy}
OUT=${OUT:-out/release}
STEPS=${STEPS:-400}
RELEASE=${RELEASE:-demo-2026.12}
bash scripts/setup.sh
mkdir -p "$OUT"
uv() { .venv/bin/uvilar "$@"; }

.venv/bin/python benchmarks/bench_accuracy.py --settings fine --data-only --test-drives 24 --out "$BENCH"
pids=()
for m in uvilar baseline; do
  OMP_NUM_THREADS=1 uv train --data "$BENCH/sets/train-fine" --data-root "$BENCH/sets" --config "configs/demo/$m.yaml" --out "$OUT/runs/$m" \
    --max-steps "$STEPS" --no-val -q > "$OUT/train-$m.log" 2>&1 &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done

data_text="Simulated drives (uvilar datasets simulate, KITTI-like front camera, \`fine\` priors of ±2 m / ±2°, \
80 m map crops at 1 m/px) over OpenStreetMap stores of Monaco (2016), Berlin Siegessäule and Liechtenstein \
(2022) from ../shared/data/osm: 48 drives × 8 frames per city, 1152 frames (\`$BENCH/sets/train-fine\`, \
made by \`benchmarks/bench_accuracy.py --settings fine --data-only\`)."
heldout="The 192 frames of 24 drives simulated over north Bayreuth, a city none of the training drives visits \
(\`$BENCH/sets/bayreuth-fine-test\`, seed 999), fine priors."
for m in uvilar baseline; do
  case $m in
    uvilar) summary="U-ViLAR (configs/demo/uvilar.yaml: the demo-sized network) for fine localization of a front camera against OSM tiles within ±2 m / ±2° of a GNSS prior." ;;
    baseline) summary="The template-matching baseline (configs/demo/baseline.yaml), trained exactly like release:uvilar-demo, for comparison." ;;
  esac
  uv release pack --run "$OUT/runs/$m" --name "$m-demo" --release "$RELEASE" --summary "$summary" \
    --data-text "$data_text" --config "configs/demo/$m.yaml" \
    --command "uvilar train --data $BENCH/sets/train-fine --config configs/demo/$m.yaml --max-steps $STEPS --no-val" \
    --heldout-set "$BENCH/sets/bayreuth-fine-test" --heldout-what "$heldout" --data-root "$DATA" --work "$OUT/pack" \
    --recipe-note "${RECIPE_NOTE:-}"
done
uv release list
