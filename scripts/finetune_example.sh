#!/usr/bin/env bash
# The measured fine-tuning example of docs/finetune.md: a user with their own recording (here the
# US-101 extract's temporal train / validation periods stand in for it) and a SUMO-pretrained model.
#   1. pretrain   the runtime's model kind (hit-scene-strided) on the SUMO scenes only
#   2. finetune   hit-edge train --init pretrain/best.pt on the US-101 train period, lower learning rate
#   3. scratch    the same model trained on the US-101 train period alone, the same step budget as 2.
#   4. none       the pretrained model as it is
# All four are scored on the US-101 temporal TEST period (never trained or validated on) by
# hit-edge eval; the table goes to RUN/finetune/report.md, which scripts/model_card.py card copies
# into the model card. Needs the windows of scripts/train_all.sh (PREP_ONLY=1 is enough).
# Usage: bash scripts/finetune_example.sh [RUN_DIR]   (~25 min on one core; PRE_EPOCHS, FT_EPOCHS,
# FT_WINDOWS, FT_LR change the budgets)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
RUN=${1:-runs/train}
OUT=$RUN/finetune
PRE_EPOCHS=${PRE_EPOCHS:-4}
PRE_WINDOWS=${PRE_WINDOWS:-48000}
FT_EPOCHS=${FT_EPOCHS:-4}
FT_WINDOWS=${FT_WINDOWS:-16000}
FT_LR=${FT_LR:-0.0003}
export OMP_NUM_THREADS=1
mkdir -p "$OUT"
COMMON="--model hit-scene-strided --threads 1 --restart-epochs 4 --patience 4 --selected-weight 1 --seed 0 --no-progress"
rm -f "$OUT"/{pretrain,finetune,scratch}/{last,best}.pt
$BIN/hit-edge train "$RUN/w-sim-train.npz" "$RUN/w-sim-val.npz" $COMMON --epochs "$PRE_EPOCHS" \
    --epoch-windows "$PRE_WINDOWS" --out "$OUT/pretrain" > "$OUT/pretrain.log" 2>&1
$BIN/hit-edge train "$RUN/w-us101.npz" $COMMON --init "$OUT/pretrain/best.pt" --lr "$FT_LR" --epochs "$FT_EPOCHS" \
    --epoch-windows "$FT_WINDOWS" --out "$OUT/finetune" > "$OUT/finetune.log" 2>&1 &
$BIN/hit-edge train "$RUN/w-us101.npz" $COMMON --epochs "$FT_EPOCHS" --epoch-windows "$FT_WINDOWS" \
    --out "$OUT/scratch" > "$OUT/scratch.log" 2>&1
wait
$BIN/hit-edge eval "$RUN/w-us101.npz" --split test --threads 1 --no-progress --out "$OUT/eval" \
    --checkpoint "none (SUMO only)=$OUT/pretrain/best.pt" --checkpoint "fine-tuned=$OUT/finetune/best.pt" \
    --checkpoint "scratch (US-101 only)=$OUT/scratch/best.pt" > "$OUT/eval.log"
{
    echo "\`bash scripts/finetune_example.sh\`: the runtime's model kind (\`--model hit-scene-strided\`) pretrained on"
    echo "the SUMO scenes only ($PRE_EPOCHS x $PRE_WINDOWS windows), then \`hit-edge train --init\` on the US-101"
    echo "temporal train period ($FT_EPOCHS x $FT_WINDOWS windows, learning rate $FT_LR), against the same model"
    echo "trained on that period alone with the same budget, and against no fine-tuning. Scored on the US-101"
    echo "temporal test period, never trained or validated on (metres; most likely mode):"
    echo
    sed -n '/^| predictor/,/^$/p' "$OUT/eval/metrics.md" | head -n 8
} > "$OUT/report.md"
cat "$OUT/report.md"
