//! Fuzz target `igtl`: see `endo_fuzz_targets::igtl`.
fn main() {
    afl::fuzz!(|data: &[u8]| endo_fuzz_targets::igtl(data));
}
