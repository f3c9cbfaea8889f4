//! Cost of keypoint detection and description per 640×480 frame (the default configuration's
//! detector on simulator frames): median, p99 and max, with the pixel loops dispatched to the
//! best instruction set this CPU has and restricted to the build's baseline (x86-64-v2), frame by
//! frame in turn so that both see the same frames and the same machine load. Then the same
//! detector with instruments dropped by colour, and on 1280×960 frames at full resolution
//! against reduced to `odometry.detect_width`, each pair in turn.
//!
//! `cargo bench -p endo-odometry --bench detect [-- FRAMES]`

use config::Config;
use endo_core::image::RgbImage;
use endo_odometry::ShadingDepth;
use endo_odometry::features::{Detector, DetectorParams};
use hil_sim::Simulator;
use std::time::Instant;

fn summary(mut ms: Vec<f64>) -> String {
    ms.sort_by(f64::total_cmp);
    let q = |p: f64| ms[((ms.len() - 1) as f64 * p).round() as usize];
    format!("median {:6.2} ms  p99 {:6.2} ms  max {:6.2} ms  (n = {})", q(0.5), q(0.99), q(1.0), ms.len())
}

/// Times `a` and `b` on every frame in turn, in two passes: the first lets both thresholds adapt
/// to the frames, the second is timed. Milliseconds of each, and the keypoints kept when timed.
fn in_turn(frames: &[RgbImage], a: &mut Detector, b: &mut Detector) -> (Vec<f64>, Vec<f64>, usize) {
    // The detector never grows these: their capacity is the number of keypoints described.
    let (mut kp, mut ds) = (Vec::with_capacity(config::MAX_FEATURES), Vec::with_capacity(config::MAX_FEATURES));
    let (mut ta, mut tb, mut kept) = (Vec::new(), Vec::new(), 0usize);
    for pass in 0..2 {
        for img in frames {
            for (det, times) in [(&mut *a, &mut ta), (&mut *b, &mut tb)] {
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
    (ta, tb, kept)
}

/// `n` simulator frames of `w × h`, every second one of the default profile.
fn sim_frames(cfg: &Config, w: u32, h: u32, n: u64) -> Vec<RgbImage> {
    let sim = Simulator::new(&cfg.sim, w, h, cfg.source.fps);
    (0..n)
        .map(|seq| {
            let f = sim.render_frame_threads(seq * 2, 1, 2);
            let mut img = RgbImage::new(w, h);
            img.as_bytes_mut().copy_from_slice(&f.rgb);
            img
        })
        .collect()
}

fn main() {
    // `cargo bench` passes `--bench`; any other argument is the number of frames.
    let n: u64 = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(150).max(1);
    let cfg = Config::default();
    let (w, h) = (cfg.source.width, cfg.source.height);
    let frames = sim_frames(&cfg, w, h, n);
    let o = &cfg.odometry;
    let params = DetectorParams {
        max_features: o.max_features,
        fast_threshold: o.fast_threshold,
        grid_cell: o.grid_cell,
        specular_level: o.specular_level,
        instruments: o.exclude_instruments,
        max_width: o.detect_width,
    };
    let mut best = Detector::new(params, w, h);
    let mut base = Detector::new(params, w, h).baseline();
    println!(
        "detect + describe, {w}x{h}, {n} simulator frames, {} features, best instruction set here: {}",
        o.max_features,
        best.instruction_set().name()
    );
    let (t_best, t_base, kept) = in_turn(&frames, &mut best, &mut base);
    println!("  {:<9} {}", best.instruction_set().name(), summary(t_best));
    println!("  {:<9} {}", "baseline", summary(t_base));
    println!("  keypoints per frame (mean over both): {:.0}", kept as f64 / (2 * frames.len()) as f64);

    // The default detector and the one that drops instruments by colour, in turn.
    let mut plain = Detector::new(params, w, h);
    let mut instr = Detector::new(DetectorParams { instruments: true, ..params }, w, h);
    let (t_plain, t_instr, _) = in_turn(&frames, &mut plain, &mut instr);
    println!("detect + describe, exclude_instruments off and on, in turn:");
    println!("  {:<9} {}", "off", summary(t_plain));
    println!("  {:<9} {}", "on", summary(t_instr));

    // An HD frame (1280×960 from the simulator) at full resolution and reduced to
    // `odometry.detect_width` (the default), in turn.
    let (hw, hh) = (1280, 960);
    let hd = sim_frames(&cfg, hw, hh, n.div_ceil(3));
    let mut whole = Detector::new(DetectorParams { max_width: 0, ..params }, hw, hh);
    let mut reduced = Detector::new(params, hw, hh);
    let (t_whole, t_reduced, _) = in_turn(&hd, &mut whole, &mut reduced);
    println!(
        "detect + describe, {hw}x{hh}, {} simulator frames, full resolution and reduced by {} (detect_width {}), in turn:",
        hd.len(),
        reduced.factor_for(hw),
        o.detect_width
    );
    println!("  {:<9} {}", "full", summary(t_whole));
    println!("  {:<9} {}", "reduced", summary(t_reduced));

    // Depth from the light's fall-off on the same frames: the range along each ray taken for
    // depth (no lens known) and made z-depth through a 70-degree lens, frame by frame in turn.
    let lens = config::CameraConfig { intrinsics: config::IntrinsicsSource::Fov, hfov_deg: 70.0, ..cfg.camera.clone() };
    let mut range = ShadingDepth::new(&cfg.depth);
    let mut through = ShadingDepth::new(&cfg.depth).with_camera(&lens);
    let (mut t_range, mut t_lens) = (Vec::new(), Vec::new());
    for pass in 0..2 {
        for img in &frames {
            for (s, t) in [(&mut range, &mut t_range), (&mut through, &mut t_lens)] {
                let t0 = Instant::now();
                s.compute(img.as_bytes(), w, h).expect("a whole frame");
                if pass == 1 {
                    t.push(t0.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
    }
    let (mw, mh) = through.size();
    println!("shading depth ({mw}x{mh} map), {w}x{h}, in turn:");
    println!("  {:<9} {}", "range", summary(t_range));
    println!("  {:<9} {}", "z-depth", summary(t_lens));
}
