#!/usr/bin/env bash
# Cross-builds follower for the ODROID XU4 (armv7-unknown-linux-gnueabihf, NEON on via
# target-cpu=cortex-a15) and checks it under qemu-arm: the core's unit tests and a short replay
# of the bundled clip with the shipped model, against Debian trixie's armhf ONNX Runtime 1.21.
#   scripts/armv7.sh            build + test under emulation
#   scripts/armv7.sh --build    build only (target/armv7-unknown-linux-gnueabihf/release/follower)
# The sysroot (trixie armhf libc6, libstdc++6, libonnxruntime1.21 and its dependencies) is
# fetched with apt from Debian's archive into target/armv7-sysroot, never installed system-wide.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
triple=armv7-unknown-linux-gnueabihf
sysroot="$root/target/armv7-sysroot"

need=()
for p in gcc-arm-linux-gnueabihf libc6-dev-armhf-cross linux-libc-dev-armhf-cross qemu-user; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need+=("$p")
done
if [ ${#need[@]} -gt 0 ]; then
  echo "armv7: installing ${need[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
rustup target list --installed | grep -qx "$triple" || rustup target add "$triple"

if [ ! -e "$sysroot/.complete" ]; then
  echo "armv7: fetching the armhf runtime sysroot (Debian trixie) into $sysroot"
  apt_dir="$root/target/armv7-apt"
  mkdir -p "$apt_dir/lists/partial" "$apt_dir/debs" "$sysroot"
  echo "deb http://deb.debian.org/debian trixie main" > "$apt_dir/sources.list"
  o=(-o APT::Architecture=armhf -o APT::Architectures=armhf -o "Dir::State::Lists=$apt_dir/lists"
     -o "Dir::Etc::SourceList=$apt_dir/sources.list" -o Dir::Etc::SourceParts=/dev/null
     -o Dir::State::Status=/dev/null -o Debug::NoLocking=1)
  apt-get "${o[@]}" update -qq
  pkgs=$(apt-cache "${o[@]}" depends --recurse --no-recommends --no-suggests --no-conflicts \
         --no-breaks --no-replaces --no-enhances libonnxruntime1.21 | grep -v '^ ' | grep -v '^<' | sort -u)
  (cd "$apt_dir/debs" && apt-get "${o[@]}" download $pkgs 2>/dev/null)
  for deb in "$apt_dir"/debs/*.deb; do dpkg-deb -x "$deb" "$sysroot"; done
  # trixie is usr-merged: the loader is looked up at /lib/ld-linux-armhf.so.3.
  for d in lib bin sbin; do [ -e "$sysroot/$d" ] || ln -s "usr/$d" "$sysroot/$d"; done
  touch "$sysroot/.complete"
fi

echo "armv7: building release binary"
cargo build --release --target "$triple" --quiet
file "target/$triple/release/follower" 2>/dev/null || true
[ "${1:-}" = "--build" ] && exit 0

echo "armv7: unit tests under qemu-arm"
cargo test --release --target "$triple" --lib --quiet
echo "armv7: replay of the bundled clip under qemu-arm"
mkdir -p target/armv7-out
scripts/qemu-armv7.sh "target/$triple/release/follower" replay tests/fixtures/replay_clip.y4m \
  --telemetry target/armv7-out/replay.jsonl
echo "armv7: ok"
