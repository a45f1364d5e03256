#!/usr/bin/env bash
# Cargo runner for armv7 test binaries: runs them under qemu-arm against the armhf sysroot that
# scripts/armv7.sh unpacked (Debian trixie's libc and libonnxruntime1.21), with ONNX Runtime
# found at its system path inside that sysroot.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
sysroot="$root/target/armv7-sysroot"
[ -d "$sysroot/usr/lib/arm-linux-gnueabihf" ] || { echo "qemu-armv7: no sysroot at $sysroot; run scripts/armv7.sh" >&2; exit 2; }
ort=$(ls "$sysroot"/usr/lib/arm-linux-gnueabihf/libonnxruntime.so.1.* | head -1)
export ORT_DYLIB_PATH="${ort#$sysroot}"
export QEMU_LD_PREFIX="$sysroot"
exec qemu-arm -L "$sysroot" "$@"
