#!/usr/bin/env bash
# Regenerates the shipped models and their evaluation with one command, as the model cards
# (models/*.md) record them. The recipe is scripts/recipe.sh's, the same for every run:
#   1. the campaign (scripts/campaign, CAMPAIGN=campaign2 by default): the Siamese model
#      (w_s = 0.1) and the baseline (w_s = 0), same seed, same banks, same budget: the shipped
#      models trained on to 10 M image passes in all; resumable across sessions from
#      models/campaign2/ (see scripts/campaign);
#   2. 4-fold cross-validation by raw greenscreen frame: w_s in {0, 0.1} on every fold, FOLD_PASSES each;
#   3. pixel precision/recall on each run's held-out fold, compared at equal recall
#      (models/eval.json, models/pr.png, TEST_PAIRS pairs per fold);
#   4. the labelled webcam set for every model (followerml label eval);
#   5. export to ONNX (opset 17, onnxruntime parity check) with model cards, blob area gains,
#      the fitted range model and the gain on airframe variants, the golden frames
#      for the Rust parity test, and the real-webcam strip (out/eval/webcam_strip.png; it shows
#      the authors' footage, so it stays out of the repository).
# On this 2-core machine campaign2 takes about 10 h per model, one core each (~260 passes/s on
# 2026-12-21), on top of the folds (8 x 300 k passes, ~1.5 h on both cores): run them in pieces
# (scripts/campaign run / snapshot) and this script once it has finished.
# The authors' footage is read from ../shared/data/quadcopterVision/ (see its README).
set -euo pipefail
cd "$(dirname "$0")/.."
CAMPAIGN=${CAMPAIGN:-campaign2}
export CAMPAIGN
FOLD_PASSES=${FOLD_PASSES:-300000}
TEST_PAIRS=${TEST_PAIRS:-2000}
JOBS=${JOBS:-2}
source scripts/recipe.sh
ml() { PYTHONPATH=scripts .venv/bin/python -m followerml "$@"; }
mkdir -p out/runs

scripts/campaign run
scripts/campaign wait

# Steps 2 and 3: scripts/crossval (resumable from models/crossval/ like the campaign).
export FOLD_PASSES TEST_PAIRS JOBS
scripts/crossval run
scripts/crossval wait
scripts/crossval evaluate
for m in siamese baseline; do
  onnx=models/follower_${m}_96x72.onnx
  ml export "out/runs/${CAMPAIGN}_$m/final.pt" "$onnx" --eval models/eval.json
  # The fitted range model (issue 13; metadata follower.range_model*, which the binary's
  # range.estimator = "fitted" reads) and the gain on airframe variants, into the file and its
  # card: the export writes a fresh card without them.
  ml rangefit "$onnx" --airframe both --n-fit 1500 --n-test 500 --n-pairs 200 --write
  ml calibrate "$onnx" --variants benches/range/blob_area_gain_variants.json
done
ml label eval models/follower_siamese_96x72.onnx models/follower_baseline_96x72.onnx --json models/webcam_eval.json
ml fixtures --no-clip --golden-model models/follower_siamese_96x72.onnx
ml webcam models/follower_siamese_96x72.onnx models/follower_baseline_96x72.onnx
echo "train_models: done (models/, out/eval/webcam_strip.png)"
