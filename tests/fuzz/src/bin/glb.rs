//! Fuzz target `glb`: see `endo_fuzz_targets::glb`.
fn main() {
    afl::fuzz!(|data: &[u8]| endo_fuzz_targets::glb(data));
}
