#!/usr/bin/env bash
# Runs every test of the project: the Rust unit, property and end-to-end tests (cargo test),
# the Python training-pipeline, simulator and peer tests (pytest), and the on-the-drone checks
# (scripts/deploy-check.sh: the armv7 cross build with its tests and a replay under qemu-arm,
# the .deb packages, the systemd unit). It first runs scripts/setup.sh (apt packages, .venv), so
# it works on a fresh clone. Exit code is non-zero if any suite fails.
# FOLLOWER_SKIP_DEPLOY=1 skips the on-the-drone checks (about 10 minutes cold).
set -euo pipefail
cd "$(dirname "$0")/.."
FOLLOWER_SKIP_BUILD=1 scripts/setup.sh
export FOLLOWER_VENV="$PWD/.venv"
status=0
echo "== cargo test"
cargo test --quiet 2>&1 || status=1
echo "== pytest scripts/tests"
.venv/bin/python -m pytest -q scripts/tests 2>&1 || status=1
if [ "${FOLLOWER_SKIP_DEPLOY:-0}" != 1 ]; then
  echo "== scripts/deploy-check.sh"
  scripts/deploy-check.sh 2>&1 || status=1
fi
exit $status
