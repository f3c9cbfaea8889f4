//! Fuzz target `config`: see `endo_fuzz_targets::config`.
fn main() {
    afl::fuzz!(|data: &[u8]| endo_fuzz_targets::config(data));
}
