#!/usr/bin/env bash
# Reproduce the shipped HiT (S) weights and their baselines, end to end, on this 2-core machine:
# SUMO scenes (scripts/scenes.toml) -> windows -> train HiT (S), -BA, V-LSTM and the two
# scene-level variants. Usage:
#   bash scripts/train_all.sh [OUT_DIR]          (default runs/train)
# Splits that cannot leak (docs/evaluation.md):
#   - SUMO by whole scene: the training families' scenes train, other seeds of them validate, the
#     held-out layout family (scripts/scenes.toml) is the SUMO test set and is never read here;
#   - the NGSIM US-101 extract by time: its first 60 % trains, the next 15 % validates, the last
#     25 % tests, with an 8 s guard gap around each cut (hit.data.split).
# Early stopping reads the validation windows only. Nothing here reads a test split: the test
# sets are read once, by scripts/model_card.py, after scripts/derive_weights.sh.
# The US-101 training windows are listed US101_WEIGHT times (default 2): the real recording is
# the smaller part of the mix (about 28k windows against ~100k SUMO windows) and the one the
# runtime is deployed against.
# Every model runs the same fixed step budget on one thread with a fixed seed, so the numbers do
# not depend on the machine's speed: EPOCHS epochs (CAWR cycles of 4) of EPOCH_WINDOWS windows
# each, a fresh seeded draw per epoch; default 4 x 72,000 = 2,250 steps of 128, one cosine cycle
# (~0.3 s of one core per HiT step: ~12 min per model, two side by side; ~40 min for all five
# on an idle machine, plus ~1 min of scenes and windows). TRAIN_MIN (minutes per model, default 30) is only
# a safety net: an epoch cut by it is never kept as best.pt. SEEDS="1 2" also trains HiT (S)
# and -BA with those training seeds (runs/train/seed-N/, for the behavior-module comparison of
# scripts/model_card.py; ~25 min per seed). Scenes and windows that already exist are reused
# (deterministic functions of the plan; REBUILD=1 regenerates them). PREP_ONLY=1 stops after them.
# Then: bash scripts/derive_weights.sh (pruned / int8 files and the profiles, on validation),
# then .venv/bin/python scripts/model_card.py (test sets, once).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
OUT=${1:-runs/train}
TRAIN_MIN=${TRAIN_MIN:-30}
EPOCHS=${EPOCHS:-4}
EPOCH_WINDOWS=${EPOCH_WINDOWS:-72000}
US101_WEIGHT=${US101_WEIGHT:-2}
SEEDS=${SEEDS:-}
REBUILD=${REBUILD:-0}
US101=data/ngsim-us101/us101-0750-extract.csv.gz   # the shipped extract (data/README.md)
export OMP_NUM_THREADS=1
mkdir -p "$OUT/sim"
echo "$TRAIN_MIN" > "$OUT/train_min.txt"
git rev-parse HEAD > "$OUT/commit.txt"  # the code the models are trained with (scripts/model_card.py)
start=$(date +%s)

need() {  # need FILE: true if FILE must be (re)built
    [[ "$REBUILD" == 1 || ! -s "$1" ]] || { echo "   reuse $1" >&2; return 1; }
}

echo "== scenes (scripts/scenes.toml, two at a time)"
PLAN=$($BIN/python scripts/scene_plan.py)
STRIDE=$($BIN/python -c "import tomllib; print(tomllib.load(open('scripts/scenes.toml', 'rb')).get('stride', 5))")
while read -r split family seed minutes name; do
    if need "$OUT/sim/$name/tracks.npz"; then
        echo "$BIN/hit-edge sim --family $family --seed $seed --minutes $minutes --out $OUT/sim/$name --no-progress \
              > $OUT/sim/$name.log 2>&1 || { cat $OUT/sim/$name.log; exit 1; }"
    fi
done <<< "$PLAN" | xargs -P 2 -I CMD bash -c CMD
echo "$PLAN" | awk '{print "   " $0}'

echo "== windows (SUMO every $STRIDE grid steps by whole scene, US-101 every 0.2 s by time)"
for split in train val test; do
    files=$(echo "$PLAN" | awk -v s=$split -v o="$OUT/sim" '$1 == s {print o "/" $5 "/tracks.npz"}')
    if need "$OUT/w-sim-$split.npz"; then
        $BIN/hit-edge data windows $files --stride "$STRIDE" --split-by $split --out "$OUT/w-sim-$split.npz"
    fi
done
if need "$OUT/w-us101.npz"; then
    $BIN/hit-edge data windows "$US101" --split-by time --out "$OUT/w-us101.npz"
fi
prep=$(( $(date +%s) - start ))
if [[ "${PREP_ONLY:-0}" == 1 ]]; then echo "scenes + windows in $prep s (PREP_ONLY=1: no training)"; exit 0; fi

echo "== train ($EPOCHS epochs x $EPOCH_WINDOWS windows each, safety net ${TRAIN_MIN} min)"
echo "EPOCHS=$EPOCHS EPOCH_WINDOWS=$EPOCH_WINDOWS US101_WEIGHT=$US101_WEIGHT TRAIN_MIN=$TRAIN_MIN${SEEDS:+ SEEDS=\"$SEEDS\"}" > "$OUT/budget.txt"
DATA="$OUT/w-sim-train.npz $OUT/w-sim-val.npz$(for _ in $(seq "$US101_WEIGHT"); do printf ' %s' "$OUT/w-us101.npz"; done)"
train() {  # train MODEL SEED DIR: one model, its log beside DIR
    rm -f "$3"/{last,best}.pt  # never resume or keep a stale best by accident
    $BIN/hit-edge train $DATA --threads 1 --epochs "$EPOCHS" --epoch-windows "$EPOCH_WINDOWS" \
        --restart-epochs 4 --patience 4 --selected-weight 1 --max-val-windows 8000 \
        --time-limit-min "$TRAIN_MIN" --seed "$2" --no-progress --model "$1" --out "$3" > "$3.log" 2>&1
}
export -f train; export BIN DATA EPOCHS EPOCH_WINDOWS TRAIN_MIN
{
    echo "hit 0 $OUT/hit"; echo "hit-ba 0 $OUT/hit-ba"
    echo "hit-scene-strided 0 $OUT/hit-scene-strided"   # the runtime's default model's source
    echo "hit-scene 0 $OUT/hit-scene"; echo "vlstm 0 $OUT/vlstm"
    for s in $SEEDS; do echo "hit $s $OUT/seed-$s/hit"; echo "hit-ba $s $OUT/seed-$s/hit-ba"; done
} | xargs -P 2 -L 1 bash -c 'mkdir -p "$(dirname "$3")" && train "$@"' _
tail -n 2 "$OUT"/*.log
total=$(( $(date +%s) - start ))
echo "wall time: $total s (scenes + windows $prep s)" | tee "$OUT/wall_time.txt"
