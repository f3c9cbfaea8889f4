#!/usr/bin/env bash
# Installs the Debian package in a throw-away root and starts the service's command there:
# an overlay of this machine's / (nothing written to the real one) entered with chroot in a
# private mount namespace. Checks that dpkg installs it (conffile, paths), that the unit's
# ExecStartPre passes on the installed configuration, that the service's ExecStart command runs
# as an unprivileged user from its WorkingDirectory and tells systemd READY=1 then WATCHDOG=1 on
# NOTIFY_SOCKET, stops within 2 s of SIGTERM with exit 0, and that removing the package keeps
# the edited conffile while purging removes it. systemd itself does not run in a chroot, so the
# unit's sandbox is checked statically here instead: `systemd-analyze verify` (with the binary
# installed, so its ExecStart resolves) and `systemd-analyze security --offline`.
# Needs root (mount namespaces, overlayfs, chroot); prints why and exits 0 when it cannot.
# Usage: scripts/check-package-install.sh PACKAGE.deb
set -euo pipefail
deb=$(realpath "$1")
if [ "$(id -u)" -ne 0 ] || ! unshare --mount true 2>/dev/null; then
    echo "package install: skipped (needs root and mount namespaces to build the throw-away root)"
    exit 0
fi
exec unshare --mount --fork bash -s "$deb" <<'INNER'
set -euo pipefail
deb=$1
base=$(mktemp -d)
mount -t tmpfs tmpfs "$base"
mkdir "$base/upper" "$base/work" "$base/root"
if ! mount -t overlay overlay -o "lowerdir=/,upperdir=$base/upper,workdir=$base/work" "$base/root" 2>/dev/null; then
    echo "package install: skipped (overlayfs over / is not available here)"
    exit 0
fi
r=$base/root
for d in proc sys dev; do mount --rbind "/$d" "$r/$d"; done
mount -t tmpfs tmpfs "$r/tmp"
mount -t tmpfs tmpfs "$r/run"
cp "$deb" "$r/tmp/endo-edge.deb"
inroot() { chroot "$r" "$@"; }
# A machine that never had it: whatever an earlier install left in the overlay's lower layer.
inroot dpkg --purge endo-edge >/dev/null 2>&1 || true
inroot dpkg -i /tmp/endo-edge.deb
inroot dpkg -s endo-edge | grep -q "^Status: install ok installed"
if inroot sh -c 'command -v systemd-analyze' >/dev/null 2>&1; then
    # With the binary installed the unit verifies completely (outside, its ExecStart is missing).
    inroot systemd-analyze verify /lib/systemd/system/endo-edge.service
    echo "package install: systemd-analyze verify: clean"
    inroot systemd-analyze security --offline=yes /lib/systemd/system/endo-edge.service 2>&1 | grep -m1 "Overall exposure" || true
fi
unit=$r/lib/systemd/system/endo-edge.service
pre=$(sed -n 's/^ExecStartPre=//p' "$unit")
start=$(sed -n 's/^ExecStart=//p' "$unit")
workdir=$(sed -n 's/^WorkingDirectory=//p' "$unit")
echo "package install: ExecStartPre: $pre"
inroot $pre
# The shipped service config reads /dev/video0, which a build machine does not have: start the
# service's command on the installed simulator configuration instead, everything else as the
# unit says.
cmd=${start/\/etc\/endo-edge\/endo-edge.toml/\/usr\/share\/endo-edge\/config\/sim.toml}
echo "package install: starting $cmd (as nobody, in $workdir)"
python3 - "$r" "$workdir" "$cmd" <<'PY'
import os, shutil, signal, socket, subprocess, sys, time
root, workdir, cmd = sys.argv[1], sys.argv[2], sys.argv[3].split()
sock_path = os.path.join(root, "run/endo-edge-notify")
s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
s.bind(sock_path)
os.chmod(sock_path, 0o777)
s.settimeout(0.5)
# As systemd sets them for Type=notify with WatchdogSec=10s (WATCHDOG_PID: the service's own
# PID, which the shell below becomes with exec).
env = {"PATH": "/usr/bin:/bin", "RUST_LOG": "warn", "NOTIFY_SOCKET": "/run/endo-edge-notify",
       "WATCHDOG_USEC": "10000000", "HOME": "/nonexistent"}
p = subprocess.Popen([shutil.which("chroot"), "--userspec=65534:65534", root, "sh", "-c", f"export WATCHDOG_PID=$$; cd {workdir} && exec " + " ".join(cmd) + " --no-publish"],
                     env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
got, end = [], time.time() + 60
while time.time() < end and not ("READY=1" in got and "WATCHDOG=1" in got):
    try:
        got += s.recv(4096).decode(errors="replace").split("\n")
    except socket.timeout:
        if p.poll() is not None:
            break
if "READY=1" not in got or "WATCHDOG=1" not in got:
    p.kill()
    sys.exit(f"package install: the service did not say READY=1 and WATCHDOG=1 (got {got}); stderr:\n{p.stderr.read().decode()[-2000:]}")
t0 = time.time()
p.send_signal(signal.SIGTERM)
try:
    code = p.wait(timeout=5)
except subprocess.TimeoutExpired:
    p.kill()
    sys.exit("package install: still running 5 s after SIGTERM")
took = time.time() - t0
if code != 0 or took > 2.0:
    sys.exit(f"package install: exit {code} {took:.2f} s after SIGTERM (want 0 within 2 s); stderr:\n{p.stderr.read().decode()[-2000:]}")
print(f"package install: READY=1 and WATCHDOG=1 received; SIGTERM: exit 0 after {took:.2f} s")
PY
echo "# edited" >>"$r/etc/endo-edge/endo-edge.toml"
inroot dpkg -r endo-edge >/dev/null
[ ! -e "$r/usr/bin/endo-edge" ] || { echo "package install: /usr/bin/endo-edge left after dpkg -r" >&2; exit 1; }
grep -q "# edited" "$r/etc/endo-edge/endo-edge.toml" || { echo "package install: dpkg -r did not keep the edited conffile" >&2; exit 1; }
inroot dpkg --purge endo-edge >/dev/null
[ ! -e "$r/etc/endo-edge/endo-edge.toml" ] || { echo "package install: purge left the conffile" >&2; exit 1; }
echo "package install: ok (installed, started, stopped, removed with the conffile kept, purged)"
INNER
