#!/usr/bin/env bash
# Regenerate every artifact derived from hit/weights/hit-s.pt (issue 4), in order:
#   1. structured pruning at 25 % and 50 % (quant.prune; fixed 600 fine-tune steps, no wall-time
#      cap, so the result does not depend on the machine's speed), side by side on one thread each;
#   2. the accuracy/latency profile (hit-edge profile -> docs/quant-profile.md, docs/profile/);
#   3. the shipped runtime default the profile chose (quant.int8 -> hit/weights/hit-s-int8.onnx,
#      with its section in hit/weights/MODEL_CARD.md).
# Needs the windows files of scripts/train_all.sh in runs/train (PREP_ONLY=1 bash
# scripts/train_all.sh builds only those, ~2 min). Usage: bash scripts/derive_weights.sh
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
W=hit/weights
export OMP_NUM_THREADS=1 NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-$PWD/.numba_cache}
mkdir -p runs/prune
start=$(date +%s)
for f in runs/train/w-sim-train.npz runs/train/w-us101.npz runs/train/w-sim-test.npz; do
    [[ -s $f ]] || PREP_ONLY=1 bash scripts/train_all.sh runs/train
done

echo "== prune 25 % and 50 %"
for r in 25 50; do
    $BIN/python -m quant.prune $W/hit-s.pt --ratio 0.$r --steps 600 --time-limit-min 0 \
        --out $W/hit-s-p$r.pt --save-unfinetuned runs/prune/hit-s-p$r-raw.pt --no-progress \
        > runs/prune/p$r.log 2>&1 &
done
wait
tail -n 3 runs/prune/p25.log runs/prune/p50.log

echo "== profile"
$BIN/hit-edge profile --no-progress

echo "== shipped runtime default"
read -r ckpt method < <($BIN/python -c "
import json; d = json.load(open('docs/profile/profile.json'))['default']
print(d['checkpoint_path'], d['method'])")
$BIN/python -m quant.int8 "$ckpt" $W/hit-s-int8.onnx --method "$method" --card $W/MODEL_CARD.md
echo "wall time: $(( $(date +%s) - start )) s"
$BIN/python scripts/model_card.py --derived
