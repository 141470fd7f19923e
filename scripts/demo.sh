#!/usr/bin/env bash
# The main job on the embedded synthetic drive (README Quick start). Output goes to $1 (demo-out).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-demo-out}
RL=.venv/bin/radarlabel
DB="$OUT/radarlabel.db"
mkdir -p "$OUT"
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}

echo "== 1/8 simulate a 20 s mixed drive" >&2
if [ ! -f "$OUT/drive/drive.json" ]; then
  $RL simulate --out "$OUT/drive" --seconds 20 --scene mixed --seed 1
fi
$RL validate "$OUT/drive"

echo "== 2/8 the four radar formats of one frame" >&2
$RL render-frame "$OUT/drive" --out "$OUT/formats.png"

echo "== 3/8 build the dataset: calibration, re-packing, clock sync, 2 Hz pairs, four formats" >&2
$RL build "$OUT/drive" --db "$DB" --data "$OUT/data"
$RL buildup-overlay drive --db "$DB" --out "$OUT/overlay.png"

echo "== 4/8 auto-label: geometric + learned LiDAR detectors, 8-way TTA, soft-NMS fusion, radar-response filter" >&2
$RL autolabel --db "$DB"

echo "== 5/8 sample the 25 % verification subset, doubtful frames first" >&2
$RL sample --db "$DB" --fraction 0.25 --seed 1 --doubtful-first
$RL status --db "$DB"

echo "== 6/8 predict every frame with the committed detector (checkpoints/radar-cpu-small.pt)" >&2
$RL predict --db "$DB" --model checkpoints/radar-cpu-small.pt --name demo-cpu-small
$RL eval --db "$DB" --run demo-cpu-small --truth

echo "== 7/8 a rerun recording of the predictions, their uncertainty and the truth" >&2
$RL view --db "$DB" --run demo-cpu-small --out "$OUT/predictions.rrd" --overwrite
echo "demo: wrote $OUT/formats.png, $OUT/overlay.png, $OUT/predictions.rrd and the dataset in $DB" >&2

if [ "${DEMO_SERVE:-1}" = "1" ]; then
  echo "== 8/8 the label tool, predictions layer included (Ctrl-C stops it; DEMO_SERVE=0 skips this step)" >&2
  exec $RL serve --db "$DB" --annotator demo
fi
