//! The metric scale from an instrument shaft (`odometry.anchor_diameter_mm`) on simulator
//! frames: a depth estimator off by a known factor is brought back to millimetres, from the
//! simulator's tool mask and from the colour segmentation alone, and the tracker carries the
//! factor into its poses.

use config::{Config, IntrinsicsSource, SimLook};
use endo_core::camera::CameraModel;
use endo_core::frame::Frame;
use endo_core::stage::Stage;
use endo_odometry::anchor::{AnchorReject, AnchorScale};
use endo_odometry::{DepthProvider, Tracker, TruthDepth};
use hil_sim::scene::ToolKind;
use hil_sim::{SimFrame, Simulator};

use std::sync::atomic::Ordering;

mod common;
use common::{Scaled, to_frame};

/// The surgical look with `seed`, whose instrument is the grasper (shaft 5.2 mm) or the stapler.
fn surgical(seed: u64) -> (Config, Simulator) {
    let mut cfg = Config::default();
    cfg.sim.look = SimLook::Surgical;
    cfg.sim.seed = seed;
    let sim = Simulator::new(&cfg.sim, cfg.source.width, cfg.source.height, cfg.source.fps);
    (cfg, sim)
}

/// Frame `seq` of `sim` as the tracker sees it: raw and preprocessed image (the same, no
/// crop), the optics' circle, the truth (the tool mask only when `mask`).
fn frame(sim: &Simulator, seq: u64, mask: bool) -> Frame {
    to_frame(&sim.render_frame(seq, 1), sim.view(seq, 1).fov_radius_px, seq, mask)
}

/// The factor measured on frame `seq` with an estimator whose depth is the truth divided by
/// `truth_factor`.
fn measure(cfg: &Config, sim: &Simulator, seq: u64, mask: bool, truth_factor: f64) -> Result<f64, AnchorReject> {
    let mut depth = Scaled(TruthDepth::new(&cfg.depth), (1.0 / truth_factor) as f32);
    let diameter = match sim.scene().tool().map(|t| t.kind) {
        Some(ToolKind::Stapler) => 10.0,
        _ => 5.2,
    };
    let mut a = AnchorScale::new(diameter, cfg.odometry.specular_level);
    let f = frame(sim, seq, mask);
    depth.prepare(&f).expect("truth");
    a.measure(&f, &CameraModel::from_intrinsics(&f.truth.intrinsics), &depth).map(|m| m.factor)
}

#[test]
fn the_grasper_shaft_gives_the_metric_scale() {
    for seed in [2, 11] {
        let (cfg, sim) = surgical(seed);
        assert_eq!(sim.scene().tool().expect("a tool").kind, ToolKind::Grasper, "seed {seed}");
        let f = measure(&cfg, &sim, 0, true, 2.0).expect("measured on the tool mask");
        assert!((f / 2.0 - 1.0).abs() < 0.02, "seed {seed}, tool mask: {f}");
    }
}

#[test]
fn the_grasper_shaft_gives_the_metric_scale_from_colour_alone() {
    let (cfg, sim) = surgical(2);
    let f = measure(&cfg, &sim, 0, false, 0.5).expect("measured on the colour segmentation");
    assert!((f / 0.5 - 1.0).abs() < 0.03, "colour segmentation: {f}");
}

#[test]
fn a_factor_beyond_twenty_is_refused() {
    let (cfg, sim) = surgical(2);
    assert!(measure(&cfg, &sim, 0, true, 15.0).is_ok());
    assert_eq!(measure(&cfg, &sim, 0, true, 25.0), Err(AnchorReject::Implausible));
    assert_eq!(measure(&cfg, &sim, 0, true, 1.0 / 25.0), Err(AnchorReject::Implausible));
}

#[test]
fn jaws_taken_for_the_shaft_are_off_by_their_width_at_most() {
    // The classic look shows the stapler's jaws (boxes 7.6 and 8.6 mm wide, 9.2 mm high
    // together) and collar without its 10 mm shaft. A silhouette cannot tell a box from a
    // cylinder: where a jaw is taken for the shaft, the factor is off by about their widths'
    // ratio, no more.
    let cfg = Config::default();
    let sim = Simulator::new(&cfg.sim, cfg.source.width, cfg.source.height, cfg.source.fps);
    for seq in [0, 90, 180] {
        for mask in [true, false] {
            if let Ok(f) = measure(&cfg, &sim, seq, mask, 1.0) {
                assert!((0.7..=1.15).contains(&f), "frame {seq}, tool mask {mask}: {f}");
            }
        }
    }
}

#[test]
fn without_an_instrument_there_is_no_scale() {
    let mut cfg = Config::default();
    cfg.sim.tool = false;
    let sim = Simulator::new(&cfg.sim, cfg.source.width, cfg.source.height, cfg.source.fps);
    for seq in [0, 100] {
        assert_eq!(measure(&cfg, &sim, seq, true, 1.0), Err(AnchorReject::NoInstrument), "frame {seq}");
    }
}

#[test]
fn the_tracker_makes_estimated_depth_metric_at_the_segment_start() {
    let (mut cfg, sim) = surgical(2);
    let rendered: Vec<SimFrame> = (0..=20).map(|seq| sim.render_frame(seq, 1)).collect();
    let fov = sim.view(0, 1).fov_radius_px;
    let frames: Vec<Frame> = rendered.iter().zip(0..).map(|(s, seq)| to_frame(s, fov, seq, true)).collect();
    let cam = CameraModel::from_intrinsics(&frames[0].truth.intrinsics);
    let (w, h) = (frames[0].raw.width(), frames[0].raw.height());
    let truth = frames[0].truth.world_from_camera.inverse() * frames[20].truth.world_from_camera;
    let tru = truth.translation.vector.norm();
    assert!(tru > 0.5, "the camera moves: {tru} mm");
    // Runs the frames through a tracker whose estimator is the truth times `k`; returns the
    // tracker's motion over them, the depth scales of its poses and its counters.
    let run = |cfg: &Config, k: f32| {
        let depth = Box::new(Scaled(TruthDepth::new(&cfg.depth), k));
        let mut tracker = Tracker::new(&cfg.odometry, IntrinsicsSource::Source, cam, depth, w, h);
        let counters = tracker.counters();
        let mut scales = Vec::new();
        let mut last = None;
        for (s, seq) in rendered.iter().zip(0..) {
            let mut f = to_frame(s, fov, seq, true);
            tracker.process(&mut f).expect("frame");
            assert!(f.pose.has_pose(), "frame {}: {:?}", f.stamp.seq, f.pose);
            scales.push(f64::from(f.pose.depth_scale));
            last = Some(f.pose.world_from_camera);
        }
        (last.expect("poses").translation.vector.norm(), scales, counters)
    };
    // The same estimator at the true scale, without the shaft: what the tracker makes of
    // these frames at that scale.
    let (reference, _, _) = run(&cfg, 1.0);
    assert!((reference / tru - 1.0).abs() < 0.25, "{reference:.3} mm against {tru:.3} mm");
    cfg.odometry.anchor_diameter_mm = 5.2;
    let (est, scales, counters) = run(&cfg, 1.0 / 1.6);
    assert_eq!(counters.anchor_scaled.load(Ordering::Relaxed), 1);
    for (seq, s) in scales.iter().enumerate() {
        assert!((s / 1.6 - 1.0).abs() < 0.02, "frame {seq}: depth scale {s}");
    }
    assert!((est / reference - 1.0).abs() < 0.04, "motion over 20 frames: {est:.3} mm against {reference:.3} mm");
    // Without the shaft's measurement the same estimator's motion is 1.6 times too short.
    cfg.odometry.anchor_diameter_mm = 0.0;
    let (est, scales, counters) = run(&cfg, 1.0 / 1.6);
    assert_eq!(counters.anchor_scaled.load(Ordering::Relaxed), 0);
    assert!(scales.iter().all(|&s| s == 1.0), "{scales:?}");
    assert!((est * 1.6 / reference - 1.0).abs() < 0.04, "unscaled motion: {est:.3} mm against {reference:.3} mm");
}
