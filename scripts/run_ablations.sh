#!/usr/bin/env bash
# The detector's results on the synthetic benchmark (docs/RESULTS.md, "Detector"), exactly as run:
# the drives, the benchmark DBs, the best cpu-small img-music checkpoint, its AP on a fresh drive,
# and the ablations in the structure of the paper's Tables 3-5. One training at a time, one torch
# thread (the development machine has 2 shared cores).
#
#   scripts/run_ablations.sh [stage ...]     stages: drives bench best fresh formats variance labels
#                                            (default: all, in that order)
#   W=/work/detector-data ITER=1500 scripts/run_ablations.sh formats
#
# Every stage skips what is already done (drives on disk, built DBs, finished runs), and every
# training is started with --resume, so a killed run is continued by running the stage again.
set -euo pipefail
cd "$(dirname "$0")/.."
RL=${RL:-$PWD/.venv/bin/radarlabel}
PY=${PY:-$PWD/.venv/bin/python}
W=${W:-/work/detector-data}          # work folder: drives, data folders, DBs, runs, logs
ITER=${ITER:-1000}                   # iterations of one ablation row (<= 30 min here, one cosine period)
BEST_ITER=${BEST_ITER:-6000}         # iterations of the best model (one cosine period)
RECIPE=()                            # extra training flags in every row (empty: the paper's loss)
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p "$W/drives" "$W/runs" "$W/logs"
BENCH="$W/bench.db"                   # 5 Hz, four formats, every frame oracle-verified (truth labels)
LABELS="$W/labels.db"                 # radarlabel build (2 Hz) + autolabel + 25 % oracle-verified
FRESH="$W/fresh.db"                   # a drive no model saw, built by radarlabel build

sim() {  # name seed seconds
  [ -f "$W/drives/$1/drive.json" ] && return 0
  "$RL" simulate --out "$W/drives/$1" --seconds "$3" --scene mixed --seed "$2" --overwrite --json \
    > "$W/logs/sim-$1.json" 2> "$W/logs/sim-$1.err"
}

# run NAME DB ARGS...: a resumable training, score calibration on val, then predict the DB's test
# split twice (the paper's score threshold 0.5, and 0.05 to see the ranking apart from the
# operating point) and eval --truth both
run() {
  local name=$1 db=$2; shift 2
  local out="$W/runs/$name"
  if [ ! -f "$W/runs/$name.eval05.json" ]; then
    "$RL" train --db "$db" --config cpu-small --out "$out" --threads 1 --checkpoint-every 250 --resume --json "$@" \
      > "$W/runs/$name.train.json" 2> "$W/runs/$name.log"
    # Platt-calibrate the scores on the val split (detector/score_calibration.py), so that the
    # paper's 0.5 threshold is a meaningful operating point; the ranking (AP at 0.05) is unchanged
    "$RL" calibrate-scores --db "$db" --model "$out/model.pt" --threads 1 --json \
      > "$W/runs/$name.calibrate.json" 2>> "$W/runs/$name.log" || echo "$name: score calibration failed" >&2
    local stamp; stamp=$(date +%s)
    "$RL" predict --db "$db" --model "$out/model.pt" --split test --name "$name-$stamp" --threads 1 --json \
      > "$W/runs/$name.predict.json" 2>> "$W/runs/$name.log"
    "$RL" eval --db "$db" --run "$name-$stamp" --split test --truth --json > "$W/runs/$name.eval.json"
    "$RL" predict --db "$db" --model "$out/model.pt" --split test --name "$name-$stamp-t005" --score-threshold 0.05 \
      --threads 1 --json > "$W/runs/$name.predict05.json" 2>> "$W/runs/$name.log"
    "$RL" eval --db "$db" --run "$name-$stamp-t005" --split test --truth --json > "$W/runs/$name.eval05.json"
  fi
  "$PY" -c "import json,sys
for f, what in ((sys.argv[1], 'score>=0.5 '), (sys.argv[2], 'score>=0.05')):
    d = json.load(open(f)); a = d['ap']; e = d['effective_region']
    print(f\"{sys.argv[3]:18s} {what} AP@0.3/0.5/0.7 = {100*a['0.3']:.2f}/{100*a['0.5']:.2f}/{100*a['0.7']:.2f}\",
          f\"(effective region {100*e['0.3']:.2f}/{100*e['0.5']:.2f}/{100*e['0.7']:.2f})\")" \
    "$W/runs/$name.eval.json" "$W/runs/$name.eval05.json" "$name"
}

stage_drives() {
  # training: five 120 s drives (seeds 101-105) and twelve 60 s drives (111-122); val 201 and
  # test 301 (60 s); the fresh drive 401 (60 s); all mixed scenes. The raw LiDAR sweeps of the
  # 60 s training drives are deleted after simulating (3 MB each; the benchmark DB needs only
  # the radar ADC and the truth); the others keep them until labels.db and fresh.db are built.
  for s in 101 102 103 104 105; do sim "train-s$s" "$s" 120; done
  for s in $(seq 111 122); do sim "train-s$s" "$s" 60; rm -rf "$W/drives/train-s$s/lidar"; done
  sim val-s201 201 60
  sim test-s301 301 60
  sim fresh-s401 401 60
}

stage_bench() {  # 5 Hz, all four formats, simulator truth; split by name; the oracle verifies every frame
  "$PY" scripts/build_detector_benchmark.py --db "$BENCH" --data "$W/data" --rate-hz 5 \
    "$W"/drives/train-s10[1-5] "$W"/drives/train-s1[12][0-9] "$W/drives/val-s201" "$W/drives/test-s301"
  "$RL" split --db "$BENCH" --train 'train-*' --val 'val-*' --test 'test-*'
  "$RL" oracle-review --db "$BENCH" --fraction 1.0 --json > "$W/logs/bench-oracle.json"
}

stage_best() {
  run best "$BENCH" --labels verified --iterations "$BEST_ITER" --set cosine_period=$BEST_ITER "${RECIPE[@]}"
  # the committed checkpoint: the slim model.pt (no optimiser state)
  cp "$W/runs/best/model.pt" checkpoints/radar-cpu-small.pt
}

stage_fresh() {  # the goal: eval --truth of the committed checkpoint on a drive no model saw
  [ -f "$FRESH" ] || "$RL" build "$W/drives/fresh-s401" --db "$FRESH" --data "$W/fresh-data" --workers 1 --json \
    > "$W/logs/fresh-build.json"
  local stamp; stamp=$(date +%s)
  "$RL" predict --db "$FRESH" --model checkpoints/radar-cpu-small.pt --name "fresh-$stamp" --threads 1 --json \
    > "$W/runs/fresh.predict.json"
  "$RL" eval --db "$FRESH" --run "fresh-$stamp" --truth --json > "$W/runs/fresh.eval.json"
  "$RL" eval --db "$FRESH" --run "fresh-$stamp" --truth
  "$RL" predict --db "$FRESH" --model checkpoints/radar-cpu-small.pt --name "fresh-$stamp-t005" --score-threshold 0.05 \
    --threads 1 --json > "$W/runs/fresh.predict05.json"
  "$RL" eval --db "$FRESH" --run "fresh-$stamp-t005" --truth --json > "$W/runs/fresh.eval05.json"
}

stage_formats() {  # Table 3: the four data formats (img-music = the variance table's "w/ variance")
  for f in img-music img-fft data-music data-fft; do
    run "fmt-$f" "$BENCH" --labels verified --format "$f" --iterations "$ITER" --set cosine_period=$ITER "${RECIPE[@]}"
  done
}

stage_variance() {  # Table 4: without variance (plain smooth-L1); "with" is fmt-img-music
  run novar "$BENCH" --labels verified --no-variance --iterations "$ITER" --set cosine_period=$ITER "${RECIPE[@]}"
}

stage_labels() {  # Table 5: verified quarter only, + augmentation, + auto labels
  if [ ! -f "$LABELS" ]; then
    "$RL" build "$W"/drives/train-s10[1-5] "$W/drives/val-s201" "$W/drives/test-s301" --db "$LABELS" \
      --data "$W/labels-data" --workers 1 --json > "$W/logs/labels-build.json"
    "$RL" autolabel --db "$LABELS" --json > "$W/logs/labels-autolabel.json"
    "$RL" split --db "$LABELS" --train 'train-*' --val 'val-*' --test 'test-*'
    "$RL" sample --db "$LABELS" --fraction 0.25 --json > "$W/logs/labels-sample.json"
    "$RL" oracle-review --db "$LABELS" --json > "$W/logs/labels-oracle.json"
  fi
  run lab-verified "$LABELS" --labels verified --no-augment --iterations "$ITER" --set cosine_period=$ITER "${RECIPE[@]}"
  run lab-verified-aug "$LABELS" --labels verified --iterations "$ITER" --set cosine_period=$ITER "${RECIPE[@]}"
  run lab-both-aug "$LABELS" --labels both --iterations "$ITER" --set cosine_period=$ITER "${RECIPE[@]}"
}

stages=${*:-drives bench labels best fresh formats variance}
for s in $stages; do
  echo "== $s" >&2
  "stage_$s"
done
