//! Render time per simulated frame: median, p99 and max over many frames of every motion
//! profile, on one thread and on two, and for the 2× view; for the classic look, then for the
//! surgical look (seeds 1 to 4 in turn, so its randomised scenes are all in the figure) in the
//! same run.
//!
//! `cargo bench -p hil-sim --bench render [-- N]`

use config::{Config, MotionProfile, SimLook};
use hil_sim::{Renderer, Simulator, Target, render_parallel};
use std::time::Instant;

fn summary(mut ms: Vec<f64>) -> String {
    ms.sort_by(f64::total_cmp);
    let q = |p: f64| ms[((ms.len() - 1) as f64 * p).round() as usize];
    format!("median {:7.2} ms  p99 {:7.2} ms  max {:7.2} ms  (n = {})", q(0.5), q(0.99), q(1.0), ms.len())
}

fn main() {
    // `cargo bench` passes `--bench`; any other argument is a frame count per profile.
    let n: u64 = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(120);
    for look in [SimLook::Classic, SimLook::Surgical] {
        bench_look(look, n);
    }
}

fn bench_look(look: SimLook, n: u64) {
    let mut cfg = Config::default();
    cfg.sim.look = look;
    let (w, h) = (cfg.source.width, cfg.source.height);
    println!("hil-sim render benchmark, {} look, {w}x{h}, {n} frames per profile", look.name());
    for threads in [1usize, 2] {
        let mut all = Vec::new();
        for (k, profile) in MotionProfile::ALL.into_iter().enumerate() {
            let mut sim_cfg = cfg.sim.clone();
            sim_cfg.profile = profile;
            if look == SimLook::Surgical {
                sim_cfg.seed = k as u64 + 1;
            }
            let sim = Simulator::new(&sim_cfg, w, h, cfg.source.fps);
            let renderer = Renderer::new(sim.scene());
            let px = (w * h) as usize;
            let (mut rgb, mut depth, mut mask) = (vec![0u8; px * 3], vec![0f32; px], vec![0u8; px]);
            let mut times = Vec::new();
            for seq in 0..n {
                let view = sim.view(seq * 3, 1);
                let t0 = Instant::now();
                if threads == 1 {
                    let mut t = Target { rgb: &mut rgb, depth: Some(&mut depth), mask: Some(&mut mask) };
                    renderer.render_rows(&view, sim.rays(), 0, h, &mut t);
                } else {
                    render_parallel(&renderer, &view, sim.rays(), &mut rgb, Some(&mut depth), Some(&mut mask), threads);
                }
                times.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            println!("  {threads} thread(s) {:<12} {}", profile.name(), summary(times.clone()));
            all.extend(times);
        }
        println!("  {threads} thread(s) {:<12} {}", "all", summary(all));
    }
    let sim = Simulator::new(&cfg.sim, w, h, cfg.source.fps);
    let rays2 = sim.rays_at(2).into_owned();
    let renderer = Renderer::new(sim.scene());
    let mut hr = vec![0u8; (w * h * 12) as usize];
    let mut times = Vec::new();
    for seq in 0..(n / 4).max(5) {
        let view = sim.view(seq * 3, 2);
        let t0 = Instant::now();
        renderer.render_rows(&view, &rays2, 0, h * 2, &mut Target { rgb: &mut hr, depth: None, mask: None });
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    println!("  1 thread  2x view      {}", summary(times));
}
