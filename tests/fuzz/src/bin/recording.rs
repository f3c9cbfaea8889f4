//! Fuzz target `recording`: see `endo_fuzz_targets::recording`.
fn main() {
    afl::fuzz!(|data: &[u8]| endo_fuzz_targets::recording(data));
}
