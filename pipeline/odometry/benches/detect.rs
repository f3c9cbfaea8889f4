//! Cost of keypoint detection and description per 640×480 frame (the default configuration's
//! detector on simulator frames): median, p99 and max, with the pixel loops dispatched to the
//! best instruction set this CPU has and restricted to the build's baseline (x86-64-v2), frame by
//! frame in turn so that both see the same frames and the same machine load.
//!
//! `cargo bench -p endo-odometry --bench detect [-- FRAMES]`

use config::Config;
use endo_core::image::RgbImage;
use endo_odometry::features::{Detector, DetectorParams};
use hil_sim::Simulator;
use std::time::Instant;

fn summary(mut ms: Vec<f64>) -> String {
    ms.sort_by(f64::total_cmp);
    let q = |p: f64| ms[((ms.len() - 1) as f64 * p).round() as usize];
    format!("median {:6.2} ms  p99 {:6.2} ms  max {:6.2} ms  (n = {})", q(0.5), q(0.99), q(1.0), ms.len())
}

fn main() {
    // `cargo bench` passes `--bench`; any other argument is the number of frames.
    let n: u64 = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(150).max(1);
    let cfg = Config::default();
    let (w, h) = (cfg.source.width, cfg.source.height);
    let sim = Simulator::new(&cfg.sim, w, h, cfg.source.fps);
    let frames: Vec<RgbImage> = (0..n)
        .map(|seq| {
            let f = sim.render_frame_threads(seq * 2, 1, 2);
            let mut img = RgbImage::new(w, h);
            img.as_bytes_mut().copy_from_slice(&f.rgb);
            img
        })
        .collect();
    let o = &cfg.odometry;
    let params = DetectorParams {
        max_features: o.max_features,
        fast_threshold: o.fast_threshold,
        grid_cell: o.grid_cell,
        specular_level: o.specular_level,
        instruments: o.exclude_instruments,
    };
    let mut best = Detector::new(params, w, h);
    let mut base = Detector::new(params, w, h).baseline();
    println!(
        "detect + describe, {w}x{h}, {n} simulator frames, {} features, best instruction set here: {}",
        o.max_features,
        best.instruction_set().name()
    );
    let (mut kp, mut ds) = (Vec::with_capacity(o.max_features), Vec::with_capacity(o.max_features));
    let (mut t_best, mut t_base) = (Vec::new(), Vec::new());
    let mut kept = 0usize;
    // Two passes: the first lets both thresholds adapt to the frames, the second is timed.
    for pass in 0..2 {
        for img in &frames {
            for (det, times) in [(&mut best, &mut t_best), (&mut base, &mut t_base)] {
                let t0 = Instant::now();
                det.detect(img, |_, _| true, &mut kp, &mut ds);
                let ms = t0.elapsed().as_secs_f64() * 1e3;
                if pass == 1 {
                    times.push(ms);
                    kept += kp.len();
                }
            }
        }
    }
    println!("  {:<9} {}", best.instruction_set().name(), summary(t_best));
    println!("  {:<9} {}", "baseline", summary(t_base));
    println!("  keypoints per frame (mean over both): {:.0}", kept as f64 / (2 * frames.len()) as f64);
}
