#!/usr/bin/env bash
# Sets up follower on a fresh Debian/Ubuntu machine of this kind, idempotently:
#   1. Debian packages (libclang for the v4l bindings, pkg-config, python3-venv for the venv
#      below: Debian's python3 has no ensurepip without it; socat for the serial tests);
#   2. a local Python venv in .venv with the pinned scripts/requirements.txt (training,
#      evaluation, the pymavlink peer, tests, and the replay set below);
#   3. the release build of the `follower` binary.
#
#   scripts/setup.sh            everything (scripts/test.sh, so .ci/run, uses this)
#   scripts/setup.sh --replay   only what a replay needs (scripts/demo.sh uses this): the venv
#                               gets scripts/requirements-replay.txt alone, the onnxruntime wheel
#                               whose shared library the binary loads at run time plus numpy,
#                               matplotlib and pillow for the demo's report; no torch, no socat.
#
# Re-running it is cheap: each step is skipped when its result is already there and current
# (a stamp per requirements set in .venv). The full mode works on top of a replay-only venv,
# adding the rest; a full venv satisfies --replay as it is.
# Set FOLLOWER_SKIP_APT=1 to skip step 1 (e.g. without root), FOLLOWER_SKIP_BUILD=1 to skip 3.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)

mode=full
case "${1:-}" in
  "") ;;
  --replay) mode=replay ;;
  -h | --help) sed -n '2,18p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
  *) echo "setup: unknown option '$1' (use --replay, or nothing for everything)" >&2; exit 2 ;;
esac

apt_packages=(libclang-dev pkg-config python3-venv)
# g++: the fuzz crate's libFuzzer (checked by scripts/test.sh).
[ "$mode" = replay ] || apt_packages+=(socat g++)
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

# The test command's lint gates (cargo fmt --check, cargo clippy): rustup components.
if [ "$mode" != replay ] && command -v rustup >/dev/null; then
  for c in rustfmt clippy; do
    rustup component list --installed 2>/dev/null | grep -q "^$c" || { echo "setup: rustup component add $c"; rustup component add "$c"; }
  done
fi

# Each set is installed only when its files changed since its last successful install. The
# full set includes the replay set (`-r requirements-replay.txt`), so its stamp hashes both, and
# a full install stamps the replay set too.
replay_req=scripts/requirements-replay.txt
full_req=scripts/requirements.txt
replay_stamp=.venv/.requirements-replay.sha256
full_stamp=.venv/.requirements.sha256
replay_want=$(cat "$replay_req" | sha256sum | cut -d' ' -f1)
full_want=$(cat "$full_req" "$replay_req" | sha256sum | cut -d' ' -f1)
if [ "$mode" = replay ]; then
  req=$replay_req stamp=$replay_stamp want=$replay_want
  what="the replay set (onnxruntime, numpy, matplotlib, pillow: about 300 MB, half a minute)"
else
  req=$full_req stamp=$full_stamp want=$full_want
  what="everything (torch is large: a few minutes)"
fi
if [ ! -x .venv/bin/python ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: installing Python packages into .venv: $what"
  if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
    .venv/bin/python -m pip install -q --upgrade pip
  fi
  .venv/bin/python -m pip install -q -r "$req"
  echo "$want" > "$stamp"
  [ "$mode" = replay ] || echo "$replay_want" > "$replay_stamp"
fi

if [ "${FOLLOWER_SKIP_BUILD:-0}" != 1 ]; then
  echo "setup: building follower (release)"
  cargo build --release --quiet
fi
echo "setup: done ($mode, $root)"
