#!/usr/bin/env bash
# The README's first command: sets up only what a replay needs (scripts/setup.sh --replay: apt
# packages, a .venv with ONNX Runtime, numpy, matplotlib and pillow, no torch; the release
# build), replays the bundled sample flight through the real binary and the shipped Siamese
# model, then reports how good the result was against the clip's ground truth (detection rate,
# localisation error of the raw fixes and of the filtered track, in cm) and writes, under
# out/demo/: overlay.gif and overlay_frames.png (what the binary saw and concluded),
# position.png (estimated against true leader position), telemetry.jsonl and overlay.y4m.
# The replay is deterministic: the same numbers every run.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh --replay
out=out/demo
video=tests/fixtures/sample_flight.y4m
mkdir -p "$out"
echo "demo: replaying $video"
target/release/follower replay "$video" --telemetry "$out/telemetry.jsonl" --overlay "$out/overlay.y4m"
echo
PYTHONPATH=scripts .venv/bin/python -m followersim.demo_report --telemetry "$out/telemetry.jsonl" \
  --truth tests/fixtures/sample_flight_truth.jsonl --overlay "$out/overlay.y4m" --out-dir "$out" \
  --config config/follower.toml --video "$video"
