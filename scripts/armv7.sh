#!/usr/bin/env bash
# Cross-builds follower for the ODROID XU4 (armv7-unknown-linux-gnueabihf, NEON on via
# target-cpu=cortex-a15, .cargo/config.toml) and checks it under qemu-arm against Debian
# trixie's armhf ONNX Runtime 1.21: the library's unit tests, `follower check` (it must find
# and load the sysroot's ONNX Runtime and run the model), and a replay of the bundled clip
# whose telemetry must match the same replay run natively on this machine.
#   scripts/armv7.sh            build + test under emulation
#   scripts/armv7.sh --build    build only (target/armv7-unknown-linux-gnueabihf/release/follower)
# The sysroot (trixie armhf libc6, libstdc++6, libonnxruntime1.21 and its dependencies) is
# fetched with apt from Debian's archive into target/armv7-sysroot, never installed
# system-wide; delete target/armv7-sysroot to fetch it again. qemu timings mean nothing.
# Model: models/follower_siamese_96x72.onnx when it exists, else a stand-in (the paper's
# Table I network with fixed pseudo-random weights, from examples/standin_model.rs).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
triple=armv7-unknown-linux-gnueabihf
sysroot="$root/target/armv7-sysroot"
out="$root/target/armv7-out"
t_start=$(date +%s)

need=()
for p in gcc-arm-linux-gnueabihf libc6-dev-armhf-cross linux-libc-dev-armhf-cross qemu-user binutils-arm-linux-gnueabihf; do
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
  rm -rf "$sysroot" "$apt_dir/debs"
  mkdir -p "$apt_dir/lists/partial" "$apt_dir/cache/archives/partial" "$apt_dir/debs" "$sysroot"
  echo "deb [signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] http://deb.debian.org/debian trixie main" > "$apt_dir/sources.list"
  # Everything apt keeps (lists, caches) goes under target/: the host's apt state is untouched.
  o=(-o APT::Sandbox::User=root -o APT::Architecture=armhf -o APT::Architectures=armhf -o "Dir::State::Lists=$apt_dir/lists"
     -o "Dir::Cache=$apt_dir/cache" -o "Dir::Etc::SourceList=$apt_dir/sources.list"
     -o Dir::Etc::SourceParts=/dev/null -o Dir::Etc::PreferencesParts=/dev/null
     -o Dir::State::Status=/dev/null -o Debug::NoLocking=1)
  apt-get "${o[@]}" update -qq
  pkgs=$(apt-cache "${o[@]}" depends --recurse --no-recommends --no-suggests --no-conflicts \
         --no-breaks --no-replaces --no-enhances libonnxruntime1.21 | grep -v '^ ' | grep -v '^<' | sort -u)
  echo "armv7: $(echo "$pkgs" | wc -w) packages: $(echo $pkgs)"
  (cd "$apt_dir/debs" && apt-get "${o[@]}" download $pkgs >/dev/null)
  ls "$apt_dir"/debs/libonnxruntime1.21_*_armhf.deb >/dev/null
  for deb in "$apt_dir"/debs/*.deb; do dpkg-deb -x "$deb" "$sysroot"; done
  # trixie is usr-merged: the loader is looked up at /lib/ld-linux-armhf.so.3.
  for d in lib bin sbin; do [ -e "$sysroot/$d" ] || ln -s "usr/$d" "$sysroot/$d"; done
  ls "$sysroot"/usr/lib/arm-linux-gnueabihf/libonnxruntime.so.1* >/dev/null
  touch "$sysroot/.complete"
fi

echo "armv7: building the release binary"
t0=$(date +%s)
cargo build --release --target "$triple" --quiet
bin="target/$triple/release/follower"
echo "armv7: built in $(( $(date +%s) - t0 )) s: $(file -b "$bin" | cut -d, -f1-3)"
glibc=$(arm-linux-gnueabihf-objdump -T "$bin" | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -1)
echo "armv7: needs $glibc on the board; NEEDED: $(arm-linux-gnueabihf-readelf -d "$bin" | sed -n 's/.*Shared library: \[\(.*\)\]/\1/p' | tr '\n' ' ')"
[ "${1:-}" = "--build" ] && exit 0

echo "armv7: library unit tests under qemu-arm"
t0=$(date +%s)
mkdir -p "$out"
# qemu-user lacks the TCGETS2 ioctl, so serial ports never open under emulation (a qemu limit,
# not the code's): tests with "serial_port" in their name are skipped here and run natively.
# The runner also sets FOLLOWER_QEMU=1 for tests that want to detect emulation themselves.
if ! cargo test --release --target "$triple" --lib --quiet -- --skip serial_port > "$out/unit.txt" 2>&1; then
  tail -40 "$out/unit.txt"; echo "armv7: unit tests FAILED under qemu-arm"; exit 1
fi
echo "armv7: unit tests passed in $(( $(date +%s) - t0 )) s: $(grep '^test result' "$out/unit.txt" | tail -1)"

mkdir -p "$out"
model="$root/models/follower_siamese_96x72.onnx"
if [ ! -f "$model" ]; then
  model="$out/standin_table1.onnx"
  cargo run --quiet --release --example standin_model -- "$model"
  echo "armv7: no trained model in models/; using the stand-in $model (Table I, random weights)"
fi

echo "armv7: follower check under qemu-arm (no camera, no serial port here: those two must FAIL)"
set +e
scripts/qemu-armv7.sh "$bin" check --model "$model" --timeout-s 1 > "$out/check.txt" 2> "$out/check.err"
rc=$?
set -e
cat "$out/check.txt"
[ "$rc" = 1 ] || { echo "armv7: check exited $rc, expected 1"; cat "$out/check.err"; exit 1; }
grep -q '^PASS  onnxruntime  version 1\.2[1-9]' "$out/check.txt" || { echo "armv7: the sysroot's ONNX Runtime 1.21 was not the one loaded"; cat "$out/check.err"; exit 1; }
grep -q '^PASS  model ' "$out/check.txt" || { echo "armv7: the model did not run under qemu"; cat "$out/check.err"; exit 1; }
grep -q 'onnxruntime.*armv7-sysroot/usr/lib/arm-linux-gnueabihf/libonnxruntime' "$out/check.txt" || { echo "armv7: ONNX Runtime did not come from the armhf sysroot"; exit 1; }

echo "armv7: replay of the bundled clip under qemu-arm, and natively for comparison"
t0=$(date +%s)
scripts/qemu-armv7.sh "$bin" replay tests/fixtures/replay_clip.y4m --model "$model" --no-progress \
  --telemetry "$out/replay_armv7.jsonl" > "$out/replay_armv7.txt" 2> "$out/replay_armv7.err" \
  || { grep -v '^Schema error\|^$' "$out/replay_armv7.err"; echo "armv7: replay FAILED under qemu-arm"; exit 1; }
# Debian's armhf ONNX Runtime links the shared libonnx, whose operator schemas are registered
# twice at load: several hundred harmless "Schema error" lines on stderr.
echo "armv7: replay: $(grep -c '^Schema error' "$out/replay_armv7.err" || true) 'Schema error' lines from libonnx at load (harmless), $(tail -n +1 "$out/replay_armv7.txt" | grep -m1 'detection rate' || true)"
echo "armv7: qemu replay took $(( $(date +%s) - t0 )) s (emulated: not a timing)"
cargo build --release --quiet
target/release/follower replay tests/fixtures/replay_clip.y4m --model "$model" --no-progress \
  --telemetry "$out/replay_native.jsonl" > "$out/replay_native.txt" 2>/dev/null
python3 scripts/compare_telemetry.py "$out/replay_native.jsonl" "$out/replay_armv7.jsonl"
echo "armv7: ok in $(( $(date +%s) - t_start )) s"
