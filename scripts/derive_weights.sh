#!/usr/bin/env bash
# Regenerate every artifact derived from hit/weights/hit-s.pt and from the scene-level
# variants hit/weights/hit-s-scene.pt and hit-s-scene-strided.pt, in order:
#   1. structured pruning at 25 % and 50 % (quant.prune; fixed 600 fine-tune steps, no wall-time
#      cap, so the result does not depend on the machine's speed), side by side on one thread each,
#      and of the two scene-level variants (hit-s-scene.pt, hit-s-scene-strided.pt) at 25 %;
#   2. the accuracy/latency profiles on validation windows only (US-101 validation period, SUMO
#      validation scenes; hit-edge profile -> docs/quant-profile.md, docs/profile/; the
#      scene-level ones, decoding 3 modes as the runtime graph does -> docs/profile-scene/ and
#      docs/profile-scene-strided/);
#   3. the int8 files the profiles chose (quant.int8 -> hit/weights/hit-s-int8.onnx, static QDQ,
#      hit/weights/hit-s-scene-int8.onnx and hit/weights/hit-s-scene-strided-int8.onnx, the
#      runtime's default, both chosen with --cpu-default: dynamic int8; their
#      sections in hit/weights/MODEL_CARD.md).
# Needs the windows files of scripts/train_all.sh in runs/train (PREP_ONLY=1 bash
# scripts/train_all.sh builds only those, ~2 min). Usage: bash scripts/derive_weights.sh
# VARIANTS (default "hit scene scene-strided") limits the work to the sources that changed, e.g.
# VARIANTS=hit after retraining only HiT (S): the others' files stay byte for byte as they are
# (their profiles time the CPU, so re-running them could pick another, equally good file).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
W=hit/weights
export OMP_NUM_THREADS=1
mkdir -p runs/prune
VARIANTS=${VARIANTS:-hit scene scene-strided}
has() { [[ " $VARIANTS " == *" $1 "* ]]; }
SCENE_VARIANTS=$(for v in scene scene-strided; do has $v && echo $v; done; true)
start=$(date +%s)
for f in runs/train/w-sim-train.npz runs/train/w-sim-val.npz runs/train/w-us101.npz; do
    [[ -s $f ]] || PREP_ONLY=1 bash scripts/train_all.sh runs/train
done

echo "== prune 25 % and 50 % (variants: $VARIANTS)"
if has hit; then
    for r in 25 50; do
        $BIN/python -m quant.prune $W/hit-s.pt --ratio 0.$r --steps 600 --time-limit-min 0 \
            --out $W/hit-s-p$r.pt --save-unfinetuned runs/prune/hit-s-p$r-raw.pt --no-progress \
            > runs/prune/p$r.log 2>&1 &
    done
    wait
    tail -n 3 runs/prune/p25.log runs/prune/p50.log
fi
for v in $SCENE_VARIANTS; do
    $BIN/python -m quant.prune $W/hit-s-$v.pt --ratio 0.25 --steps 600 --time-limit-min 0 \
        --out $W/hit-s-$v-p25.pt --save-unfinetuned runs/prune/hit-s-$v-p25-raw.pt --no-progress \
        > runs/prune/$v-p25.log 2>&1 &
done
wait
for v in $SCENE_VARIANTS; do tail -n 3 runs/prune/$v-p25.log; done

echo "== profile"
if has hit; then $BIN/hit-edge profile --no-progress; fi

for v in $SCENE_VARIANTS; do
    $BIN/hit-edge profile --checkpoint $W/hit-s-$v.pt --pruned $W/hit-s-$v-p25.pt --methods minmax percentile \
        --decode-modes 3 --no-extras --cpu-default --work runs/profile-$v --out docs/profile-$v --no-progress
done

echo "== the int8 files the profiles chose"
chosen() {  # chosen PROFILE_JSON: "checkpoint method" of its default
    $BIN/python -c "
import json; d = json.load(open('$1'))['default']
print(d['checkpoint_path'], d['method'])"
}
if has hit; then
    read -r ckpt method < <(chosen docs/profile/profile.json)
    $BIN/python -m quant.int8 "$ckpt" $W/hit-s-int8.onnx --method "$method" --card $W/MODEL_CARD.md
fi
for v in $SCENE_VARIANTS; do
    read -r ckpt method < <(chosen docs/profile-$v/profile/profile.json)
    $BIN/python -m quant.int8 "$ckpt" $W/hit-s-$v-int8.onnx --method "$method" --decode-modes 3 --card $W/MODEL_CARD.md
done
echo "wall time: $(( $(date +%s) - start )) s"
echo "next: .venv/bin/python scripts/model_card.py card (the test sets, once)"
