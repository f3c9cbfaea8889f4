//! Fuzz target `subscriber`: see `endo_fuzz_targets::subscriber`. The handler lives across
//! inputs, as in a real session, and starts afresh every 2000 so its folder stays small.

fn main() {
    let out = std::env::temp_dir().join(format!("endo-fuzz-subscriber-{}", std::process::id()));
    let mut handler = endo_fuzz_targets::Handler::new(&out, false);
    let mut handled = 0u32;
    afl::fuzz!(|data: &[u8]| {
        endo_fuzz_targets::subscriber(&mut handler, data);
        handled += 1;
        if handled.is_multiple_of(2000) {
            let _ = std::mem::replace(&mut handler, endo_fuzz_targets::Handler::new(&out, false)).finish();
            let _ = std::fs::remove_dir_all(&out);
        }
    });
}
