#!/usr/bin/env bash
# Regenerates the shipped models and their evaluation with one command, exactly as recorded in
# the model cards (models/*.md):
#   1. the two shipped models, trained on every greenscreen block: the Siamese one (w_s = 0.1)
#      and the baseline (w_s = 0), same seed, same data bank, same budget;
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

run siamese_ws0.1 --ws 0.1 --passes "$FINAL_PASSES" & throttle
run baseline_ws0 --ws 0 --passes "$FINAL_PASSES" & throttle
for spec in "0 0" "0.1 0" "0 1" "0.1 1" "0 2" "0.1 2" "0 3" "0.1 3" "0.05 0" "0.2 0"; do
  set -- $spec
  run "fold$2_ws$1" --ws "$1" --fold "$2" --passes "$FOLD_PASSES" & throttle
done
wait

ml evaluate out/runs/fold*_ws* --json models/eval.json --plot models/pr.png
ml export out/runs/siamese_ws0.1/final.pt models/follower_siamese_96x72.onnx --eval models/eval.json
ml export out/runs/baseline_ws0/final.pt models/follower_baseline_96x72.onnx --eval models/eval.json
ml fixtures --no-clip --golden-model models/follower_siamese_96x72.onnx
ml webcam models/follower_siamese_96x72.onnx models/follower_baseline_96x72.onnx
echo "train_models: done (models/, out/eval/webcam_strip.png)"
