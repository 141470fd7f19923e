#!/usr/bin/env bash
# The main job on the embedded synthetic drive (README Quick start). Output goes to $1 (demo-out).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-demo-out}
RL=.venv/bin/radarlabel
DB="$OUT/radarlabel.db"
mkdir -p "$OUT"
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}

echo "== 1/4 simulate a 20 s mixed drive" >&2
if [ ! -f "$OUT/drive/drive.json" ]; then
  $RL simulate --out "$OUT/drive" --seconds 20 --scene mixed --seed 1
fi
$RL validate "$OUT/drive"

echo "== 2/4 the four radar formats of one frame" >&2
$RL render-frame "$OUT/drive" --out "$OUT/formats.png"

echo "== 3/4 build the dataset: calibration, re-packing, clock sync, 2 Hz pairs, four formats" >&2
$RL build "$OUT/drive" --db "$DB" --data "$OUT/data"
$RL buildup-overlay drive --db "$DB" --out "$OUT/overlay.png"

echo "== 4/4 status" >&2
$RL status --db "$DB"
echo "demo: wrote $OUT/formats.png, $OUT/overlay.png and the dataset in $DB" >&2
