#!/usr/bin/env bash
# Does a long logistic phase (losses.py's warm-up loss) train the Table I network faster than
# eqs. 1-5? Three 100 000-pass runs from scratch on fold 0 (w_s = 0.1, the campaign recipe of
# scripts/recipe.sh recipe_args scaled to 100 k passes), scored on fold block 0, which they held
# out (TEST_PAIRS pairs), next to scripts/crossval's fold0 runs (300 k passes, same recipe):
#   r0_short     the recipe with its w ramp shortened to 500 steps (32 k passes)
#   r1_logit70   70 k passes of the logistic loss, then eq. 3 with that 500-step ramp
#   r2_logit100  the logistic loss throughout
# Results: benches/loss_ab/fold0.json (followerml evaluate; per run at_h_m and best_f1) and
# README.md here. Needs ../shared/data/quadcopterVision/. About 8 min per run per core.
set -euo pipefail
cd "$(dirname "$0")/../.."
TEST_PAIRS=${TEST_PAIRS:-500}
OUT=out/runs/lossab
source scripts/recipe.sh
recipe_args 100000
train() { # name, extra args
  local name=$1; shift
  mkdir -p "$OUT/$name"
  [ -f "$OUT/$name/final.pt" ] && return 0
  nice -n 5 env PYTHONPATH=scripts .venv/bin/python -m followerml train --ws 0.1 --fold 0 --passes 100000 \
    --out "$OUT/$name" "${RECIPE[@]}" --checkpoint-every 300 --log-every 50 "$@" \
    > "$OUT/$name/train.out" 2>&1 || echo "loss_ab: $name ended with status $? (tail of $OUT/$name/train.out:)" \
    && tail -n 2 "$OUT/$name/train.out"
}
train r0_short --ramp 500 &
train r1_logit70 --ramp 500 --warmup 70000 &
wait
train r2_logit100 --warmup 100000
runs=()
for r in "$OUT"/r*_*/ out/runs/cv/fold0_ws0.1/ out/runs/cv/fold0_ws0/; do
  [ -f "$r/final.pt" ] && runs+=("${r%/}")
done
PYTHONPATH=scripts .venv/bin/python -m followerml evaluate "${runs[@]}" --test-pairs "$TEST_PAIRS" \
  --json benches/loss_ab/fold0.json
# The same fold0 Siamese run on two blocks it trained on: is the held-out gap generalisation?
PYTHONPATH=scripts .venv/bin/python - "$TEST_PAIRS" <<'PY'
import json, sys
from pathlib import Path
from followerml import evaluate, inject
from followerml.train import load_final
pairs = int(sys.argv[1])
model, meta = load_final("out/runs/cv/fold0_ws0.1/final.pt")
out = {"run": "out/runs/cv/fold0_ws0.1", "held_out_block": int(meta["fold"]), "test_pairs": pairs, "blocks": {}}
for b in (0, 1, 2):
    bank = inject.load_or_build(inject.test_spec(b, pairs), progress=False)
    fr = bank.frames.reshape(-1, *bank.frames.shape[2:])
    ms = bank.masks.reshape(-1, *bank.masks.shape[2:])
    s = evaluate.summarise(evaluate.pixel_histograms(evaluate.heatmaps(model, fr), ms))
    out["blocks"][str(b)] = {"in_training": b != meta["fold"], "at_h_m": s["at_h_m"], "best_f1": s["best_f1"]}
Path("benches/loss_ab/fold0_by_block.json").write_text(json.dumps(out, indent=1) + "\n")
for b, r in out["blocks"].items():
    print(f"block {b} in_training={r['in_training']}: F1 @h_m {r['at_h_m']['f1']:.3f}, best {r['best_f1']['f1']:.3f}")
PY
