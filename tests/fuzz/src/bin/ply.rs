//! Fuzz target `ply`: see `endo_fuzz_targets::ply`.
fn main() {
    afl::fuzz!(|data: &[u8]| endo_fuzz_targets::ply(data));
}
