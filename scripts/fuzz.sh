#!/usr/bin/env bash
# Runs every fuzz target of tests/fuzz for SECONDS (default 30), JOBS at a time (default 1), and
# fails when any crash is found. With --keep, each target's committed corpus
# (tests/fuzz/corpus/<target>/, files named by content hash) is replaced by a sample of the
# run's queue: the seeds and up to 150 entries that added coverage, spread over the run. TARGETS
# (space-separated names) limits the run to those targets. Prints one line per target:
# executions, corpus entries, crashes. Needs cargo-afl (installed here when missing).
set -euo pipefail
cd "$(dirname "$0")/../tests/fuzz"
secs=${1:-30}
jobs=${JOBS:-1}
keep=${2:-}
# TARGETS="glb igtl" runs only those.
read -r -a targets <<<"${TARGETS:-config ply glb recording convert subscriber igtl frame-stream}"
if ! command -v cargo-afl >/dev/null 2>&1; then
    echo "fuzz: installing cargo-afl"
    cargo install cargo-afl --locked --version 0.18.2 -q
fi
cargo afl build --release -q
for t in "${targets[@]}"; do
    [ -d "corpus/$t" ] || target/release/seeds corpus
done
run() {
    local t=$1 out=target/afl/$1
    rm -rf "$out"
    mkdir -p target/afl
    AFL_NO_UI=1 AFL_SKIP_CPUFREQ=1 AFL_NO_AFFINITY=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1 \
        cargo afl fuzz -i "corpus/$t" -o "$out" -V "$secs" "target/release/$t" >"$out.log" 2>&1 || true
}
running=0
for t in "${targets[@]}"; do
    run "$t" &
    running=$((running + 1))
    if [ "$running" -ge "$jobs" ]; then
        wait -n
        running=$((running - 1))
    fi
done
wait
failed=0
for t in "${targets[@]}"; do
    stats=target/afl/$t/default/fuzzer_stats
    if [ ! -f "$stats" ]; then
        echo "fuzz: $t did not run; see tests/fuzz/target/afl/$t.log" >&2
        tail -n 20 "target/afl/$t.log" >&2 || true
        failed=1
        continue
    fi
    field() { awk -F' *: *' -v k="$1" '$1 == k { print $2 }' "$stats"; }
    crashes=$(find "target/afl/$t/default/crashes" -type f -name 'id:*' | wc -l)
    echo "fuzz: $t: $(field execs_done) executions in $(field run_time) s, $(field corpus_count) corpus entries, $crashes crashes, $(field bitmap_cvg) coverage"
    if [ "$crashes" -gt 0 ]; then
        failed=1
        mkdir -p "regressions/$t"
        for f in "target/afl/$t/default/crashes"/id:*; do
            cp "$f" "regressions/$t/$(sha1sum "$f" | cut -c1-16)"
        done
        echo "fuzz: $t: crashing inputs copied to tests/fuzz/regressions/$t/" >&2
    fi
    if [ "$keep" = "--keep" ]; then
        # The seeds, and up to 150 of the entries that added coverage, spread over the run.
        q=target/afl/$t/default/queue
        n=$(find "$q" -maxdepth 1 -name 'id:*+cov*' | wc -l)
        step=$(((n + 149) / 150))
        [ "$step" -ge 1 ] || step=1
        rm -rf "corpus/$t"
        mkdir -p "corpus/$t"
        { find "$q" -maxdepth 1 -name 'id:*orig:*'; find "$q" -maxdepth 1 -name 'id:*+cov*' | sort | awk -v s="$step" '(NR - 1) % s == 0' | head -n 150; } |
            while read -r f; do
                [ "$(stat -c %s "$f")" -le 65536 ] && cp "$f" "corpus/$t/$(sha1sum "$f" | cut -c1-16)"
            done
    fi
done
exit "$failed"
