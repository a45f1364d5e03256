#!/usr/bin/env bash
# Sets up everything follower needs on a fresh Debian/Ubuntu machine of this kind, idempotently:
#   1. Debian packages (libclang for the v4l bindings, socat for the serial tests, pkg-config,
#      python3-venv for the venv below: Debian's python3 has no ensurepip without it);
#   2. a local Python venv in .venv with the pinned scripts/requirements.txt (training,
#      evaluation, the pymavlink peer, and the onnxruntime wheel whose shared library the Rust
#      binary loads at run time);
#   3. the release build of the `follower` binary.
# Re-running it is cheap: each step is skipped when its result is already there and current.
# Set FOLLOWER_SKIP_APT=1 to skip step 1 (e.g. without root), FOLLOWER_SKIP_BUILD=1 to skip 3.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)

apt_packages=(libclang-dev pkg-config socat python3-venv)
if [ "${FOLLOWER_SKIP_APT:-0}" != 1 ]; then
  missing=()
  for p in "${apt_packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "setup: installing Debian packages: ${missing[*]}"
    sudo_cmd=""
    [ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
    $sudo_cmd apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq "${missing[@]}" >/dev/null
  fi
fi

# The venv is rebuilt only when requirements.txt changed since the last successful install.
req=scripts/requirements.txt
stamp=.venv/.requirements.sha256
want=$(sha256sum "$req" | cut -d' ' -f1)
if [ ! -x .venv/bin/python ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: installing Python packages into .venv (torch is large: a minute or two)"
  python3 -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -r "$req"
  echo "$want" > "$stamp"
fi

if [ "${FOLLOWER_SKIP_BUILD:-0}" != 1 ]; then
  echo "setup: building follower (release)"
  cargo build --release --quiet
fi
echo "setup: done ($root)"
