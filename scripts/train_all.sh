#!/usr/bin/env bash
# Reproduce the shipped HiT (S) weights and their baselines (issue 8), end to end, on this
# 2-core machine: SUMO scenes -> windows -> train HiT (S), -BA and V-LSTM -> evaluate on
# the US-101 test split and an unseen SUMO seed -> model card. Usage:
#   bash scripts/train_all.sh [OUT_DIR]          (default runs/train)
# Env: TRAIN_MIN (wall-time budget per model, minutes; default 16). The two HiT variants
# train side by side on one thread each, V-LSTM after them.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
OUT=${1:-runs/train}
TRAIN_MIN=${TRAIN_MIN:-16}
US101=../shared/data/ngsim-us101/us101-0750-extract.csv
mkdir -p "$OUT"
echo "$TRAIN_MIN" > "$OUT/train_min.txt"
start=$(date +%s)

echo "== scenes"
$BIN/hit-edge sim --layout us101    --seed 1   --minutes 10 --out "$OUT/sim/us101-s1"    --no-progress
$BIN/hit-edge sim --layout us101    --seed 2   --minutes 10 --out "$OUT/sim/us101-s2"    --no-progress
$BIN/hit-edge sim --layout lanedrop --seed 3   --minutes 10 --out "$OUT/sim/lanedrop-s3" --no-progress
$BIN/hit-edge sim --layout us101    --seed 101 --minutes 5  --out "$OUT/sim/us101-s101"  --no-progress

echo "== windows (SUMO every 1 s, US-101 every 0.2 s)"
$BIN/hit-edge data windows "$OUT"/sim/us101-s1/tracks.npz "$OUT"/sim/us101-s2/tracks.npz \
    "$OUT"/sim/lanedrop-s3/tracks.npz --stride 5 --out "$OUT/w-sim-train.npz"
$BIN/hit-edge data windows "$OUT"/sim/us101-s101/tracks.npz --stride 5 --out "$OUT/w-sim-test.npz"
$BIN/hit-edge data windows "$US101" --out "$OUT/w-us101.npz"

echo "== train (${TRAIN_MIN} min each)"
TRAIN="$BIN/hit-edge train $OUT/w-sim-train.npz $OUT/w-us101.npz --threads 1 --epochs 12 --patience 3 \
       --time-limit-min $TRAIN_MIN --seed 0 --no-progress"
$TRAIN --model hit    --out "$OUT/hit"    > "$OUT/train-hit.log" 2>&1 &
p1=$!
$TRAIN --model hit-ba --out "$OUT/hit-ba" > "$OUT/train-hit-ba.log" 2>&1 &
p2=$!
wait $p1 $p2
$TRAIN --model vlstm --out "$OUT/vlstm" > "$OUT/train-vlstm.log" 2>&1

echo "== evaluate"
CK="--checkpoint hit=$OUT/hit/best.pt --checkpoint hit-ba=$OUT/hit-ba/best.pt --checkpoint vlstm=$OUT/vlstm/best.pt"
$BIN/hit-edge eval "$OUT/w-us101.npz" --split test $CK --out "$OUT/eval-us101" --no-progress
$BIN/hit-edge eval "$OUT/w-sim-test.npz" --split all $CK --out "$OUT/eval-sim" --no-progress
echo "wall time: $(( $(date +%s) - start )) s" | tee "$OUT/wall_time.txt"
