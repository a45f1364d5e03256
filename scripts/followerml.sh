#!/usr/bin/env bash
# Runs the training CLI with the repository's venv: scripts/followerml.sh <command> [args].
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="${PYTHON:-$root/.venv/bin/python}"
cd "$root"
PYTHONPATH="$root/scripts${PYTHONPATH:+:$PYTHONPATH}" exec "$py" -m followerml "$@"
