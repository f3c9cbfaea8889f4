//! Renders N native frames on one thread and prints the mean and best time per frame: a loop to
//! profile the renderer with (`perf record`).
//!
//! `cargo run --release -p hil-sim --example render_loop -- [N] [notool] [surgical]`

use hil_sim::{Renderer, Simulator, Target};

fn main() {
    let n: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(10);
    let mut cfg = config::Config::default();
    let flags: Vec<String> = std::env::args().skip(2).collect();
    cfg.sim.tool = !flags.iter().any(|f| f == "notool");
    if flags.iter().any(|f| f == "surgical") {
        cfg.sim.look = config::SimLook::Surgical;
    }
    let sim = Simulator::new(&cfg.sim, 640, 480, 30.0);
    let renderer = Renderer::new(sim.scene());
    let (mut rgb, mut depth, mut mask) = (vec![0u8; 640 * 480 * 3], vec![0f32; 640 * 480], vec![0u8; 640 * 480]);
    let (mut best, mut total) = (f64::MAX, 0.0);
    for seq in 0..n {
        let view = sim.view(seq, 1);
        let t0 = std::time::Instant::now();
        renderer.render_rows(
            &view,
            sim.rays(),
            0,
            480,
            &mut Target { rgb: &mut rgb, depth: Some(&mut depth), mask: Some(&mut mask) },
        );
        let t = t0.elapsed().as_secs_f64() * 1e3;
        best = best.min(t);
        total += t;
    }
    println!("{n} frames, mean {:.2} ms, best {:.2} ms", total / n as f64, best);
}
