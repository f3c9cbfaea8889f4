#!/usr/bin/env bash
# Builds the Debian package from the release binary already built (cargo deb, installed here
# when missing) and checks it: its control data, that it holds the binary, the unit, the
# configuration, the models and their manifest, and that the installed configuration passes
# the installed binary's check-config; then installs it in a throw-away root and starts the
# service's command there (scripts/check-package-install.sh). Run after `cargo build --release` (the tests build it).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v cargo-deb >/dev/null 2>&1; then
    echo "package: installing cargo-deb"
    cargo install cargo-deb --locked --version 3.8.0 -q
fi
cargo deb -p firmware-app --no-build -q
deb=$(ls -t target/debian/endo-edge_*.deb | head -n 1)
echo "package: $deb"
dpkg-deb --info "$deb"
contents=$(dpkg-deb --contents "$deb" | awk '{ print $6 }')
for path in ./usr/bin/endo-edge ./lib/systemd/system/endo-edge.service ./etc/endo-edge/endo-edge.toml \
    ./usr/share/endo-edge/models/MANIFEST.toml ./usr/share/endo-edge/models/depth/depth-sim-half16-160x120.onnx ./usr/share/endo-edge/models/depth/depth-real-half16-160x120.onnx \
    ./usr/share/endo-edge/config/zenoh/tls-server.json5 ./usr/share/doc/endo-edge/RELIABILITY.md; do
    if ! grep -qx -- "$path" <<<"$contents"; then
        echo "package: $path is missing from $deb" >&2
        exit 1
    fi
done
dpkg-deb --field "$deb" Package | grep -qx endo-edge
dpkg-deb --ctrl-tarfile "$deb" | tar -t | grep -q conffiles
root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
dpkg-deb -x "$deb" "$root"
# The installed configuration names installed paths; check it with the installed binary.
sed "s|/usr/share/endo-edge|$root/usr/share/endo-edge|g" "$root/etc/endo-edge/endo-edge.toml" >"$root/check.toml"
"$root/usr/bin/endo-edge" check-config "$root/check.toml"
if command -v systemd-analyze >/dev/null 2>&1; then
    systemd-analyze verify "$root/lib/systemd/system/endo-edge.service" || echo "package: systemd-analyze reported the above (the binary path is not installed here)"
fi
# Installed and started in a throw-away root where this machine allows it (root, overlayfs).
./scripts/check-package-install.sh "$deb"
echo "package: ok ($(du -h "$deb" | cut -f1))"
