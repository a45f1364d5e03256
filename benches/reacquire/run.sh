#!/usr/bin/env bash
# Track re-acquisition (measure.reacquire_after_s, measure.reacquire_area_ratio) on the 167
# labelled webcam frames: the flight binary's own pick (followerml label flight) over a grid of
# the two settings, for the shipped models and for checkpoints the campaigns committed, whose
# tracks lock onto a second blob. Writes benches/reacquire/webcam_grid.json and prints a table.
#   benches/reacquire/run.sh            (about 6 minutes on a 2-core machine)
# Needs scripts/setup.sh, a built binary (cargo build --release) and the authors' webcam clip in
# ../shared/data/quadcopterVision/.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=out/reacquire
mkdir -p "$out"
# (name, commit, checkpoint): campaign2 at 0.97, 1.15, 1.24 and 1.28 M passes past the shipped
# weights, and the from-scratch campaign at 4.39 M.
ckpts=(
  "c2_0973k c8036b4 models/campaign2/NAME/checkpoint.pt"
  "c2_1146k 8606233 models/campaign2/NAME/checkpoint.pt"
  "c2_1236k 8984b43 models/campaign2/NAME/checkpoint.pt"
  "c2_1280k 874b651 models/campaign2/NAME/checkpoint.pt"
  "scratch_4393k 874b651 models/campaign/NAME/checkpoint.pt"
)
models=(models/follower_siamese_96x72.onnx models/follower_baseline_96x72.onnx)
for row in "${ckpts[@]}"; do
  read -r name commit path <<<"$row"
  for n in siamese baseline; do
    onnx=$out/${name}_$n.onnx
    if [ ! -f "$onnx" ]; then
      git show "$commit:${path/NAME/$n}" > "$out/${name}_$n.pt"
      nice scripts/followerml.sh export "$out/${name}_$n.pt" "$onnx" --area-gain none > "$out/${name}_$n.export.log" 2>&1
    fi
    models+=("$onnx")
  done
done
settings=("0.0 1.5")
for after in 0.25 0.5 1.0; do for ratio in 1.0 1.2 1.5; do settings+=("$after $ratio"); done; done
for s in "${settings[@]}"; do
  read -r after ratio <<<"$s"
  nice scripts/followerml.sh label flight "${models[@]}" --set "measure.reacquire_after_s=$after" \
    --set "measure.reacquire_area_ratio=$ratio" --json "$out/flight_${after}_${ratio}.json" > /dev/null
done
PYTHONPATH=scripts .venv/bin/python - "$out" "${settings[@]}" <<'PY'
import json, subprocess, sys
from pathlib import Path
out, settings = Path(sys.argv[1]), [s.split() for s in sys.argv[2:]]
rows = []
for after, ratio in settings:
    for r in json.loads((out / f"flight_{after}_{ratio}.json").read_text())["models"]:
        rows.append({"model": Path(r["model"]).stem, "reacquire_after_s": float(after), "reacquire_area_ratio": float(ratio),
                     **{k: r[k] for k in ("present", "hit", "wrong", "miss", "far")}})
commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
doc = {"what": "followerml label flight on the 167 labelled webcam frames (the binary's pick: track mode, gates) "
               "over measure.reacquire_after_s x measure.reacquire_area_ratio; after_s = 0 is off",
       "commit": commit, "rows": rows}
Path("benches/reacquire/webcam_grid.json").write_text(json.dumps(doc, indent=1) + "\n")
names = list(dict.fromkeys(r["model"] for r in rows))
print("| model | " + " | ".join(f"{a} s x{q}" for a, q in settings) + " |")
print("|---" * (len(settings) + 1) + "|")
for n in names:
    cells = [f"{r['hit']} / {r['far']}" for a, q in settings for r in rows
             if r["model"] == n and r["reacquire_after_s"] == float(a) and r["reacquire_area_ratio"] == float(q)]
    print(f"| {n} | " + " | ".join(cells) + " |")
tot = [(sum(r["hit"] for r in rows if (r["reacquire_after_s"], r["reacquire_area_ratio"]) == (float(a), float(q))),
        sum(r["far"] for r in rows if (r["reacquire_after_s"], r["reacquire_area_ratio"]) == (float(a), float(q))))
       for a, q in settings]
print("| all | " + " | ".join(f"{h} / {f}" for h, f in tot) + " |")
print("wrote benches/reacquire/webcam_grid.json")
PY
