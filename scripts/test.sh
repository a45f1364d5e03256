#!/usr/bin/env bash
# Runs every test of the project: the Rust unit, property and end-to-end tests (cargo test),
# the Python training-pipeline, simulator and peer tests (pytest), and the on-the-drone checks
# (scripts/deploy-check.sh: the armv7 cross build with its tests and a replay under qemu-arm,
# the .deb packages, the systemd unit). It first runs scripts/setup.sh (apt packages, .venv), so
# it works on a fresh clone. Exit code is non-zero if any suite fails.
# Lint gates first (issue 14.7): cargo fmt --check, cargo clippy --all-targets -D warnings, the
# benches built (cargo bench --no-run) and the fuzz crate checked (its own target folder inside
# the clone: target/fuzz-check).
# FOLLOWER_SKIP_DEPLOY=1 skips the on-the-drone checks (about 10 minutes cold).
set -euo pipefail
cd "$(dirname "$0")/.."
FOLLOWER_SKIP_BUILD=1 scripts/setup.sh
export FOLLOWER_VENV="$PWD/.venv"
status=0
echo "== cargo fmt --check, clippy -D warnings, benches and fuzz crate build"
for tool in rustfmt cargo-clippy; do
  command -v "$tool" >/dev/null || { echo "test: $tool missing (rustup component add rustfmt clippy)"; status=1; }
done
cargo fmt --check >/dev/null || { echo "test: cargo fmt --check failed (run cargo fmt)"; status=1; }
cargo clippy --all-targets --quiet -- -D warnings 2>&1 || status=1
cargo bench --no-run --quiet 2>&1 || status=1
CARGO_TARGET_DIR=target/fuzz-check cargo check --quiet --manifest-path fuzz/Cargo.toml 2>&1 || status=1
echo "== cargo test"
cargo test --quiet --no-fail-fast 2>&1 || status=1
echo "== pytest scripts/tests"
.venv/bin/python -m pytest -q scripts/tests 2>&1 || status=1
if [ "${FOLLOWER_SKIP_DEPLOY:-0}" != 1 ]; then
  echo "== scripts/deploy-check.sh"
  scripts/deploy-check.sh 2>&1 || status=1
fi
exit $status
