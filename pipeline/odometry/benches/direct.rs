//! Cost and accuracy of direct alignment (`odometry.direct`) per 640×480 simulator frame, with
//! the simulator's exact depth: each frame aligned against a keyframe every 8 frames, from the
//! previous frame's result, as the tracker does. The default settings, a lighter variant (half
//! the pixels, half the iterations) and one that compares the grey values themselves instead of
//! their ratio to the local mean run frame by frame in turn, so that all see the same frames and
//! the same machine load.
//!
//! `cargo bench -p endo-odometry --bench direct [-- FRAMES]`

use config::Config;
use endo_core::camera::CameraModel;
use endo_core::frame::Frame;
use endo_core::image::luma;
use endo_odometry::TruthDepth;
use endo_odometry::direct::{DirectAligner, DirectParams};
use hil_sim::Simulator;
use nalgebra::Isometry3;
use std::time::Instant;

fn summary(mut v: Vec<f64>, unit: &str) -> String {
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    format!("median {:7.3} {unit}  p99 {:7.3} {unit}  max {:7.3} {unit}  (n = {})", q(0.5), q(0.99), q(1.0), v.len())
}

#[derive(Default)]
struct Tally {
    build_ms: Vec<f64>,
    align_ms: Vec<f64>,
    rot_deg: Vec<f64>,
    trans_mm: Vec<f64>,
    declined: usize,
}

fn main() {
    let n: u64 = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(160).max(9);
    let cfg = Config::default();
    let (w, h) = (cfg.source.width, cfg.source.height);
    let sim = Simulator::new(&cfg.sim, w, h, cfg.source.fps);
    let frames: Vec<Frame> = (0..n)
        .map(|seq| {
            let s = sim.render_frame_threads(seq, 1, 2);
            let mut f = Frame::with_capacity(w, h, 1, true);
            f.pre.set_size(w, h).expect("fits");
            f.pre.as_bytes_mut().copy_from_slice(&s.rgb);
            f.truth.valid = true;
            f.truth.world_from_camera = s.world_from_camera;
            f.truth.intrinsics = s.intrinsics;
            f.truth.depth_mm.clear();
            f.truth.depth_mm.extend_from_slice(&s.depth_mm);
            f
        })
        .collect();
    // The luminance the keypoint detector computes on every frame anyway.
    let gray: Vec<Vec<u8>> =
        frames.iter().map(|f| f.pre.as_bytes().chunks_exact(3).map(|p| luma(p[0], p[1], p[2])).collect()).collect();
    let depth = TruthDepth::new(&cfg.depth);
    let defaults = DirectParams { specular_level: cfg.odometry.specular_level, ..DirectParams::default() };
    let variants = [
        ("default", defaults),
        (
            "lighter",
            DirectParams { max_points: defaults.max_points / 2, iterations: defaults.iterations / 2, ..defaults },
        ),
        ("grey values", DirectParams { normalise_radius: 0.0, ..defaults }),
    ];
    let mut aligners: Vec<DirectAligner> = variants.iter().map(|(_, p)| DirectAligner::new(*p, w, h)).collect();
    let mut tallies: Vec<Tally> = variants.iter().map(|_| Tally::default()).collect();
    let mut starts = vec![Isometry3::identity(); variants.len()];
    for (i, f) in frames.iter().enumerate() {
        let cam = CameraModel::from_intrinsics(&f.truth.intrinsics);
        let kf = &frames[i - i % 8];
        let truth = f.truth.world_from_camera.inverse() * kf.truth.world_from_camera;
        for ((a, t), start) in aligners.iter_mut().zip(&mut tallies).zip(&mut starts) {
            let t0 = Instant::now();
            a.build(&gray[i], w, h, 1, &f.crop);
            let built = t0.elapsed().as_secs_f64() * 1e3;
            if i % 8 == 0 {
                a.keep_as_reference(f, &depth, &cam, 1.0);
                *start = Isometry3::identity();
                continue;
            }
            let t1 = Instant::now();
            let r = a.align(&cam, start);
            t.align_ms.push(t1.elapsed().as_secs_f64() * 1e3);
            t.build_ms.push(built);
            match r {
                Some(r) => {
                    let e = truth.inverse() * r.cur_from_ref;
                    t.rot_deg.push(e.rotation.angle().to_degrees());
                    t.trans_mm.push(e.translation.vector.norm());
                    *start = r.cur_from_ref;
                }
                None => t.declined += 1,
            }
        }
    }
    println!("direct alignment, {w}x{h}, {n} simulator frames, the exact depth, a keyframe every 8 frames:");
    for ((name, p), t) in variants.iter().zip(tallies) {
        println!(
            "  {name} ({} pixels per level at most, {} iterations per level, local mean over {} of the width):",
            p.max_points, p.iterations, p.normalise_radius
        );
        println!("    pyramid  {}", summary(t.build_ms, "ms"));
        println!("    align    {}", summary(t.align_ms, "ms"));
        if !t.rot_deg.is_empty() {
            println!("    rotation error    {}", summary(t.rot_deg, "°"));
            println!("    translation error {}", summary(t.trans_mm, "mm"));
        }
        println!("    declined: {}", t.declined);
    }
}
