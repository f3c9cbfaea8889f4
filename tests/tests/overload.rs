//! Rings and pool under overload: drops are counted, memory does not grow, nothing deadlocks;
//! lockstep mode processes every frame in order.

use endo_graph::prelude::*;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tests::{SlowStage, sim_source, small_sim_config};

/// A sink that records the sequence numbers it sees, and the list it fills.
fn recording_sink() -> (Arc<Mutex<Vec<u64>>>, Sink) {
    let seen = Arc::new(Mutex::new(Vec::new()));
    let sink_seen = Arc::clone(&seen);
    let sink: Sink = Box::new(move |f: &Frame| {
        if let Ok(mut s) = sink_seen.lock() {
            s.push(f.stamp.seq);
        }
    });
    (seen, sink)
}

#[test]
fn real_time_overload_drops_and_counts_without_blocking_capture() {
    let mut cfg = small_sim_config(96, 72);
    cfg.source.fps = 200.0;
    cfg.sim.render_threads = 1;
    let (seen, sink) = recording_sink();
    let pool_frames = 8;
    let report = PipelineBuilder::new(sim_source(&cfg))
        .pool_frames(pool_frames)
        .stage("capture", 2, WhenFull::OverwriteOldest, Box::new(SlowStage { per_frame: Duration::from_millis(20) }))
        .stage("next", 1, WhenFull::DropNewest, Box::new(SlowStage { per_frame: Duration::from_millis(1) }))
        .max_frames(Some(200))
        .sink(sink)
        .start()
        .expect("starts")
        .join();
    let seen = seen.lock().expect("lock").clone();
    assert_eq!(report.source.captured + report.source.late + report.source.pool_exhausted, 200, "{report:#?}");
    let capture = &report.rings[0];
    assert!(capture.overwritten > 50, "a 50 fps stage behind a 200 fps source must overwrite: {capture:?}");
    // Every captured frame is accounted for: completed, or dropped by a ring.
    let dropped: u64 = report.rings.iter().map(|r| r.overwritten + r.dropped_newest).sum();
    assert_eq!(report.completed + dropped, report.source.captured, "{report:#?}");
    assert_eq!(report.completed as usize, seen.len());
    // Overwrite-oldest keeps the freshest frames: what gets through is in order.
    assert!(seen.windows(2).all(|w| w[0] < w[1]), "{seen:?}");
    assert_eq!(report.pool_slots, pool_frames, "the pool never grows");
    assert_eq!(report.source.pool_exhausted, 0, "rings hand evicted frames back to the pool");
}

#[test]
fn lockstep_processes_every_frame_in_order() {
    let mut cfg = small_sim_config(96, 72);
    cfg.pipeline.lockstep = true;
    let (seen, sink) = recording_sink();
    let report = endo_graph::standard_pipeline(&cfg, sim_source(&cfg))
        .expect("standard pipeline")
        .builder
        .stage("slow", 1, WhenFull::DropNewest, Box::new(SlowStage { per_frame: Duration::from_millis(2) }))
        .max_frames(Some(150))
        .sink(sink)
        .start()
        .expect("starts")
        .join();
    let seen = seen.lock().expect("lock").clone();
    assert_eq!(seen, (0..150).collect::<Vec<u64>>());
    assert_eq!(report.dropped_total, 0);
    assert_eq!(report.completed, 150);
    for s in &report.stages {
        assert_eq!(s.processed, 150, "{}", s.name);
    }
}

#[test]
fn stopping_mid_run_drains_and_reports() {
    let cfg = small_sim_config(96, 72);
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let running = endo_graph::standard_pipeline(&cfg, sim_source(&cfg))
        .expect("standard pipeline")
        .builder
        .stop_flag(Arc::clone(&stop))
        .start()
        .expect("starts");
    std::thread::sleep(Duration::from_millis(400));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let report = running.join();
    assert!(report.completed > 0);
    let dropped: u64 = report.rings.iter().map(|r| r.overwritten + r.dropped_newest).sum();
    assert_eq!(report.completed + dropped, report.source.captured, "nothing in flight is lost: {report:#?}");
}

/// A device that delivers a frame every 25 ms while it should run at 100 fps.
struct SlowDevice;

impl FrameSource for SlowDevice {
    fn name(&self) -> &str {
        "slow-device"
    }
    fn max_frame_size(&self) -> (u32, u32) {
        (16, 16)
    }
    fn pacing(&self) -> Pacing {
        Pacing::Device
    }
    fn nominal_fps(&self) -> Option<f64> {
        Some(100.0)
    }
    fn fill(&mut self, _seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
        std::thread::sleep(Duration::from_millis(25));
        frame
            .raw
            .set_size(16, 16)
            .map_err(|e| SourceError::Fatal { input: "slow-device".into(), reason: e.to_string() })?;
        frame.stamp.t_capture = std::time::Instant::now();
        Ok(Filled::Frame)
    }
}

#[test]
fn a_device_slower_than_configured_shows_in_the_status() {
    let running = PipelineBuilder::new(Box::new(SlowDevice))
        .stage("capture", 2, WhenFull::OverwriteOldest, Box::new(SlowStage { per_frame: Duration::ZERO }))
        .max_frames(Some(40))
        .start()
        .expect("starts");
    let mut cursor = StatusCursor::new();
    std::thread::sleep(Duration::from_millis(500));
    let line = running.monitor().status_line(&mut cursor);
    running.stop();
    let _ = running.join();
    assert!(line.contains("SLOWER than the configured 100.0"), "{line}");
}

/// A stage that panics on one frame, as a bug in a stage would.
struct PanicsAt(u64);

impl Stage for PanicsAt {
    fn name(&self) -> &'static str {
        "panics"
    }
    fn process(&mut self, frame: &mut Frame) -> Result<(), StageError> {
        assert!(frame.stamp.seq != self.0, "a bug on frame {}", self.0);
        Ok(())
    }
}

#[test]
fn a_stage_that_panics_ends_the_run_and_is_named_in_the_report() {
    let mut cfg = small_sim_config(96, 72);
    cfg.sim.render_threads = 1;
    for lockstep in [true, false] {
        let (seen, sink) = recording_sink();
        let report = PipelineBuilder::new(sim_source(&cfg))
            .lockstep(lockstep)
            .stage("capture", 2, WhenFull::OverwriteOldest, Box::new(PanicsAt(5)))
            .stage("next", 2, WhenFull::DropNewest, Box::new(SlowStage { per_frame: Duration::ZERO }))
            .max_frames(Some(40))
            .sink(sink)
            .start()
            .expect("starts")
            .join();
        assert_eq!(report.panicked, ["stage-panics"], "lockstep {lockstep}: {report:#?}");
        let seen = seen.lock().expect("lock").clone();
        assert!(seen.iter().all(|&s| s < 5), "nothing after the panic reaches the sink: {seen:?}");
    }
    // A run without a panic names none.
    let report = PipelineBuilder::new(sim_source(&cfg))
        .lockstep(true)
        .stage("capture", 2, WhenFull::OverwriteOldest, Box::new(PanicsAt(u64::MAX)))
        .max_frames(Some(10))
        .start()
        .expect("starts")
        .join();
    assert!(report.panicked.is_empty() && report.completed == 10, "{report:#?}");
}
