//! Keyframes by parallax (`odometry.keyframe.max_baseline_ratio`): on simulator frames, a depth
//! estimator off by a constant factor moves the keyframes a fixed translation in millimetres
//! makes, and leaves the keyframes the baseline-to-depth ratio makes where they were.

use config::{Config, IntrinsicsSource, MotionProfile};
use endo_core::camera::CameraModel;
use endo_core::frame::{CropInfo, Frame};
use endo_core::stage::Stage;
use endo_odometry::{DepthError, DepthProvider, Tracker, TruthDepth};
use hil_sim::{SimFrame, Simulator};
use std::sync::atomic::Ordering;

/// The simulator's depth times a factor: an estimator whose unit is wrong.
struct Scaled(TruthDepth, f32);

impl DepthProvider for Scaled {
    fn name(&self) -> &'static str {
        "scaled truth"
    }
    fn prepare(&mut self, frame: &Frame) -> Result<(), DepthError> {
        self.0.prepare(frame)
    }
    fn depth_at(&self, frame: &Frame, u: f32, v: f32) -> Option<f32> {
        self.0.depth_at(frame, u, v).map(|z| z * self.1)
    }
}

fn to_frame(s: &SimFrame, fov_radius_px: f32, seq: u64) -> Frame {
    let (w, h) = (s.intrinsics.width, s.intrinsics.height);
    let mut f = Frame::with_capacity(w, h, 1, true);
    f.stamp.seq = seq;
    f.stamp.t_source_s = s.time_s;
    f.raw.set_size(w, h).expect("fits");
    f.raw.as_bytes_mut().copy_from_slice(&s.rgb);
    f.pre.set_size(w, h).expect("fits");
    f.pre.as_bytes_mut().copy_from_slice(&s.rgb);
    f.crop = CropInfo { x0: 0, y0: 0, cx: w as f32 / 2.0, cy: h as f32 / 2.0, radius: fov_radius_px };
    f.truth.valid = true;
    f.truth.intrinsics = s.intrinsics;
    f.truth.world_from_camera = s.world_from_camera;
    f.truth.depth_mm.clear();
    f.truth.depth_mm.extend_from_slice(&s.depth_mm);
    f
}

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
            let mut f = to_frame(s, fov, seq);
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
