#!/usr/bin/env bash
# Runs every test of the project: the Rust unit, property and end-to-end tests (cargo test) and
# the Python training-pipeline and peer tests (pytest). It first runs scripts/setup.sh (apt
# packages, .venv), so it works on a fresh clone. Exit code is non-zero if any suite fails.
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
