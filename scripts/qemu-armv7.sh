#!/usr/bin/env bash
# Cargo runner for armv7 binaries (.cargo/config.toml): runs them under qemu-arm against the
# armhf sysroot that scripts/armv7.sh unpacked (Debian trixie's libc and libonnxruntime1.21).
#
# ONNX Runtime is named by ORT_DYLIB_PATH with its *host* path inside the sysroot: qemu-user
# 7.2's -L prefix redirects open() but not statx(), so a sysroot-relative path such as
# /usr/lib/arm-linux-gnueabihf/libonnxruntime.so.1.21 opens but "does not exist" for
# Path::is_file(); the host path is seen by both (open() falls back to it). Without it the
# discovery would pick the x86_64 wheel in .venv first. The library's own dependencies
# (libstdc++, protobuf, ...) are found by the emulated loader through -L.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
sysroot="$root/target/armv7-sysroot"
[ -e "$sysroot/.complete" ] || { echo "qemu-armv7: no sysroot at $sysroot; run scripts/armv7.sh" >&2; exit 2; }
ort=$(ls "$sysroot"/usr/lib/arm-linux-gnueabihf/libonnxruntime.so.1.* | sort -V | tail -1)
export ORT_DYLIB_PATH="$ort"
export QEMU_LD_PREFIX="$sysroot"
# For tests that cannot run under emulation (serial ports: qemu-user has no TCGETS2).
export FOLLOWER_QEMU=1
exec qemu-arm -L "$sysroot" "$@"
