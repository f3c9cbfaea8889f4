//! Fuzz target `frame-stream`: see `endo_fuzz_targets::frame_stream`.
fn main() {
    afl::fuzz!(|data: &[u8]| endo_fuzz_targets::frame_stream(data));
}
