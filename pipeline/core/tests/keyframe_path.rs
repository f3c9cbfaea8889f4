//! The runner puts a keyframe path stage's thread under `SCHED_BATCH` at the real-time path's
//! nice value, and leaves the other stages alone (its own process: the priority settings are
//! the process's).
#![cfg(target_os = "linux")]
#![forbid(unsafe_code)]

use endo_core::prelude::*;
use endo_core::priority;
use std::sync::{Arc, Mutex};

struct Grey(u64);

impl FrameSource for Grey {
    fn name(&self) -> &str {
        "grey"
    }
    fn max_frame_size(&self) -> (u32, u32) {
        (4, 4)
    }
    fn pacing(&self) -> Pacing {
        Pacing::Rate(1000.0)
    }
    fn fill(&mut self, _seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
        if self.0 == 6 {
            return Ok(Filled::End);
        }
        self.0 += 1;
        frame.raw.set_size(4, 4).map_err(|e| SourceError::Fatal { input: "grey".into(), reason: e.to_string() })?;
        Ok(Filled::Frame)
    }
}

/// What a stage saw of its own thread, per frame: under `SCHED_BATCH`, and its nice value.
type Sightings = Vec<(bool, i32)>;
type Seen = Arc<Mutex<Sightings>>;

struct Probe {
    keyframe_path: bool,
    seen: Seen,
}

impl Stage for Probe {
    fn name(&self) -> &'static str {
        if self.keyframe_path { "probe-keyframe-path" } else { "probe-real-time" }
    }
    fn keyframe_path(&self) -> bool {
        self.keyframe_path
    }
    fn process(&mut self, _frame: &mut Frame) -> Result<(), StageError> {
        let nice = priority::this_thread_nice().map_err(|e| StageError::Frame {
            stage: self.name(),
            seq: 0,
            reason: e.to_string(),
        })?;
        if let Ok(mut s) = self.seen.lock() {
            s.push((priority::this_thread_is_batch(), nice));
        }
        Ok(())
    }
}

fn run(background_nice: u8) -> (Sightings, Sightings) {
    priority::set_background_nice(background_nice);
    let (rt, kp): (Seen, Seen) = Default::default();
    let report = PipelineBuilder::new(Box::new(Grey(0)))
        .lockstep(true)
        .stage("a", 2, WhenFull::OverwriteOldest, Box::new(Probe { keyframe_path: false, seen: Arc::clone(&rt) }))
        .stage("b", 2, WhenFull::DropNewest, Box::new(Probe { keyframe_path: true, seen: Arc::clone(&kp) }))
        .start()
        .expect("the pipeline starts")
        .join();
    assert_eq!(report.completed, 6);
    let take = |s: Seen| s.lock().map(|v| v.clone()).expect("not poisoned");
    (take(rt), take(kp))
}

#[test]
fn keyframe_path_stages_run_batch_at_the_real_time_nice_value() {
    let nice = priority::this_thread_nice().expect("nice of this thread");
    let batch_before = priority::batch_threads();
    let (rt, kp) = run(10);
    assert_eq!(rt, vec![(false, nice); 6], "a real-time stage keeps the normal policy and the process's nice value");
    assert_eq!(kp, vec![(true, nice); 6], "a keyframe path stage runs under SCHED_BATCH at the same nice value");
    assert_eq!(priority::batch_threads() - batch_before, 1);
    assert!(!priority::this_thread_is_batch(), "the thread that started the pipeline is untouched");

    let (rt, kp) = run(0);
    assert_eq!(rt, vec![(false, nice); 6]);
    assert_eq!(kp, vec![(false, nice); 6], "background_nice = 0 leaves every stage at the process's priority");
}
