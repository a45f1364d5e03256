#!/usr/bin/env bash
# Regenerates the shipped models and their evaluation with one command, exactly as recorded in
# the model cards (models/*.md):
#   1. the two shipped models, trained on every greenscreen block: the Siamese one (w_s = 0.1)
#      and the baseline (w_s = 0), same seed, same data bank, same budget, in three stages:
#      FINAL_PASSES at w = 0.1 (ramped from the balanced value), then FT_PASSES with w ramped
#      0.1 -> 0.5 over 1000 steps, then FT_PASSES at w = 0.5 with lr 5e-4 and a new data order
#      (w = 0.5: a pixel fires once its chance of being the leader passes w/(1+w) = 1/3, which
#      removed the persistent clutter detections of w = 0.1; see the model cards);
#   1b. the 192x144 Siamese model: the 96x72 Siamese weights after the first fine-tune, fine-tuned on a bank
#      rendered at 192x144 (the network is fully convolutional), FINE_PASSES at w = 0.5;
#   2. the 4-fold cross-validation runs: w_s in {0, 0.1} on all 4 folds and w_s in {0.05, 0.2}
#      on fold 0, at a reduced budget;
#   3. pixel precision/recall on each run's held-out fold (models/eval.json, models/pr.png);
#   4. export to ONNX (opset 17, onnxruntime parity check) with model cards, the golden frames
#      for the Rust parity test, and the real-webcam strip (out/eval/webcam_strip.png; it shows the authors footage, so it stays out of the repository).
# Budgets default to the ones the committed models were trained with on a 2-core CPU; raise
# them on a bigger machine (CUDA is used when present):
#   FINAL_PASSES=150000 FOLD_PASSES=30000 JOBS=2 THREADS=1 scripts/train_models.sh
# The authors' footage is read from ../shared/data/quadcopterVision/ (see its README).
set -euo pipefail
cd "$(dirname "$0")/.."
FINAL_PASSES=${FINAL_PASSES:-150000}
FT_PASSES=${FT_PASSES:-200000}
FINE_PASSES=${FINE_PASSES:-50000}
FOLD_PASSES=${FOLD_PASSES:-30000}
JOBS=${JOBS:-2}
THREADS=${THREADS:-1}
# w = 0.1 reached by a linear ramp from the balanced value over 1000 steps: see the model card
# for why not the paper's 0.01 at this budget.
COMMON=(--seed 0 --bank-seed 0 --threads "$THREADS" --no-progress --w 0.1 --ramp 1000)
ml() { PYTHONPATH=scripts .venv/bin/python -m followerml "$@"; }
mkdir -p out/runs

run() { # name, args...
  local name=$1; shift
  [ -f "out/runs/$name/final.pt" ] && { echo "train_models: $name already trained"; return 0; }
  echo "train_models: training $name"
  ml train "${COMMON[@]}" --out "out/runs/$name" --resume "$@" > "out/runs/$name.log" 2>&1
}
throttle() { while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done; }

# Stage 1, then the two fine-tunes (each stage waits for its own model's previous one).
final() { # stage-1 name, fine-tune stem, w_s
  local name=$1 stem=$2 ws=$3
  run "$name" --ws "$ws" --passes "$FINAL_PASSES" || return 1
  run "ft_${stem}_w0.5" --ws "$ws" --passes "$FT_PASSES" --w 0.5 --w-start 0.1 --ramp 1000 \
    --init "out/runs/$name/final.pt" || return 1
  run "ft2_${stem}_w0.5" --ws "$ws" --passes "$FT_PASSES" --w 0.5 --w-start 0.5 --ramp 0 --lr 5e-4 \
    --seed 1 --init "out/runs/ft_${stem}_w0.5/final.pt"
}
final siamese_ws0.1 siamese 0.1 & throttle
final baseline_ws0 baseline 0 & throttle
for spec in "0 0" "0.1 0" "0 1" "0.1 1" "0 2" "0.1 2" "0 3" "0.1 3" "0.05 0" "0.2 0"; do
  set -- $spec
  run "fold$2_ws$1" --ws "$1" --fold "$2" --passes "$FOLD_PASSES" & throttle
done
wait
# The 192x144 model, from the stage-2 Siamese weights (8000-pair bank at 192x144).
run siamese_192x144 --ws 0.1 --passes "$FINE_PASSES" --w 0.5 --w-start 0.5 --ramp 0 --lr 5e-4 \
  --seed 2 --size 192x144 --bank-pairs 8000 --init out/runs/ft_siamese_w0.5/final.pt

ml evaluate out/runs/fold*_ws* --json models/eval.json --plot models/pr.png
ml export out/runs/ft2_siamese_w0.5/final.pt models/follower_siamese_96x72.onnx --eval models/eval.json
ml export out/runs/ft2_baseline_w0.5/final.pt models/follower_baseline_96x72.onnx --eval models/eval.json
ml export out/runs/siamese_192x144/final.pt models/follower_siamese_192x144.onnx
ml fixtures --no-clip --golden-model models/follower_siamese_96x72.onnx
ml webcam models/follower_siamese_96x72.onnx models/follower_baseline_96x72.onnx
echo "train_models: done (models/, out/eval/webcam_strip.png)"
