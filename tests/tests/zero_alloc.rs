//! No heap allocation per frame in steady state: a counting global allocator watches 1,000
//! frames after warm-up through the whole simulated pipeline (render helpers, preprocessing,
//! the tracker with ground-truth depth, the bicubic enhancer on keyframes, rings, pool,
//! statistics).

use stats_alloc::{INSTRUMENTED_SYSTEM, StatsAlloc};
use std::alloc::System;
use std::sync::{Arc, Mutex};

#[global_allocator]
static GLOBAL: &StatsAlloc<System> = &INSTRUMENTED_SYSTEM;

/// Allocations and reallocations so far, in every thread.
fn allocations() -> u64 {
    let s = GLOBAL.stats();
    (s.allocations + s.reallocations) as u64
}

const WARMUP: u64 = 50;
const MEASURED: u64 = 1000;

#[test]
fn steady_state_frames_do_not_allocate() {
    let mut cfg = tests::small_sim_config(160, 120);
    cfg.pipeline.lockstep = true;
    cfg.sim.render_threads = 2;
    // The mapper thread is on the keyframe path, a few times a second: its arena and keyframe
    // slots are allocated at start, and its mesh buffers are reused but grow with the surface
    // it has seen (up to the block budget), so it is not part of this per-frame promise.
    // Its bound is tested in mapping.rs and measured by scripts/bench-map-memory.sh.
    cfg.map.enabled = false;
    let marks = Arc::new(Mutex::new((0u64, 0u64)));
    let sink_marks = Arc::clone(&marks);
    let tracked = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let keyframes = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let (sink_tracked, sink_keyframes) = (Arc::clone(&tracked), Arc::clone(&keyframes));
    let report = endo_graph::standard_pipeline(&cfg, tests::sim_source(&cfg))
        .expect("standard pipeline")
        .builder
        .max_frames(Some(WARMUP + MEASURED + 10))
        .sink(Box::new(move |f| {
            if f.pose.has_pose() {
                sink_tracked.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
            if f.pose.keyframe && !f.enhanced.is_empty() {
                sink_keyframes.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
            if f.stamp.seq == WARMUP || f.stamp.seq == WARMUP + MEASURED {
                let n = allocations();
                if let Ok(mut m) = sink_marks.lock() {
                    if f.stamp.seq == WARMUP { m.0 = n } else { m.1 = n }
                }
            }
        }))
        .start()
        .expect("starts")
        .join();
    assert_eq!(report.completed, WARMUP + MEASURED + 10);
    assert!(report.stages.iter().all(|s| s.errors == 0));
    // The tracker really ran: nearly every frame has a pose, and keyframes were enhanced.
    let tracked = tracked.load(std::sync::atomic::Ordering::Relaxed);
    assert!(tracked * 10 >= report.completed * 9, "only {tracked} of {} frames tracked", report.completed);
    assert!(keyframes.load(std::sync::atomic::Ordering::Relaxed) > 1, "keyframes were enhanced");
    let (a, b) = *marks.lock().expect("lock");
    assert!(b > 0, "both marks were taken");
    assert_eq!(b - a, 0, "{} allocations in {MEASURED} steady-state frames", b - a);
}
