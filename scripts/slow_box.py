#!/usr/bin/env python3
"""Runs a command on an emulated slower machine: this one with part of every core taken away.

One process per core, pinned to it at real-time priority (SCHED_FIFO), spins for a fixed share
of every millisecond and sleeps for the rest. Every thread of the command, single-threaded work
included, then gets `--speed` of each core, in slices no longer than one period, so a frame
that needs 10 ms of a core here needs about 10 / speed ms. A CPU bandwidth limit on a cgroup
would not do this: it caps the group's total, and one busy thread still runs at full speed.

What it does not emulate: a slower memory system, smaller caches, or the lower clock some CPUs
take for AVX-512 work. Each stolen slice also delays whatever it interrupts by up to
(1 - speed) periods (0.36 ms at speed 0.64), far below a 33 ms frame interval.

Pick the speed from numpy's sgemm rate: `scripts/machine.sh` prints it; the speed that makes
this machine look like one measuring S GFLOP/s is S divided by this machine's rate, and
`scripts/machine.sh` run under this script prints the emulated rate as a check (the benchmark
scripts print it first).

Usage (needs the right to real-time scheduling: root, or CAP_SYS_NICE):
  scripts/slow_box.py --speed 0.64 -- scripts/bench-realtime.sh 30
"""
import argparse
import os
import signal
import subprocess
import sys
import time


def steal(cpu: int, busy_ns: int, period_ns: int) -> None:
    """Until told to stop, or until its parent is gone (killed without the chance to stop it):
    on `cpu`, spin `busy_ns` at the start of every period, sleep the rest."""
    parent = os.getppid()
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    clock = time.monotonic_ns
    start = clock()
    while os.getppid() == parent:
        now = clock()
        # The next period boundary; a period missed (the process was held up) is skipped, not
        # made up, so the share taken never exceeds the one asked for.
        k = (now - start) // period_ns
        spin_until = start + k * period_ns + busy_ns
        while clock() < spin_until:
            pass
        wake = start + (k + 1) * period_ns
        left = wake - clock()
        if left > 0:
            time.sleep(left / 1e9)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speed", type=float, required=True,
                    help="share of each core the command keeps, 0.2 to 0.95 (e.g. 0.64: a machine 1.56x slower)")
    ap.add_argument("--period-us", type=int, default=1000, help="length of one slice cycle, 200 to 20000 us")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND [ARG...]")
    a = ap.parse_args()
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    if not cmd:
        ap.error("no command given (put it after --)")
    if not 0.2 <= a.speed <= 0.95:
        ap.error(f"--speed {a.speed}: give 0.2 to 0.95")
    if not 200 <= a.period_us <= 20000:
        ap.error(f"--period-us {a.period_us}: give 200 to 20000")
    period_ns = a.period_us * 1000
    busy_ns = round((1.0 - a.speed) * period_ns)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except PermissionError:
        print("slow_box.py: real-time scheduling (SCHED_FIFO) is not allowed for this user: "
              "run it as root or give python CAP_SYS_NICE", file=sys.stderr)
        return 2
    cpus = sorted(os.sched_getaffinity(0))
    stealers = []
    for cpu in cpus:
        pid = os.fork()
        if pid == 0:
            try:
                steal(cpu, busy_ns, period_ns)
            finally:
                os._exit(1)
        stealers.append(pid)
    print(f"slow box: {a.speed:.2f} of each of {len(cpus)} cores ({busy_ns / 1e3:.0f} of every "
          f"{a.period_us} us taken)", file=sys.stderr, flush=True)
    try:
        return subprocess.call(cmd)
    except FileNotFoundError:
        print(f"slow_box.py: {cmd[0]}: no such command", file=sys.stderr)
        return 127
    except KeyboardInterrupt:
        return 130
    finally:
        for pid in stealers:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for pid in stealers:
            os.waitpid(pid, 0)


if __name__ == "__main__":
    sys.exit(main())
