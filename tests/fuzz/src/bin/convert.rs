//! Fuzz target `convert`: see `endo_fuzz_targets::convert`.
fn main() {
    let mut dst = endo_core_image();
    afl::fuzz!(|data: &[u8]| endo_fuzz_targets::convert(data, &mut dst));
}

fn endo_core_image() -> endo_fuzz_targets::Image {
    endo_fuzz_targets::Image::with_capacity(256 * 256)
}
