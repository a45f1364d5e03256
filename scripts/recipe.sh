# The training recipe of the shipped 96x72 models and of their cross-validation runs, in one
# place (sourced by scripts/campaign and scripts/train_models.sh; the model cards quote it).
# recipe_args PASSES sets the array RECIPE for a run of PASSES image passes:
#   - the first 2 % of the passes with the logistic warm-up loss (losses.py), which has a
#     gradient where eq. 3 has none (clipped P, a dead last ReLU), background weight 0.5;
#   - then eqs. 1-5 with w ramped linearly from the balanced value (target / background pixel
#     ratio, ~0.024) to 0.5 over 4000 steps (256 k passes), then w = 0.5 (a pixel fires once its
#     chance of being the leader passes w / (1 + w) = 1/3; see the model cards for why not the
#     paper's 0.01). Jumping from the warm-up straight to w = 0.5 killed the last ReLU of both
#     campaign runs within ~130 steps (2026-12-18, out/runs/campaign_*/log.jsonl "dead");
#   - Adam, lr 1e-3 decaying as a cosine to 1e-4 over the run, times 0.3 after 7 % of the
#     passes (700 k of the campaign's 10 M), batch 32 pairs, one thread. The drop came in
#     mid-campaign (2026-12-20): at 0.5-0.8 M passes both runs' validation recall swung by
#     0.1-0.2 between checkpoints 20 k passes apart (Siamese 0.05-0.23, baseline 0.20-0.30), the
#     mark of a step too large; the baseline had already run to 802 k passes at the full rate;
#   - a fresh 20 000-pair bank (camera looks, indoor scenes, hard negatives) every 500 000
#     passes, or every 1/4 of a shorter run, seeds 100, 101, ...;
#   - a near person's head and shoulders (clutter.Portrait) as a hard negative in 30 % of the
#     scenes, from bank PORTRAITS_FROM_BANK on (default 0: every bank). Added mid-campaign
#     (2026-12-21): at 2.14 M passes the Siamese checkpoint fired on the holder's hair and face
#     in 51.5 % of the 167 labelled webcam frames (the far `Person` is a uniform silhouette with a
#     head of a few pixels); scripts/campaign sets 5, the first bank its runs had not yet reached,
#     so banks 0-4 keep their bits and the resumed runs stay exact;
#   - from bank PLAIN_FROM_BANK on (default 0: every bank), "plain" banks: no camera looks, no
#     hard negatives (people, portraits, dark static objects), no procedural indoor scenes, no
#     holding hand kept in the greenscreen cut-outs; exact masks stay. Measured on the 167
#     labelled webcam frames (models/campaign/recipe_ab.json, 2026-12-21): 60 k-pass fine-tunes
#     of the Siamese campaign checkpoint at 3.61 M passes, one variant each, gave far false
#     positives (on the holder's head) in 56.9 % of the frames with the recipe as it was, 31.7 %
#     plain, and 41.9-46.7 % with any one group of those additions put back; hit rate 89.8 %
#     against 99.4 %. scripts/campaign sets 8, the bank neither run had reached.
recipe_args() { # passes
  local passes=$1 every=500000
  [ "$passes" -lt 2000000 ] && every=$(( passes / 4 ))
  RECIPE=(--seed 0 --bank-seed 100 --bank-pairs 20000 --bank-every "$every" --batch 32 --threads 1
          --engine fast --lr 1e-3 --lr-final 1e-4 --lr-drop-at $(( passes * 7 / 100 )) --lr-drop 0.3 --w 0.5 --w-start balanced --ramp 4000
          --warmup $(( passes / 50 )) --portrait-frac 0.3 --portraits-from-bank "${PORTRAITS_FROM_BANK:-0}"
          --bank-set camera_looks=false --bank-set hard_negatives=false --bank-set frac_indoor=0
          --bank-set frac_hand=0 --bank-set portrait_frac=0 --bank-set-from-bank "${PLAIN_FROM_BANK:-0}"
          --no-progress)
}

# recipe_continue_args PASSES sets RECIPE for training a trained model on (scripts/campaign's
# campaign2: the shipped models, --init given by the caller): PASSES more image passes on plain
# banks (exact masks on), fresh bank seeds 200, 201, ... (no bank any earlier run saw), a new bank
# every 500 000 passes, w = 0.5 from the first step (the models were trained at it: no warm-up,
# no ramp), Adam at 2e-4 (the rate of the A/B fine-tunes in models/campaign/recipe_ab.json)
# decaying as a cosine to 2e-5, batch 32 pairs, one thread.
# From bank CAPTURE_FROM_BANK (default 9, 4.5 M passes) on, half the pairs go through the webcam's
# 64x48 and back up, and the hard negatives of the issue come back: people and dark static
# objects, near heads (portraits 0.3), indoor scenes (0.25) and the holding hand (0.5). Chosen on
# 2026-12-22 from a 200 k-pass A/B from the Siamese run's 4.05 M checkpoint on the labelled
# webcam frames (models/campaign2/capture_ab.json): plain banks had drifted to a flight pick of
# 146 of 167 (the shipped model 166), with misses where the quadcopter did not reach h_m at all.
# From bank HEADS_FROM_BANK (default 12, 6 M passes) on, half the scenes have a near head, half of
# those bearded and 40 % with glasses (portrait_style 2): the capture recipe's checkpoints fired on
# the holder's head in most labelled frames; a 200 k-pass A/B from the 5.33 M Siamese checkpoint
# took those frames from 114 to 90 (models/campaign2/head_ab.json, 2026-12-22).
recipe_continue_args() { # passes
  local passes=$1 every=500000 k=${CAPTURE_FROM_BANK:-9} heads=${HEADS_FROM_BANK:-12}
  [ "$passes" -lt 2000000 ] && every=$(( passes / 4 ))
  RECIPE=(--seed 0 --bank-seed 200 --bank-pairs 20000 --bank-every "$every" --batch 32 --threads 1
          --engine fast --lr 2e-4 --lr-final 2e-5 --w 0.5 --w-start 0.5 --ramp 0 --warmup 0
          --bank-set camera_looks=false --bank-set hard_negatives=false --bank-set frac_indoor=0
          --bank-set frac_hand=0 --bank-set portrait_frac=0
          --bank-change "$k:frac_capture=0.5" --bank-change "$k:hard_negatives=true"
          --bank-change "$k:portrait_frac=0.3" --bank-change "$k:frac_indoor=0.25" --bank-change "$k:frac_hand=0.5"
          --bank-change "$heads:portrait_frac=0.5" --bank-change "$heads:portrait_style=2"
          --no-progress)
}
