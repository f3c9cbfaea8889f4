#!/usr/bin/env bash
# Installs the system packages endo-edge needs to build and test on Debian, when missing.
# Idempotent; needs root (or sudo) only when something is missing. The Rust toolchain itself
# (cargo, rustc >= 1.95) must already be installed.
set -euo pipefail
cd "$(dirname "$0")/.."

# cc: the linker Rust uses on Linux. libclang-dev: bindgen builds the V4L2 kernel bindings.
need=()
command -v cc >/dev/null 2>&1 || need+=(gcc libc6-dev)
# make: cargo-afl builds AFL++ from source for the fuzz targets (scripts/fuzz.sh, run by CI).
command -v make >/dev/null 2>&1 || need+=(make)
# dpkg-deb: the package check (scripts/check-package.sh); part of every Debian system.
command -v dpkg-deb >/dev/null 2>&1 || need+=(dpkg)
dpkg-query -W -f='${Status}' libclang-dev 2>/dev/null | grep -q "ok installed" || need+=(libclang-dev)
# The OpenIGTLink interop test (tests/tests/igtl.rs) compiles a client against the reference
# library 3D Slicer builds on: libopenigtlink-dev, and a C++ compiler.
dpkg-query -W -f='${Status}' libopenigtlink-dev 2>/dev/null | grep -q "ok installed" || need+=(libopenigtlink-dev)
command -v c++ >/dev/null 2>&1 || need+=(g++)
# python3 with venv: the interop test runs a zenoh client nobody here wrote (the official Python
# package, with trimesh), installed below into target/interop-venv.
python3 -c 'import venv, ensurepip' >/dev/null 2>&1 || need+=(python3 python3-venv)
# The viewer's browser test (tests/tests/viewer.rs): headless Chromium, driven by puppeteer-core
# and Foxglove's WebSocket client from npm (tests/browser/package-lock.json), on Node.js.
command -v chromium >/dev/null 2>&1 || need+=(chromium fonts-dejavu-core)
command -v node >/dev/null 2>&1 || need+=(nodejs)
command -v npm >/dev/null 2>&1 || need+=(npm)

if ! command -v cargo >/dev/null 2>&1; then
    echo "setup: cargo not found; install the Rust toolchain (rustup) first" >&2
    exit 1
fi

# rustfmt and clippy: CI checks formatting and lints before the tests.
for tool in fmt clippy; do
    if ! cargo "$tool" --version >/dev/null 2>&1; then
        if command -v rustup >/dev/null 2>&1; then
            rustup component add "$([ "$tool" = fmt ] && echo rustfmt || echo clippy)"
        else
            echo "setup: cargo $tool not found; install the rustfmt and clippy components" >&2
            exit 1
        fi
    fi
done

if [ ${#need[@]} -gt 0 ]; then
    echo "setup: installing ${need[*]}"
    sudo_cmd=()
    [ "$(id -u)" -eq 0 ] || sudo_cmd=(sudo)
    "${sudo_cmd[@]}" apt-get update -q
    DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -q --no-install-recommends "${need[@]}"
fi
echo "setup: system packages present"

# The interop client (tests/interop/requirements.txt, pinned): installed once, again when the
# requirements change. Only PyPI is needed; PyTorch never is.
venv=target/interop-venv
req=tests/interop/requirements.txt
if [ ! -x "$venv/bin/python" ] || ! cmp -s "$req" "$venv/.requirements"; then
    echo "setup: installing the Python interop client into $venv"
    rm -rf "$venv"
    mkdir -p target
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q --disable-pip-version-check -r "$req"
    cp "$req" "$venv/.requirements"
fi
echo "setup: interop client present ($venv)"

# The browser test's npm packages (pinned by tests/browser/package-lock.json), again when the
# lock file changes. The main job needs none of this.
lock=tests/browser/package-lock.json
if [ ! -d tests/browser/node_modules ] || ! cmp -s "$lock" tests/browser/node_modules/.package-lock.copy; then
    echo "setup: installing the browser test's npm packages into tests/browser/node_modules"
    (cd tests/browser && npm ci --no-audit --no-fund --silent)
    cp "$lock" tests/browser/node_modules/.package-lock.copy
fi
echo "setup: browser test packages present (tests/browser/node_modules)"
