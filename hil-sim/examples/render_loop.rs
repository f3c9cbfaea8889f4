//! scratch
use hil_sim::{Renderer, Simulator, Target};
fn main() {
    let n: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(10);
    let cfg = config::Config::default();
    let sim = Simulator::new(&cfg.sim, 640, 480, 30.0);
    let renderer = Renderer::new(sim.scene());
    let (mut rgb, mut depth, mut mask) = (vec![0u8; 640 * 480 * 3], vec![0f32; 640 * 480], vec![0u8; 640 * 480]);
    let mut best = f64::MAX;
    let mut tot = 0.0;
    for seq in 0..n {
        let view = sim.view(seq, 1);
        let t0 = std::time::Instant::now();
        renderer.render_rows(&view, sim.rays(), 0, 480, &mut Target { rgb: &mut rgb, depth: Some(&mut depth), mask: Some(&mut mask) });
        let t = t0.elapsed().as_secs_f64() * 1e3;
        best = best.min(t); tot += t;
    }
    println!("{n} frames, mean {:.2} ms, best {:.2} ms", tot / n as f64, best);
}
