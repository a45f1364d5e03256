#!/usr/bin/env bash
# CI step for "on the drone" (issue 6): everything that can be checked without the board.
#   1. scripts/armv7.sh: the XU4 cross build, the library's unit tests under qemu-arm,
#      `follower check` under qemu-arm against Debian trixie's armhf ONNX Runtime 1.21, and a
#      replay of the bundled clip whose telemetry must match the same replay run natively;
#   2. the armhf and amd64 .debs (scripts/build-deb.sh), inspected: dpkg-deb --info and
#      --contents against the expected file list, the conffile, the rewritten config, lintian
#      (errors fail, warnings are printed), and the maintainer scripts run against stub
#      commands (system user, groups, enable);
#   3. the unit: `systemd-analyze verify` in a staging root holding the packaged binary, and
#      `systemd-analyze security` (printed; anything worse than "OK" fails).
# Packages go to target/deploy-check/deb/. While models/ holds no trained model they carry
# the stand-in (Table I, random weights) and say so in their description.
# Warm build cache: a few minutes on 2 cores; cold: under ~10 (the armv7 build is ~4).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
work="$root/target/deploy-check"
mkdir -p "$work"
t_all=$(date +%s)
# One build stamp for every build below (the binary embeds it): no rebuild between steps.
export SOURCE_DATE_EPOCH="${SOURCE_DATE_EPOCH:-$(git log -1 --format=%ct 2>/dev/null || date +%s)}"
step() { echo; echo "== deploy-check: $*"; }
fail() { echo "deploy-check: FAIL: $*" >&2; exit 1; }

step "armv7 build, unit tests, preflight and replay under qemu-arm"
t0=$(date +%s)
scripts/armv7.sh
t_armv7=$(( $(date +%s) - t0 ))

model_args=()
if [ ! -f models/follower_siamese_96x72.onnx ]; then
  cargo run --quiet --release --example standin_model -- "$work/follower_standin_96x72.onnx"
  model_args=(--model "$work/follower_standin_96x72.onnx")
  echo "deploy-check: no trained model in models/: packaging the stand-in (not for flight)"
fi

step "Debian packages"
if ! command -v lintian >/dev/null; then
  echo "deploy-check: installing lintian"
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends lintian >/dev/null) \
    || echo "deploy-check: lintian not available; dpkg-deb inspection only"
fi
t0=$(date +%s)
for arch in armhf amd64; do
  scripts/build-deb.sh "${model_args[@]}" --out "$work/deb" "$arch"
done
t_deb=$(( $(date +%s) - t0 ))

version=$(sed -n 's/^version *= *"\(.*\)"/\1/p' Cargo.toml | head -1)
for arch in armhf amd64; do
  deb="$work/deb/follower_${version}_${arch}.deb"
  step "inspect $(basename "$deb") ($(du -h "$deb" | cut -f1))"
  dpkg-deb --info "$deb"
  dpkg-deb --contents "$deb" | tee "$work/contents-$arch.txt"
  for f in ./usr/bin/follower ./etc/follower/follower.toml ./lib/systemd/system/follower.service \
           ./lib/udev/rules.d/60-follower.rules ./usr/share/doc/follower/copyright \
           ./usr/share/doc/follower/README.md ./usr/share/doc/follower/changelog.gz ./usr/share/man/man1/follower.1.gz; do
    awk '{print $6}' "$work/contents-$arch.txt" | grep -qx "$f" || fail "$arch: $f is not in the package"
  done
  awk '{print $6}' "$work/contents-$arch.txt" | grep -q '^\./usr/share/follower/.*\.onnx$' || fail "$arch: no model in /usr/share/follower"
  grep -q 'root/root.*\./usr/bin/follower$' "$work/contents-$arch.txt" || fail "$arch: files must be owned by root"
  x=$(mktemp -d)
  dpkg-deb --ctrl-tarfile "$deb" | tar -x -C "$x"
  [ "$(cat "$x/conffiles")" = "/etc/follower/follower.toml" ] || fail "$arch: conffiles"
  grep -q "^Architecture: $arch$" "$x/control" || fail "$arch: Architecture"
  grep -q '^Depends: libc6 (>= 2\.[0-9]*)' "$x/control" || fail "$arch: Depends has no libc6 version"
  if [ "$arch" = armhf ]; then grep -q '^Depends:.*libonnxruntime1\.21' "$x/control" || fail "armhf must depend on libonnxruntime1.21"; fi
  for s in postinst prerm postrm; do sh -n "$x/$s" || fail "$arch: $s has a syntax error"; done

  # The maintainer scripts against stub commands: what they would do on the board.
  stubs="$x/stubs"; mkdir -p "$stubs"; log="$x/calls.log"; : > "$log"
  for c in adduser deb-systemd-helper deb-systemd-invoke systemctl udevadm; do
    printf '#!/bin/sh\necho "%s $*" >> "%s"\nexit 0\n' "$c" "$log" > "$stubs/$c"; chmod +x "$stubs/$c"
  done
  # getent: the user does not exist yet; the groups do.
  printf '#!/bin/sh\n[ "$1" = group ] && exit 0\nexit 2\n' > "$stubs/getent"; chmod +x "$stubs/getent"
  PATH="$stubs:$PATH" sh "$x/postinst" configure > "$x/postinst.out"
  grep -qx 'adduser --system --group --home /var/lib/follower --no-create-home --quiet follower' "$log" || { cat "$log"; fail "postinst: no system user"; }
  grep -qx 'adduser --quiet follower video' "$log" && grep -qx 'adduser --quiet follower dialout' "$log" || { cat "$log"; fail "postinst: groups"; }
  grep -qx 'deb-systemd-helper enable follower.service' "$log" || { cat "$log"; fail "postinst: not enabled"; }
  : > "$log"; PATH="$stubs:$PATH" sh "$x/postrm" purge
  grep -qx 'deb-systemd-helper purge follower.service' "$log" || { cat "$log"; fail "postrm purge"; }
  echo "deploy-check: maintainer scripts: $(tr '\n' ';' < "$x/postinst.out" | cut -c1-100)..."
  rm -rf "$x"

  if command -v lintian >/dev/null; then
    set +e
    lintian --tag-display-limit 0 \
      "$deb" > "$work/lintian-$arch.txt" 2>&1
    set -e
    cat "$work/lintian-$arch.txt"
    if grep -q '^E:' "$work/lintian-$arch.txt"; then fail "$arch: lintian errors"; fi
    echo "deploy-check: lintian $arch: $(grep -c '^E:' "$work/lintian-$arch.txt") errors, $(grep -c '^W:' "$work/lintian-$arch.txt") warnings"
  fi
done

step "systemd unit: verify in a staging root, security score"
if ! command -v systemd-analyze >/dev/null; then
  # A container image may lack systemd; the unit checks need its systemd-analyze.
  echo "deploy-check: installing systemd (for systemd-analyze)"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends systemd >/dev/null
fi
vroot="$work/unit-root"
rm -rf "$vroot"; mkdir -p "$vroot/lib/systemd/system" "$vroot/usr/bin" "$vroot/etc"
# The host's units (targets, slices, sockets the unit refers to) and the packaged unit and
# binary: the ExecStart= path check runs against the real file.
cp -a /lib/systemd/system/. "$vroot/lib/systemd/system/"
dpkg-deb -x "$work/deb/follower_${version}_amd64.deb" "$vroot"
( cd "$vroot" && systemd-analyze verify --root="$vroot" follower.service ) > "$work/verify.txt" 2>&1 || { cat "$work/verify.txt"; fail "systemd-analyze verify"; }
[ -s "$work/verify.txt" ] && { cat "$work/verify.txt"; fail "systemd-analyze verify printed warnings"; }
echo "deploy-check: systemd-analyze verify: clean"
systemd-analyze security --offline=true --root="$vroot" follower.service > "$work/security.txt" 2>&1 || true
grep -v '✓' "$work/security.txt"
score=$(grep -o 'Overall exposure level for follower.service: .*' "$work/security.txt" || true)
echo "deploy-check: $score"
echo "$score" | grep -Eq ': [0-9.]+ (OK|SAFE)' || fail "security exposure worse than OK"

step "done in $(( $(date +%s) - t_all )) s (armv7 ${t_armv7} s, packages ${t_deb} s)"
ls -la "$work/deb"/*.deb
