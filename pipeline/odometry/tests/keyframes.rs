//! Keyframes by parallax (`odometry.keyframe.max_baseline_ratio`): on simulator frames, a depth
//! estimator off by a constant factor moves the keyframes a fixed translation in millimetres
//! makes, and leaves the keyframes the baseline-to-depth ratio makes where they were.

use config::{Config, IntrinsicsSource, MotionProfile};
use endo_core::camera::CameraModel;
use endo_core::stage::Stage;
use endo_odometry::{Tracker, TruthDepth};
use hil_sim::{SimFrame, Simulator};

use std::sync::atomic::Ordering;

mod common;
use common::{Scaled, to_frame};

#[test]
fn keyframes_by_parallax_do_not_depend_on_the_depth_scale() {
    let mut cfg = Config::default();
    cfg.sim.profile = MotionProfile::FastPan;
    cfg.sim.seed = 3;
    cfg.source.width = 320;
    cfg.source.height = 240;
    let sim = Simulator::new(&cfg.sim, cfg.source.width, cfg.source.height, cfg.source.fps);
    let frames = 45;
    let rendered: Vec<SimFrame> = (0..frames).map(|seq| sim.render_frame(seq, 1)).collect();
    let fov = sim.view(0, 1).fov_radius_px;
    let cam = CameraModel::from_intrinsics(&rendered[0].intrinsics);
    let (w, h) = (rendered[0].intrinsics.width, rendered[0].intrinsics.height);
    // Only translation makes keyframes here: overlap and rotation are out of reach.
    cfg.odometry.keyframe.min_overlap = 0.05;
    cfg.odometry.keyframe.max_rotation_deg = 180.0;
    // The frames that become keyframes, and the counters, of a tracker whose estimator is the
    // truth times `k`.
    let run = |cfg: &Config, k: f32| {
        let depth = Box::new(Scaled(TruthDepth::new(&cfg.depth), k));
        let mut tracker = Tracker::new(&cfg.odometry, IntrinsicsSource::Source, cam, depth, w, h);
        let counters = tracker.counters();
        let mut keyframes = Vec::new();
        for (s, seq) in rendered.iter().zip(0..) {
            let mut f = to_frame(s, fov, seq, false);
            tracker.process(&mut f).expect("frame");
            assert!(f.pose.has_pose(), "frame {seq}: {:?}", f.pose);
            if f.pose.keyframe {
                keyframes.push(seq);
            }
        }
        (keyframes, counters)
    };
    // A fixed translation: the estimator at half the scale sees half the motion, and makes
    // fewer keyframes.
    cfg.odometry.keyframe.max_translation_mm = 2.0;
    let (at_scale, counters) = run(&cfg, 1.0);
    assert!(at_scale.len() >= 4, "the camera moves past several keyframes: {at_scale:?}");
    assert_eq!(counters.keyframe_reasons.translation.load(Ordering::Relaxed), at_scale.len() as u64 - 1);
    let (halved, _) = run(&cfg, 0.5);
    assert!(halved.len() < at_scale.len(), "{halved:?} against {at_scale:?}");
    // A fraction of the keyframe's depth: the same keyframes at either scale.
    cfg.odometry.keyframe.max_translation_mm = 1000.0;
    cfg.odometry.keyframe.max_baseline_ratio = 0.03;
    let (at_scale, counters) = run(&cfg, 1.0);
    assert!(at_scale.len() >= 4, "{at_scale:?}");
    assert_eq!(counters.keyframe_reasons.translation.load(Ordering::Relaxed), at_scale.len() as u64 - 1);
    let (halved, _) = run(&cfg, 0.5);
    assert_eq!(halved, at_scale);
    // Off, nothing but the first frame is a keyframe.
    cfg.odometry.keyframe.max_baseline_ratio = 0.0;
    let (off, _) = run(&cfg, 1.0);
    assert_eq!(off, vec![0]);
}
