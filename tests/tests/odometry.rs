//! Odometry end to end: accuracy on a short simulated sequence, anchored mode, tracking loss on
//! frames without information (and recovery after them), the real phantom sequence, and the
//! depth network's start-up errors.

use config::{AnchorMode, Config, DepthKind, EnhancerKind, IntrinsicsSource};
use endo_core::camera::CameraModel;
use endo_eval::trajectory::{PosePair, trajectory_errors};
use endo_graph::prelude::*;
use endo_odometry::TruthDepth;
use nalgebra::Isometry3;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Runs the standard pipeline in lockstep on `cfg` and returns every frame's pose and truth.
fn run_sim(cfg: &Config, frames: u64) -> Vec<(u64, PoseEstimate, Isometry3<f64>)> {
    let rows = Arc::new(Mutex::new(Vec::new()));
    let sink_rows = Arc::clone(&rows);
    let report = endo_graph::standard_pipeline(cfg, tests::sim_source(cfg))
        .expect("standard pipeline")
        .builder
        .max_frames(Some(frames))
        .sink(Box::new(move |f: &Frame| {
            if let Ok(mut r) = sink_rows.lock() {
                r.push((f.stamp.seq, f.pose, f.truth.world_from_camera));
            }
        }))
        .start()
        .expect("starts")
        .join();
    assert_eq!(report.completed, frames);
    rows.lock().expect("lock").clone()
}

fn sim_cfg(w: u32, h: u32) -> Config {
    let mut cfg = tests::small_sim_config(w, h);
    cfg.pipeline.lockstep = true;
    cfg.enhancer.kind = EnhancerKind::None;
    cfg
}

fn errors(rows: &[(u64, PoseEstimate, Isometry3<f64>)]) -> endo_eval::trajectory::TrajectoryErrors {
    let pairs: Vec<_> = rows
        .iter()
        .filter(|r| r.1.has_pose())
        .map(|r| PosePair { seq: r.0, segment: r.1.segment, estimate: r.1.world_from_camera, truth: r.2 })
        .collect();
    trajectory_errors(&pairs)
}

#[test]
fn ground_truth_depth_tracks_a_short_survey_within_a_millimetre_or_two() {
    let cfg = sim_cfg(320, 240);
    let rows = run_sim(&cfg, 90);
    let tracked = rows.iter().filter(|r| r.1.has_pose()).count();
    assert!(tracked >= 88, "tracked {tracked} of 90 frames");
    let e = errors(&rows);
    assert!(e.ate_rmse_mm < 2.0, "ATE {e:?}");
    assert!(e.rpe_trans_mm < 1.0, "RPE {e:?}");
    // The camera did move: the estimate is not trivially the identity.
    let last = rows.iter().rev().find(|r| r.1.has_pose()).expect("a pose");
    let moved = (rows[0].2.inverse() * last.2).translation.vector.norm();
    assert!(moved > 2.0, "the simulated camera moved {moved} mm");
    assert!(rows.iter().any(|r| r.1.keyframe && r.0 > 0), "keyframes beyond the first are made");
    assert!(rows.iter().all(|r| r.1.world_from_camera.translation.vector.iter().all(|v| v.is_finite())));
}

#[test]
fn a_distorted_lens_is_undistorted_with_the_coefficients_its_frames_carry() {
    // A fast pan sweeps the tissue across the image, from the centre to the rim, where a barrel
    // lens bends it most; a wrong lens model shows there as drift.
    let mut cfg = sim_cfg(320, 240);
    cfg.sim.profile = config::MotionProfile::FastPan;
    (cfg.sim.lens_k1, cfg.sim.lens_k2) = (-0.35, 0.05);
    let carried = errors(&run_sim(&cfg, 120));
    // The same lens taken for a pinhole: the intrinsics the simulator reports, without its
    // distortion, given in `[camera]`.
    let k = hil_sim::Simulator::new(&cfg.sim, 320, 240, cfg.source.fps).intrinsics();
    let mut pinhole = cfg.clone();
    pinhole.camera.intrinsics = config::IntrinsicsSource::Config;
    (pinhole.camera.fx, pinhole.camera.fy, pinhole.camera.cx, pinhole.camera.cy) = (k.fx, k.fy, k.cx, k.cy);
    let ignored = errors(&run_sim(&pinhole, 120));
    eprintln!("lens carried: {carried:?}\nlens ignored: {ignored:?}");
    assert!(carried.ate_rmse_mm < 1.0, "ATE through the lens model {carried:?}");
    assert!(
        ignored.ate_rmse_mm > 2.0 * carried.ate_rmse_mm,
        "ignoring the distortion should cost accuracy: {} mm against {} mm",
        ignored.ate_rmse_mm,
        carried.ate_rmse_mm
    );
}

#[test]
fn a_moving_tool_does_not_carry_the_camera_with_it() {
    // The tool slides and pivots across the view; RANSAC must keep to the tissue.
    let mut cfg = sim_cfg(320, 240);
    cfg.sim.tool_moves = true;
    let rows = run_sim(&cfg, 150);
    let tracked = rows.iter().filter(|r| r.1.has_pose()).count();
    assert!(tracked >= 145, "tracked {tracked} of 150 frames");
    let e = errors(&rows);
    assert!(e.ate_rmse_mm < 1.0, "ATE with a moving tool {e:?}");
}

#[test]
fn anchored_mode_uses_only_the_tool_and_still_tracks() {
    let mut cfg = sim_cfg(320, 240);
    cfg.odometry.anchor = AnchorMode::ToolMask;
    cfg.odometry.min_inliers = 8;
    let rows = run_sim(&cfg, 60);
    let tracked = rows.iter().filter(|r| r.1.has_pose()).count();
    assert!(tracked >= 50, "anchored: tracked {tracked} of 60 frames");
    let e = errors(&rows);
    assert!(e.ate_rmse_mm < 3.0, "anchored ATE {e:?}");
    // Fewer keypoints than unanchored: only the tool's.
    let mean: f64 = rows.iter().map(|r| f64::from(r.1.features)).sum::<f64>() / rows.len() as f64;
    assert!(mean < 400.0, "anchored keypoints should be limited to the tool: {mean}");
}

/// One frame rendered by the simulator, preprocessed, in a pooled-size frame.
struct Feeder {
    source: Box<dyn FrameSource>,
    pre: Preprocess,
    frame: Frame,
}

impl Feeder {
    fn new(cfg: &Config) -> Self {
        let source = tests::sim_source(cfg);
        let (w, h) = source.max_frame_size();
        Self { source, pre: Preprocess::new(&cfg.preprocess, w, h), frame: Frame::with_capacity(w, h, 1, true) }
    }
    /// Renders frame `seq`, then lets `spoil` change the raw image, then preprocesses.
    fn next(&mut self, seq: u64, spoil: impl Fn(&mut [u8])) -> &mut Frame {
        self.frame.reset();
        self.frame.stamp.seq = seq;
        self.source.fill(seq, &mut self.frame).expect("renders");
        spoil(self.frame.raw.as_bytes_mut());
        self.pre.process(&mut self.frame).expect("preprocesses");
        &mut self.frame
    }
}

#[test]
fn black_textureless_and_covered_frames_are_lost_never_nan_and_tracking_recovers() {
    let cfg = sim_cfg(320, 240);
    let mut feeder = Feeder::new(&cfg);
    let (w, h) = feeder.source.max_frame_size();
    let mut tracker = Tracker::new(
        &cfg.odometry,
        IntrinsicsSource::Source,
        CameraModel::from_config(&cfg.camera),
        Box::new(TruthDepth::new(&cfg.depth)),
        w,
        h,
    );
    let counters = tracker.counters();
    let mut states = Vec::new();
    type Spoiler = (&'static str, fn(&mut [u8]));
    let spoilers: [Spoiler; 4] = [
        ("black", |b| b.fill(0)),
        ("grey", |b| b.fill(128)),
        // The lens pressed against tissue: a smooth, dim, reddish blur without texture.
        ("covered", |b| {
            for (i, px) in b.chunks_exact_mut(3).enumerate() {
                let v = 60 + (i % 7) as u8 / 4;
                px.copy_from_slice(&[v + 40, v / 3, v / 3]);
            }
        }),
        ("noise", |b| {
            let mut s = 0x1234_5678u32;
            for v in b.iter_mut() {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                *v = (s >> 24) as u8;
            }
        }),
    ];
    let mut seq = 0;
    for _ in 0..10 {
        let f = feeder.next(seq, |_| {});
        tracker.process(f).expect("tracks");
        states.push(("good", f.pose));
        seq += 1;
    }
    for (name, spoil) in spoilers {
        for _ in 0..3 {
            let f = feeder.next(seq, spoil);
            // Errors are allowed (and counted by the runner); panics and NaN are not.
            let _ = tracker.process(f);
            states.push((name, f.pose));
            seq += 1;
        }
    }
    for _ in 0..10 {
        let f = feeder.next(seq, |_| {});
        tracker.process(f).expect("tracks");
        states.push(("good again", f.pose));
        seq += 1;
    }
    for (name, p) in &states {
        assert!(
            p.world_from_camera.translation.vector.iter().all(|v| v.is_finite())
                && p.world_from_camera.rotation.coords.iter().all(|v| v.is_finite()),
            "{name}: non-finite pose {p:?}"
        );
        if !name.starts_with("good") {
            assert_eq!(p.state, TrackState::Lost, "{name} frame must be lost: {p:?}");
        }
    }
    assert!(states[..10].iter().all(|(_, p)| p.has_pose()));
    let recovered = states[states.len() - 8..].iter().all(|(_, p)| p.state == TrackState::Tracking);
    assert!(recovered, "tracking should recover against the last keyframe: {:?}", &states[states.len() - 10..]);
    assert!(counters.recoveries.load(std::sync::atomic::Ordering::Relaxed) >= 1);
    assert_eq!(counters.segments.load(std::sync::atomic::Ordering::Relaxed), 1, "recovered, not restarted");
}

#[test]
fn the_real_phantom_sequence_runs_through_with_the_learned_depth() {
    let Some(dir) = tests::phantom_dir() else {
        eprintln!("shared data not found; skipping");
        return;
    };
    let mut cfg = Config::load(repo().join("config/replay-phantom.toml")).expect("config");
    cfg.replay.dir = Some(dir.clone());
    cfg.replay.looping = false;
    cfg.pipeline.lockstep = true;
    cfg.depth.model = repo().join("models/depth/depth-real-half16-160x120.onnx");
    assert_eq!(cfg.depth.kind, DepthKind::Model);
    let source = ReplaySource::open(&dir, 25.0, false).expect("opens");
    let rows = Arc::new(Mutex::new(Vec::new()));
    let sink_rows = Arc::clone(&rows);
    let report = endo_graph::standard_pipeline(&cfg, Box::new(source))
        .expect("standard pipeline")
        .builder
        .sink(Box::new(move |f: &Frame| {
            if let Ok(mut r) = sink_rows.lock() {
                r.push(f.pose);
            }
        }))
        .start()
        .expect("starts")
        .join();
    assert_eq!(report.completed, 50);
    let depth = report.stages.iter().find(|s| s.name == "depth").expect("the network runs in its own stage");
    assert_eq!((depth.processed, depth.errors), (50, 0));
    let rows = rows.lock().expect("lock").clone();
    let tracked = rows.iter().filter(|p| p.has_pose()).count();
    eprintln!("phantom: tracked {tracked} of {} frames with the learned depth", rows.len());
    assert!(rows.iter().all(|p| p.world_from_camera.translation.vector.iter().all(|v| v.is_finite())));
    assert!(rows.iter().all(|p| p.state != TrackState::NotRun));
    assert!(rows.iter().map(|p| p.features).max().unwrap_or(0) > 50, "real frames give keypoints");
    assert!(tracked >= 25, "real phantom frames should mostly track: {tracked} of 50");
}

#[test]
fn truth_depth_or_source_intrinsics_without_a_simulator_is_a_clear_start_up_error() {
    let Some(dir) = tests::phantom_dir() else { return };
    let cfg = Config::default();
    let source = ReplaySource::open(&dir, 25.0, false).expect("opens");
    let err = endo_graph::standard_pipeline(&cfg, Box::new(source)).err().expect("refused").to_string();
    assert!(err.contains("camera.intrinsics"), "{err}");
    let mut cfg = Config::default();
    cfg.camera.intrinsics = IntrinsicsSource::Config;
    (cfg.camera.fx, cfg.camera.fy, cfg.camera.cx, cfg.camera.cy) = (228.5, 228.5, 159.5, 119.5);
    let source = ReplaySource::open(&dir, 25.0, false).expect("opens");
    let err = endo_graph::standard_pipeline(&cfg, Box::new(source)).err().expect("refused").to_string();
    assert!(err.contains("depth.kind"), "{err}");
}

#[test]
fn missing_corrupt_and_wrong_shape_depth_models_fail_at_start_up_naming_the_file() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut cfg = sim_cfg(160, 120);
    cfg.depth.kind = DepthKind::Model;
    let start = |cfg: &Config| endo_graph::standard_pipeline(cfg, tests::sim_source(cfg)).err().map(|e| e.to_string());

    cfg.depth.model = dir.path().join("absent.onnx");
    let err = start(&cfg).expect("missing file refused");
    assert!(err.contains("absent.onnx") && err.contains("cannot read"), "{err}");

    let corrupt = dir.path().join("corrupt.onnx");
    std::fs::write(&corrupt, b"\x08\x07this is not a protobuf model").expect("write");
    cfg.depth.model = corrupt;
    let err = start(&cfg).expect("corrupt file refused");
    assert!(err.contains("corrupt.onnx") && err.contains("not a usable ONNX model"), "{err}");

    // A valid ONNX graph that breaks the contract: one channel in, 8x8.
    cfg.depth.model = repo().join("models/testdata/wrong-shape.onnx");
    let err = start(&cfg).expect("wrong shape refused");
    assert!(err.contains("wrong-shape.onnx") && err.contains("[1, 3, H, W]"), "{err}");

    // The shipped model, truncated: its manifest checksum no longer matches.
    let shipped = repo().join("models/depth/depth-sim-half16-160x120.onnx");
    let bytes = std::fs::read(&shipped).expect("the shipped depth model");
    let copy_dir = dir.path().join("depth");
    std::fs::create_dir_all(&copy_dir).expect("dir");
    let copy = copy_dir.join("depth-sim-half16-160x120.onnx");
    std::fs::write(&copy, &bytes[..bytes.len() / 2]).expect("write");
    let manifest = std::fs::read_to_string(repo().join("models/MANIFEST.toml")).expect("manifest");
    std::fs::write(dir.path().join("MANIFEST.toml"), manifest).expect("write");
    cfg.depth.model = copy;
    let err = start(&cfg).expect("truncated file refused");
    assert!(err.contains("depth-sim-half16-160x120.onnx") && err.contains("SHA-256"), "{err}");
}

#[test]
fn the_shipped_depth_model_predicts_simulator_depth_to_within_a_fifth() {
    let cfg = sim_cfg(320, 240);
    let mut feeder = Feeder::new(&cfg);
    let mut net = models::DepthNet::load(&repo().join("models/depth/depth-sim-half16-160x120.onnx")).expect("loads");
    assert!(matches!(net.verified(), models::manifest::Verified::Listed(_)), "the shipped model is in the manifest");
    let mut rel = Vec::new();
    for seq in [0u64, 40, 80] {
        let f = feeder.next(seq, |_| {});
        let (nw, nh) = net.size();
        let out = net.run(f.raw.as_bytes(), f.raw.width(), f.raw.height()).expect("runs").to_vec();
        let (w, h) = (f.raw.width() as usize, f.raw.height() as usize);
        for y in (0..nh as usize).step_by(4) {
            for x in (0..nw as usize).step_by(4) {
                let (u, v) = (x * w / nw as usize, y * h / nh as usize);
                let gt = f.truth.depth_mm[v * w + u];
                let lum: u32 = f.raw.pixel(u as u32, v as u32).iter().map(|&c| u32::from(c)).sum();
                if gt > 0.0 && lum > 60 {
                    rel.push(((out[y * nw as usize + x] * cfg.depth.scale_mm as f32 - gt) / gt).abs());
                }
            }
        }
    }
    rel.sort_by(f32::total_cmp);
    let median = rel[rel.len() / 2];
    assert!(rel.len() > 300 && median < 0.2, "median relative depth error {median} over {} pixels", rel.len());
}

/// Per-pixel agreement of the colour test with the simulator's tool mask inside the view, over
/// both looks and several seeds: (share of tool pixels found, share of tissue pixels taken for
/// an instrument).
fn instrument_colour_agreement(look: config::SimLook) -> (f64, f64) {
    use endo_core::image::luma;
    let (mut tool, mut found, mut tissue, mut wrong) = (0u64, 0u64, 0u64, 0u64);
    for seed in 1..=6u64 {
        let mut cfg = Config::default();
        cfg.sim.seed = seed;
        cfg.sim.look = look;
        cfg.sim.tool_moves = true;
        let sim = hil_sim::Simulator::new(&cfg.sim, 320, 240, 30.0);
        for seq in [0u64, 50, 100, 150] {
            let f = sim.render_frame(seq, 1);
            for (i, px) in f.rgb.chunks_exact(3).enumerate() {
                if f.depth_mm[i] <= 0.0 {
                    continue;
                }
                let y = luma(px[0], px[1], px[2]);
                let like =
                    endo_odometry::features::instrument_like(px[0], px[1], px[2], y, cfg.odometry.specular_level);
                if f.tool_mask[i] == 255 {
                    tool += 1;
                    found += u64::from(like);
                } else {
                    tissue += 1;
                    wrong += u64::from(like);
                }
            }
        }
    }
    (found as f64 / tool.max(1) as f64, wrong as f64 / tissue.max(1) as f64)
}

#[test]
fn instruments_are_told_from_tissue_by_colour() {
    for look in [config::SimLook::Classic, config::SimLook::Surgical] {
        let (recall, false_alarm) = instrument_colour_agreement(look);
        eprintln!("{look:?}: {recall:.3} of tool pixels found, {false_alarm:.4} of tissue pixels taken");
        assert!(recall > 0.6, "{look:?}: {recall} of the tool's pixels look like an instrument");
        assert!(false_alarm < 0.05, "{look:?}: {false_alarm} of the tissue looks like an instrument");
    }
}

#[test]
fn direct_alignment_does_not_trade_the_keypoints_fit_for_a_wrong_shape() {
    // The shading's depth on the simulator: its shape means little there, so an alignment that
    // trusted it over the keypoints would drift. The keypoints' check keeps it in line. One
    // short run's ATE swings with single decisions, so the medians of three seeds are compared.
    let ate = |direct: config::DirectAlign, seed: u64| {
        let mut cfg = sim_cfg(320, 240);
        cfg.sim.seed = seed;
        cfg.depth.kind = DepthKind::Shading;
        cfg.depth.scale_mm = 60.0;
        cfg.depth.model_rel_error = 0.15;
        cfg.odometry.direct = direct;
        let rows = run_sim(&cfg, 150);
        let tracked = rows.iter().filter(|r| r.1.has_pose()).count();
        assert!(tracked >= 145, "seed {seed}: tracked {tracked} of 150 frames with direct alignment {direct:?}");
        errors(&rows).ate_rmse_mm
    };
    let median = |direct: config::DirectAlign| {
        let mut v: Vec<f64> = [1, 2, 3].into_iter().map(|seed| ate(direct, seed)).collect();
        v.sort_by(f64::total_cmp);
        eprintln!("direct {direct:?}: ATE {v:.3?} mm");
        v[1]
    };
    let (off, on) = (median(config::DirectAlign::Off), median(config::DirectAlign::On));
    // Measured (320x240, seeds 1-3): keypoints alone 1.26 / 1.29 / 4.83 mm; direct alignment
    // with the check 1.45 / 1.74 / 3.88 mm (median 1.34x); without it 0.90 / 2.40 / 3.51 mm
    // (median 1.85x).
    const BOUND: f64 = 1.5;
    assert!(on <= BOUND * off, "median ATE with direct alignment {on:.3} mm against {off:.3} mm without");
}
