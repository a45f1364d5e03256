#!/usr/bin/env bash
# The README's first command: sets up everything (scripts/setup.sh), then replays the bundled
# sample flight through the real binary and the shipped Siamese model, writing per-frame
# telemetry and an overlay video under out/demo/.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
mkdir -p out/demo
target/release/follower replay tests/fixtures/sample_flight.y4m \
  --telemetry out/demo/telemetry.jsonl --overlay out/demo/overlay.y4m
echo "demo: telemetry in out/demo/telemetry.jsonl, overlay video in out/demo/overlay.y4m"
