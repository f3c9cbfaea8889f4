//! Every committed fuzz corpus entry and every crash the fuzzers ever found
//! (`tests/fuzz/corpus/<target>/`, `tests/fuzz/regressions/<target>/`) replayed through the
//! same code the fuzz targets run: none may panic. A crash found by `scripts/fuzz.sh` lands in
//! `regressions/` and stays a test from then on.

use std::path::Path;

fn inputs(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .map(|r| r.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file()).collect())
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn every_corpus_and_regression_input_runs_without_a_panic() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    for target in endo_fuzz_targets::TARGETS {
        let corpus = inputs(&root.join("corpus").join(target));
        assert!(!corpus.is_empty(), "{target}: no committed corpus in tests/fuzz/corpus/{target}");
        for f in corpus.iter().chain(&inputs(&root.join("regressions").join(target))) {
            let data = std::fs::read(f).expect("read");
            let ran = std::panic::catch_unwind(|| endo_fuzz_targets::run(target, &data));
            assert_eq!(ran.ok(), Some(true), "{target}: {} panicked", f.display());
        }
    }
}

#[test]
fn the_split_of_control_bytes_pads_short_inputs() {
    assert_eq!(endo_fuzz_targets::split::<3>(b"ab"), ([b'a', b'b', 0], &b""[..]));
    assert_eq!(endo_fuzz_targets::split::<1>(b"abc"), ([b'a'], &b"bc"[..]));
    assert!(!endo_fuzz_targets::run("no-such-target", b""), "unknown names are refused");
}
