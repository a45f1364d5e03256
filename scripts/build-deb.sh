#!/usr/bin/env bash
# Builds the follower Debian package with dpkg-deb (no debhelper, no cargo-deb: every file
# and maintainer script is spelled out here).
#   scripts/build-deb.sh [--model FILE.onnx] [--out DIR] [amd64|armhf]
# armhf: the ODROID XU4 (scripts/armv7.sh --build cross-compiles it); amd64: a PC or a
# simulator host. Default: the build machine's architecture. Output:
# DIR/follower_VERSION_ARCH.deb (DIR defaults to target/deb).
#
# The package holds:
#   /usr/bin/follower                           the binary, stripped
#   /usr/share/follower/*.onnx, *.md            the model(s) and their model cards
#   /etc/follower/follower.toml                 the config (a conffile: kept across upgrades),
#                                               model path -> /usr/share/follower/...,
#                                               recorder dir -> /var/lib/follower/flights
#   /lib/systemd/system/follower.service        the hardened unit (config/follower.service)
#   /lib/udev/rules.d/60-follower.rules         V4L2 devices as systemd units (dev-video0.device)
#   /usr/share/doc/follower/                    README.md, copyright, changelog.gz
#   /usr/share/man/man1/follower.1.gz           the manual page
# and the maintainer scripts: postinst (system user `follower` in groups video and dialout,
# daemon-reload, enable), prerm (stop on removal), postrm (daemon-reload; purge forgets the
# unit's state; recorded flights are kept).
#
# Dependencies: libc6 (>= the newest GLIBC_ symbol version the binary uses) and libgcc-s1
# (its only NEEDED libraries). ONNX Runtime is loaded at run time (dlopen), so it is not a
# NEEDED library:
# - armhf: `Depends: libonnxruntime1.21`. There is no other ONNX Runtime for armv7 (no PyPI
#   wheel), and Debian trixie / Ubuntu 25.04+ package it, so apt installs it with the package.
# - amd64: `Recommends: libonnxruntime1.21`: on Debian 12 / Ubuntu 22.04-24.04 (no package)
#   the PyPI wheel's libonnxruntime.so.1.NN works too; point inference.onnxruntime_library or
#   ORT_DYLIB_PATH at it. `follower check` says which library it loaded.
#
# With --model, that file is shipped instead of models/*.onnx (CI uses a stand-in while no
# trained model is committed; the package description then says it must not fly).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)

arch=$(dpkg --print-architecture)
model_arg=""
out="$root/target/deb"
while [ $# -gt 0 ]; do
  case "$1" in
    --model) model_arg=$(realpath "$2"); shift 2 ;;
    --out) mkdir -p "$2"; out=$(realpath "$2"); shift 2 ;;
    amd64|armhf) arch=$1; shift ;;
    -h|--help) sed -n '2,33p' "$0"; exit 0 ;;
    *) echo "build-deb: unknown argument $1 (want [--model F] [--out DIR] amd64|armhf)" >&2; exit 2 ;;
  esac
done

version=$(sed -n 's/^version *= *"\(.*\)"/\1/p' Cargo.toml | head -1)
[ -n "$version" ] || { echo "build-deb: no version in Cargo.toml" >&2; exit 1; }
# Reproducible: file times and the binary's build stamp come from the last commit.
export SOURCE_DATE_EPOCH="${SOURCE_DATE_EPOCH:-$(git log -1 --format=%ct 2>/dev/null || date +%s)}"

case "$arch" in
  amd64)
    [ "$(uname -m)" = x86_64 ] || { echo "build-deb: amd64 is built natively on x86_64 only" >&2; exit 1; }
    cargo build --release --quiet
    bin=target/release/follower; tools=""; ;;
  armhf)
    scripts/armv7.sh --build >/dev/null
    bin=target/armv7-unknown-linux-gnueabihf/release/follower; tools="arm-linux-gnueabihf-" ;;
esac

# Models: --model, else every models/*.onnx.
models=()
standin=0
if [ -n "$model_arg" ]; then
  models=("$model_arg")
  case "$(basename "$model_arg")" in *standin*) standin=1 ;; esac
else
  shopt -s nullglob
  models=(models/*.onnx)
  shopt -u nullglob
fi
[ ${#models[@]} -gt 0 ] || { echo "build-deb: no models/*.onnx to package (train and export one, or pass --model FILE)" >&2; exit 1; }

stage="$out/stage-$arch"
rm -rf "$stage"
mkdir -p "$stage/DEBIAN" "$stage/usr/bin" "$stage/usr/share/follower" "$stage/etc/follower" \
  "$stage/lib/systemd/system" "$stage/lib/udev/rules.d" "$stage/usr/share/doc/follower"

install -m 0755 "$bin" "$stage/usr/bin/follower"
"${tools}strip" --strip-unneeded --remove-section=.comment --remove-section=.note "$stage/usr/bin/follower"

# The config names one model: the one whose file name inference.model has, else the first.
cfg_model=$(sed -n '/^\[inference\]/,/^\[/s/^model *= *"\(.*\)"/\1/p' config/follower.toml | head -1)
ship_model=$(basename "${models[0]}")
for m in "${models[@]}"; do
  install -m 0644 "$m" "$stage/usr/share/follower/"
  card="${m%.onnx}.md"
  [ -f "$card" ] && install -m 0644 "$card" "$stage/usr/share/follower/"
  [ "$(basename "$m")" = "$(basename "$cfg_model")" ] && ship_model=$(basename "$m")
done
if [ "$standin" = 1 ]; then
  cat > "$stage/usr/share/follower/${ship_model%.onnx}.md" <<EOF
# Stand-in model: NOT FOR FLIGHT

$ship_model is the paper's Table I network with fixed pseudo-random weights
(examples/standin_model.rs): the shape and cost of the real model, none of its skill. It is
in this package only because no trained model was committed when the package was built (CI).
EOF
  chmod 0644 "$stage/usr/share/follower/${ship_model%.onnx}.md"
fi

# Config: model -> /usr/share/follower/<name>, recorder dir -> /var/lib/follower/flights
# (the unit's StateDirectory, the only folder it may write). Keys are matched inside their
# sections only.
awk -v model="/usr/share/follower/$ship_model" -v dir="/var/lib/follower/flights" '
  /^\[/ { section = $0 }
  section == "[inference]" && /^model *=/ { print "model = \"" model "\""; m++; next }
  section == "[recorder]" && /^dir *=/ { print "dir = \"" dir "\""; d++; next }
  { print }
  END { if (m != 1 || d != 1) { print "build-deb: expected one inference.model and one recorder.dir line" > "/dev/stderr"; exit 1 } }
' config/follower.toml > "$stage/etc/follower/follower.toml"
chmod 0644 "$stage/etc/follower/follower.toml"
python3 - "$stage/etc/follower/follower.toml" "/usr/share/follower/$ship_model" <<'EOF'
import sys, tomllib
c = tomllib.load(open(sys.argv[1], "rb"))
assert c["inference"]["model"] == sys.argv[2], c["inference"]
assert c["recorder"]["dir"] == "/var/lib/follower/flights", c["recorder"]
EOF

install -m 0644 config/follower.service "$stage/lib/systemd/system/follower.service"
cat > "$stage/lib/udev/rules.d/60-follower.rules" <<'EOF'
# Installed by the follower package: make V4L2 capture devices systemd device units
# (dev-video0.device), so that follower.service can wait for the camera at boot
# (After=/Wants=dev-video0.device). systemd tags tty devices itself, not video4linux ones.
SUBSYSTEM=="video4linux", KERNEL=="video[0-9]*", TAG+="systemd"
EOF
chmod 0644 "$stage/lib/udev/rules.d/60-follower.rules"

doc="$stage/usr/share/doc/follower"
if [ -f README.md ]; then
  install -m 0644 README.md "$doc/README.md"
else
  cat > "$doc/README.md" <<'EOF'
# follower

Vision-based quadcopter formation control: follow a leader with a webcam, an ONNX
segmentation CNN, a Kalman filter and MAVLink velocity setpoints.

- `follower check` — preflight: config, ONNX Runtime, model, camera, serial port, autopilot
  heartbeat, recorder space, clock. Run it before every flight.
- `systemctl status follower`, `journalctl -u follower` — the service and its log.
- Config: /etc/follower/follower.toml. Recorded flights: /var/lib/follower/flights
  (`follower replay FOLDER/frames.y4m` replays one).
EOF
  chmod 0644 "$doc/README.md"
fi
year=$(date -u -d "@$SOURCE_DATE_EPOCH" +%Y)
cat > "$doc/copyright" <<EOF
Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/
Upstream-Name: follower
Source: https://example.org/follower

Files: *
Copyright: $year follower contributors
License: MIT

License: MIT
 Permission is hereby granted, free of charge, to any person obtaining a copy of this
 software and associated documentation files (the "Software"), to deal in the Software
 without restriction, including without limitation the rights to use, copy, modify, merge,
 publish, distribute, sublicense, and/or sell copies of the Software, and to permit persons
 to whom the Software is furnished to do so, subject to the following conditions:
 .
 The above copyright notice and this permission notice shall be included in all copies or
 substantial portions of the Software.
 .
 THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR IMPLIED,
 INCLUDING BUT NOT LIMITED TO THE WARRANTIES OF MERCHANTABILITY, FITNESS FOR A PARTICULAR
 PURPOSE AND NONINFRINGEMENT. IN NO EVENT SHALL THE AUTHORS OR COPYRIGHT HOLDERS BE LIABLE
 FOR ANY CLAIM, DAMAGES OR OTHER LIABILITY, WHETHER IN AN ACTION OF CONTRACT, TORT OR
 OTHERWISE, ARISING FROM, OUT OF OR IN CONNECTION WITH THE SOFTWARE OR THE USE OR OTHER
 DEALINGS IN THE SOFTWARE.
EOF
chmod 0644 "$doc/copyright"
maint="${DEB_MAINTAINER:-follower maintainers <follower@example.org>}"
{
  echo "follower ($version) unstable; urgency=medium"
  echo
  echo "  * Package built from the follower repository (scripts/build-deb.sh)."
  echo
  echo " -- $maint  $(date -u -R -d "@$SOURCE_DATE_EPOCH")"
} | gzip -9n > "$doc/changelog.gz"
chmod 0644 "$doc/changelog.gz"

mkdir -p "$stage/usr/share/man/man1"
sed "s/@VERSION@/$version/" <<'MAN' | gzip -9n > "$stage/usr/share/man/man1/follower.1.gz"
.TH FOLLOWER 1 "" "follower @VERSION@" "User Commands"
.SH NAME
follower \- vision-based quadcopter formation control
.SH SYNOPSIS
.B follower check
[\fB\-\-config\fR \fIFILE\fR] [\fB\-\-timeout\-s\fR \fISECONDS\fR]
.br
.B follower fly
[\fB\-\-config\fR \fIFILE\fR] [\fB\-\-source\fR \fISOURCE\fR] [\fB\-\-link\fR \fIADDRESS\fR] [\fB\-\-engage\fR]
.br
.B follower replay
\fIVIDEO\fR [\fB\-\-telemetry\fR \fIOUT.jsonl\fR] [\fB\-\-overlay\fR \fIOUT.y4m\fR]
.SH DESCRIPTION
One quadcopter follows another with a webcam: an ONNX segmentation network finds the
leader in each frame, a Kalman filter tracks it, and MAVLink velocity setpoints keep the
formation.
.TP
.B check
Preflight: config, ONNX Runtime, model, camera, serial port, autopilot heartbeat,
recorder space and clock, one PASS/FAIL/SKIP line each; exit status 1 on any FAIL.
.TP
.B fly
The flight loop (what follower.service runs).
.TP
.B replay
Runs a recorded video, such as a recorded flight, through the flight core.
.PP
Each command takes \fB\-\-help\fR.
.SH FILES
.TP
.I /etc/follower/follower.toml
The configuration; every key is documented in it.
.TP
.I /usr/share/follower/
The segmentation model and its model card.
.TP
.I /var/lib/follower/flights/
Recorded flights.
.SH SEE ALSO
.BR systemctl (1),
.BR journalctl (1),
.I /usr/share/doc/follower/README.md
MAN
chmod 0644 "$stage/usr/share/man/man1/follower.1.gz"

# Dependencies from the binary itself.
glibc=$("${tools}objdump" -T "$stage/usr/bin/follower" | grep -o 'GLIBC_[0-9][0-9.]*' | sed 's/GLIBC_//' | sort -uV | tail -1)
needed=$("${tools}readelf" -d "$stage/usr/bin/follower" | sed -n 's/.*Shared library: \[\(.*\)\]/\1/p' | sort -u)
deps="libc6 (>= $glibc)"
for lib in $needed; do
  case "$lib" in
    libc.so.6|libm.so.6|libdl.so.2|libpthread.so.0|librt.so.1|ld-linux*) ;;
    libgcc_s.so.1) deps="$deps, libgcc-s1" ;;
    *) echo "build-deb: unexpected NEEDED library $lib: add its package to Depends" >&2; exit 1 ;;
  esac
done
deps="$deps, adduser"
case "$arch" in
  armhf) deps="$deps, libonnxruntime1.21"; recommends="" ;;
  amd64) recommends="libonnxruntime1.21" ;;
esac

description="vision-based quadcopter formation control (follow a leader)"
long=" One quadcopter follows another with a webcam: an ONNX segmentation CNN finds
 the leader, a Kalman filter tracks it, and MAVLink velocity setpoints (PX4
 OFFBOARD or ArduPilot GUIDED) keep the formation. It runs headless as the
 systemd service follower.service; \`follower check\` is the preflight."
if [ "$standin" = 1 ]; then
  long="$long
 .
 THIS BUILD CARRIES A STAND-IN MODEL WITH RANDOM WEIGHTS (CI): NOT FOR
 FLIGHT."
fi

cat > "$stage/DEBIAN/postinst" <<'EOF'
#!/bin/sh
# follower postinst: system user, udev rule, systemd unit.
set -e
if [ "$1" = "configure" ]; then
    if ! getent passwd follower >/dev/null; then
        adduser --system --group --home /var/lib/follower --no-create-home --quiet follower
    fi
    # Only the camera and the serial port: video, dialout.
    for g in video dialout; do
        if getent group "$g" >/dev/null; then
            adduser --quiet follower "$g" >/dev/null
        fi
    done
    if [ -d /run/udev ] && command -v udevadm >/dev/null; then
        udevadm control --reload-rules || true
        udevadm trigger --subsystem-match=video4linux --action=add || true
    fi
fi
if [ "$1" = "configure" ] || [ "$1" = "abort-upgrade" ] || [ "$1" = "abort-deconfigure" ] || [ "$1" = "abort-remove" ]; then
    if command -v deb-systemd-helper >/dev/null; then
        deb-systemd-helper unmask follower.service >/dev/null || true
        if deb-systemd-helper --quiet was-enabled follower.service; then
            deb-systemd-helper enable follower.service >/dev/null || true
        else
            deb-systemd-helper update-state follower.service >/dev/null || true
        fi
    fi
    if [ -d /run/systemd/system ]; then
        systemctl --system daemon-reload >/dev/null || true
    fi
    if [ "$1" = "configure" ]; then
        echo "follower: enabled (starts at boot). Run 'follower check --config /etc/follower/follower.toml'," \
             "then 'systemctl restart follower' to start it now."
    fi
fi
exit 0
EOF
cat > "$stage/DEBIAN/prerm" <<'EOF'
#!/bin/sh
# follower prerm: stop the service when the package is removed (not on upgrade: a new
# version starts on the next boot or `systemctl restart follower`).
set -e
if [ "$1" = "remove" ] && [ -d /run/systemd/system ] && command -v deb-systemd-invoke >/dev/null; then
    deb-systemd-invoke stop follower.service >/dev/null || true
fi
exit 0
EOF
cat > "$stage/DEBIAN/postrm" <<'EOF'
#!/bin/sh
# follower postrm: forget the unit. The user `follower` and the recorded flights in
# /var/lib/follower/flights are kept (remove them by hand: they are the next replay tests).
set -e
if [ -d /run/systemd/system ]; then
    systemctl --system daemon-reload >/dev/null || true
fi
if [ "$1" = "remove" ] && command -v deb-systemd-helper >/dev/null; then
    deb-systemd-helper mask follower.service >/dev/null || true
fi
if [ "$1" = "purge" ] && command -v deb-systemd-helper >/dev/null; then
    deb-systemd-helper purge follower.service >/dev/null || true
    deb-systemd-helper unmask follower.service >/dev/null || true
fi
if [ "$1" = "remove" ] || [ "$1" = "purge" ]; then
    if [ -d /run/udev ] && command -v udevadm >/dev/null; then
        udevadm control --reload-rules || true
    fi
fi
exit 0
EOF
chmod 0755 "$stage/DEBIAN/postinst" "$stage/DEBIAN/prerm" "$stage/DEBIAN/postrm"
echo "/etc/follower/follower.toml" > "$stage/DEBIAN/conffiles"

# Directories 0755, file times from SOURCE_DATE_EPOCH.
find "$stage" -type d -exec chmod 0755 {} +
(cd "$stage" && find . -type f ! -path './DEBIAN/*' -printf '%P\0' | sort -z | xargs -0 md5sum) > "$stage/DEBIAN/md5sums"
chmod 0644 "$stage/DEBIAN/md5sums" "$stage/DEBIAN/conffiles"
size=$(du -sk --exclude=DEBIAN "$stage" | cut -f1)
{
  echo "Package: follower"
  echo "Version: $version"
  echo "Architecture: $arch"
  echo "Maintainer: $maint"
  echo "Installed-Size: $size"
  echo "Depends: $deps"
  [ -n "$recommends" ] && echo "Recommends: $recommends"
  echo "Section: misc"
  echo "Priority: optional"
  echo "Description: $description"
  echo "$long"
} > "$stage/DEBIAN/control"
chmod 0644 "$stage/DEBIAN/control"
find "$stage" -exec touch -h -d "@$SOURCE_DATE_EPOCH" {} +

deb="$out/follower_${version}_${arch}.deb"
dpkg-deb --root-owner-group -Zxz --build "$stage" "$deb" >/dev/null
echo "build-deb: $deb ($(du -h "$deb" | cut -f1); libc6 >= $glibc; Depends: $deps${recommends:+; Recommends: $recommends})"
