//! Wiring: one thread for the source and one per stage, joined by rings, sharing one frame pool.
//!
//! ```text
//! source ─ring─▶ stage 0 ─ring─▶ stage 1 … ─▶ sink callback, frame back to the pool
//! ```
//! The source thread never waits in real-time mode: it is paced by the clock, takes a free slot
//! or counts a drop, and pushes by the ring's policy. In lockstep mode it waits for slots and
//! ring room instead, so every frame is processed in order. Stopping (a signal, a frame limit,
//! the end of a recording) closes the first ring; each stage drains its input and closes the next.

use crate::frame::Frame;
use crate::pool::FramePool;
use crate::ring::{RingMonitor, RingReceiver, RingSender, WhenFull, ring};
use crate::source::{Filled, FrameSource, Pacing, SourceError};
use crate::stage::{Stage, StageError};
use crate::stats::{PipelineReport, RingReport, SourceCounters, SourceReport, StageStats, peak_rss_kib, since};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Called in the last stage's thread with every frame that made it through.
pub type Sink = Box<dyn FnMut(&Frame) + Send>;

/// Errors starting a pipeline.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// A stage failed to start.
    #[error(transparent)]
    Stage(#[from] StageError),
    /// A thread could not be spawned.
    #[error("cannot start thread {name}: {source}")]
    Spawn {
        /// Thread name.
        name: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The pipeline was configured inconsistently.
    #[error("{0}")]
    Setup(String),
}

struct StageSpec {
    stage: Box<dyn Stage>,
    ring_name: &'static str,
    capacity: usize,
    when_full: WhenFull,
}

/// Builds a pipeline: a source, then stages in order, each with the ring that feeds it.
pub struct PipelineBuilder {
    source: Box<dyn FrameSource>,
    stages: Vec<StageSpec>,
    pool_frames: usize,
    lockstep: bool,
    max_frames: Option<u64>,
    max_scale: u32,
    depth_pixels: usize,
    sink: Option<Sink>,
    stop: Arc<AtomicBool>,
}

impl PipelineBuilder {
    /// Starts a pipeline description fed by `source`.
    pub fn new(source: Box<dyn FrameSource>) -> Self {
        Self {
            source,
            stages: Vec::new(),
            pool_frames: 10,
            lockstep: false,
            max_frames: None,
            max_scale: 1,
            depth_pixels: 0,
            sink: None,
            stop: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Appends a stage fed by a ring named `ring_name`.
    pub fn stage(
        mut self,
        ring_name: &'static str,
        capacity: usize,
        when_full: WhenFull,
        stage: Box<dyn Stage>,
    ) -> Self {
        self.stages.push(StageSpec { stage, ring_name, capacity, when_full });
        self
    }
    /// Frame slots in the pool.
    pub fn pool_frames(mut self, n: usize) -> Self {
        self.pool_frames = n;
        self
    }
    /// Lockstep mode: nothing dropped, everything in order.
    pub fn lockstep(mut self, on: bool) -> Self {
        self.lockstep = on;
        self
    }
    /// Stops after this many frames have been captured.
    pub fn max_frames(mut self, n: Option<u64>) -> Self {
        self.max_frames = n;
        self
    }
    /// Largest upscaling factor of any stage, to size the enhanced buffers.
    pub fn max_scale(mut self, s: u32) -> Self {
        self.max_scale = s.max(1);
        self
    }
    /// Size of the depth map buffer of every frame (for a depth stage), in values.
    pub fn depth_pixels(mut self, n: usize) -> Self {
        self.depth_pixels = n;
        self
    }
    /// Receives every completed frame in the last stage's thread.
    pub fn sink(mut self, sink: Sink) -> Self {
        self.sink = Some(sink);
        self
    }
    /// A flag that stops the pipeline when set (share it with a signal handler).
    pub fn stop_flag(mut self, flag: Arc<AtomicBool>) -> Self {
        self.stop = flag;
        self
    }

    /// Allocates the pool, starts every stage and spawns the threads.
    pub fn start(self) -> Result<RunningPipeline, PipelineError> {
        let Self { mut source, mut stages, pool_frames, lockstep, max_frames, max_scale, depth_pixels, sink, stop } =
            self;
        source.set_lockstep(lockstep);
        source.set_stop(Arc::clone(&stop));
        if stages.is_empty() {
            return Err(PipelineError::Setup("a pipeline needs at least one stage".into()));
        }
        for s in &mut stages {
            s.stage.start()?;
        }
        let (w, h) = source.max_frame_size();
        let truth = source.provides_ground_truth();
        let pool = FramePool::new(pool_frames, || {
            let f = Frame::with_capacity(w, h, max_scale, truth);
            if depth_pixels > 0 { f.with_depth_capacity(depth_pixels) } else { f }
        });

        let capture_stats = Arc::new(StageStats::new("capture"));
        let source_counters = Arc::new(SourceCounters::default());
        let source_error: Arc<std::sync::Mutex<Option<String>>> = Arc::default();
        let completed = Arc::new(AtomicU64::new(0));

        let mut rings = Vec::new();
        let mut stage_stats = Vec::new();
        let mut senders: Vec<RingSender> = Vec::new();
        let mut receivers: Vec<RingReceiver> = Vec::new();
        for s in &stages {
            let (tx, rx) = ring(s.ring_name, s.capacity, s.when_full, lockstep);
            rings.push(tx.monitor());
            senders.push(tx);
            receivers.push(rx);
            stage_stats.push(Arc::new(StageStats::new(s.stage.name())));
        }

        let started = Instant::now();
        let mut outputs: Vec<Option<RingSender>> = senders.drain(1..).map(Some).collect();
        outputs.push(None);
        let first_sender = senders.pop();
        let mut threads = spawn_stages(stages, receivers, outputs, sink, &stage_stats, &completed)?;
        let Some(tx) = first_sender else {
            return Err(PipelineError::Setup("no ring feeds the first stage".into()));
        };
        let ctx = SourceCtx {
            pool: pool.clone(),
            stats: Arc::clone(&capture_stats),
            counters: Arc::clone(&source_counters),
            error: Arc::clone(&source_error),
            stop: Arc::clone(&stop),
            lockstep,
            max_frames,
        };
        let source_name = source.name().to_string();
        let nominal_fps = source.nominal_fps();
        let handle = std::thread::Builder::new()
            .name("source".into())
            .spawn(move || run_source(source, tx, ctx))
            .map_err(|source| PipelineError::Spawn { name: "source".into(), source })?;
        threads.push(handle);

        Ok(RunningPipeline {
            threads,
            monitor: Monitor {
                started,
                lockstep,
                nominal_fps,
                source_name,
                capture: capture_stats,
                source: source_counters,
                source_error,
                stages: stage_stats,
                rings,
                pool,
                completed,
            },
            stop,
        })
    }
}

/// The stage threads, last first, each taking its input receiver and its output sender (none
/// for the last, which calls the sink).
fn spawn_stages(
    stages: Vec<StageSpec>,
    receivers: Vec<RingReceiver>,
    outputs: Vec<Option<RingSender>>,
    mut sink: Option<Sink>,
    stage_stats: &[Arc<StageStats>],
    completed: &Arc<AtomicU64>,
) -> Result<Vec<JoinHandle<()>>, PipelineError> {
    let mut threads = Vec::new();
    for (i, ((spec, rx), tx)) in stages.into_iter().zip(receivers).zip(outputs).enumerate().rev() {
        let stats = Arc::clone(&stage_stats[i]);
        let mut sink = if tx.is_none() { sink.take() } else { None };
        let completed = Arc::clone(completed);
        let name = format!("stage-{}", spec.stage.name());
        let mut stage = spec.stage;
        let handle = std::thread::Builder::new()
            .name(name.clone())
            .spawn(move || {
                run_stage(&mut *stage, &stats, rx, tx, sink.as_mut(), &completed);
            })
            .map_err(|source| PipelineError::Spawn { name, source })?;
        threads.push(handle);
    }
    Ok(threads)
}

struct SourceCtx {
    pool: FramePool,
    stats: Arc<StageStats>,
    counters: Arc<SourceCounters>,
    error: Arc<std::sync::Mutex<Option<String>>>,
    stop: Arc<AtomicBool>,
    lockstep: bool,
    max_frames: Option<u64>,
}

fn sleep_until(t: Instant) {
    let now = Instant::now();
    if t > now {
        std::thread::sleep(t - now);
    }
}

fn run_source(mut source: Box<dyn FrameSource>, tx: RingSender, ctx: SourceCtx) {
    let period = match source.pacing() {
        Pacing::Rate(fps) if !ctx.lockstep && fps > 0.0 => Some(Duration::from_secs_f64(1.0 / fps)),
        _ => None,
    };
    let epoch = Instant::now();
    let mut seq: u64 = 0;
    while !ctx.stop.load(Ordering::Relaxed) && ctx.max_frames.is_none_or(|m| seq < m) {
        let due = period.map(|p| epoch + p.mul_f64(seq as f64));
        if let (Some(due), Some(p)) = (due, period) {
            sleep_until(due);
            // A frame time already a whole period gone is lost, as a camera would lose it.
            let behind = Instant::now().saturating_duration_since(due);
            if behind > p {
                let mut missed = (behind.as_secs_f64() / p.as_secs_f64()).floor() as u64;
                if let Some(max) = ctx.max_frames {
                    // Frame times past the limit were never going to be captured.
                    missed = missed.min(max - seq);
                }
                ctx.counters.late.fetch_add(missed, Ordering::Relaxed);
                seq += missed;
                continue;
            }
        }
        let Some(mut frame) = take_slot(&ctx) else {
            if ctx.stop.load(Ordering::Relaxed) {
                break;
            }
            ctx.counters.pool_exhausted.fetch_add(1, Ordering::Relaxed);
            seq += 1;
            continue;
        };
        let t0 = Instant::now();
        frame.stamp.seq = seq;
        // Paced sources were captured at their due time; device-timed sources overwrite this
        // with the device's own timestamp in `fill`.
        frame.stamp.t_capture = due.unwrap_or(t0);
        match source.fill(seq, &mut frame) {
            Ok(Filled::Frame) => {
                ctx.stats.record(since(t0), since(frame.stamp.t_capture));
                ctx.counters.captured.fetch_add(1, Ordering::Relaxed);
                tx.push(frame);
            }
            Ok(Filled::End) => break,
            Err(SourceError::Skipped { input, reason }) => {
                ctx.counters.errors.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(%input, %reason, "frame skipped");
            }
            Err(e @ SourceError::Fatal { .. }) => {
                ctx.counters.errors.fetch_add(1, Ordering::Relaxed);
                tracing::error!(error = %e, "source failed");
                if let Ok(mut slot) = ctx.error.lock() {
                    *slot = Some(e.to_string());
                }
                break;
            }
        }
        seq += 1;
    }
    // Dropping `tx` closes the first ring; the stages drain behind it.
}

fn take_slot(ctx: &SourceCtx) -> Option<crate::pool::FrameHandle> {
    if !ctx.lockstep {
        return ctx.pool.try_take();
    }
    loop {
        if let Some(f) = ctx.pool.try_take() {
            return Some(f);
        }
        if ctx.stop.load(Ordering::Relaxed) {
            return None;
        }
        std::thread::sleep(Duration::from_micros(200));
    }
}

fn run_stage(
    stage: &mut dyn Stage,
    stats: &StageStats,
    rx: RingReceiver,
    tx: Option<RingSender>,
    mut sink: Option<&mut Sink>,
    completed: &AtomicU64,
) {
    if stage.keyframe_path() {
        crate::priority::enter_keyframe_path(stage.name());
    }
    while let Some(mut frame) = rx.recv() {
        let t0 = Instant::now();
        if let Err(e) = stage.process(&mut frame) {
            stats.errors.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(error = %e, "frame dropped");
            continue;
        }
        stats.record(since(t0), since(frame.stamp.t_capture));
        match &tx {
            Some(tx) => {
                tx.push(frame);
            }
            None => {
                if let Some(sink) = sink.as_mut() {
                    sink(&frame);
                }
                completed.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// Where the previous status line left off, for rates between status lines.
#[derive(Debug, Clone, Copy)]
pub struct StatusCursor {
    at: Instant,
    completed: u64,
    captured: u64,
}

impl StatusCursor {
    /// A cursor starting now, at zero frames.
    pub fn new() -> Self {
        Self { at: Instant::now(), completed: 0, captured: 0 }
    }
}

impl Default for StatusCursor {
    fn default() -> Self {
        Self::new()
    }
}

/// Live view of a running pipeline's statistics.
pub struct Monitor {
    started: Instant,
    lockstep: bool,
    nominal_fps: Option<f64>,
    source_name: String,
    capture: Arc<StageStats>,
    source: Arc<SourceCounters>,
    source_error: Arc<std::sync::Mutex<Option<String>>>,
    stages: Vec<Arc<StageStats>>,
    rings: Vec<RingMonitor>,
    pool: FramePool,
    completed: Arc<AtomicU64>,
}

impl Monitor {
    /// Frames that reached the end so far.
    pub fn completed(&self) -> u64 {
        self.completed.load(Ordering::Relaxed)
    }

    /// Frames dropped so far, anywhere.
    pub fn dropped(&self) -> u64 {
        let rings: u64 = self
            .rings
            .iter()
            .map(|r| {
                r.counters().overwritten.load(Ordering::Relaxed) + r.counters().dropped_newest.load(Ordering::Relaxed)
            })
            .sum();
        rings + self.source.pool_exhausted.load(Ordering::Relaxed)
    }

    /// The fatal source error, if the source stopped on one.
    pub fn source_error(&self) -> Option<String> {
        self.source_error.lock().ok().and_then(|e| e.clone())
    }

    /// A one-line status: throughput since `prev`, end-to-end latency, drops, pool use.
    pub fn status_line(&self, prev: &mut StatusCursor) -> String {
        let now = Instant::now();
        let done = self.completed();
        let captured = self.source.captured.load(Ordering::Relaxed);
        let dt = now.saturating_duration_since(prev.at).as_secs_f64().max(1e-9);
        let fps = (done - prev.completed.min(done)) as f64 / dt;
        let source_fps = (captured - prev.captured.min(captured)) as f64 / dt;
        *prev = StatusCursor { at: now, completed: done, captured };
        let source = match self.nominal_fps {
            Some(nominal) if !self.lockstep && source_fps < 0.9 * nominal => {
                format!("source {source_fps:.1} fps, SLOWER than the configured {nominal:.1}")
            }
            Some(nominal) if !self.lockstep => format!("source {source_fps:.1}/{nominal:.1} fps"),
            _ => format!("source {source_fps:.1} fps"),
        };
        let last = self.stages.last().map(|s| s.report());
        let (p50, p99) = last.map_or((0, 0), |r| (r.since_capture_us.p50, r.since_capture_us.p99));
        let drops: Vec<String> = self
            .rings
            .iter()
            .map(|r| {
                let c = r.counters();
                format!(
                    "{} {}",
                    r.name(),
                    c.overwritten.load(Ordering::Relaxed) + c.dropped_newest.load(Ordering::Relaxed)
                )
            })
            .collect();
        format!(
            "frames {done} ({fps:.1} fps) | {source} | capture->end p50 {:.1} ms p99 {:.1} ms | drops: {}, pool {} | late {} | errors {} | pool free {}/{}",
            p50 as f64 / 1000.0,
            p99 as f64 / 1000.0,
            drops.join(", "),
            self.source.pool_exhausted.load(Ordering::Relaxed),
            self.source.late.load(Ordering::Relaxed),
            self.source.errors.load(Ordering::Relaxed),
            self.pool.free(),
            self.pool.slots(),
        )
    }

    /// The full report as of now.
    pub fn report(&self) -> PipelineReport {
        let duration_s = since(self.started).as_secs_f64();
        let completed = self.completed();
        let mut stages = vec![self.capture.report()];
        stages.extend(self.stages.iter().map(|s| s.report()));
        let rings: Vec<RingReport> = self
            .rings
            .iter()
            .map(|r| RingReport {
                name: r.name().to_string(),
                capacity: r.capacity(),
                when_full: match r.policy() {
                    WhenFull::OverwriteOldest => "overwrite-oldest".into(),
                    WhenFull::DropNewest => "drop-newest".into(),
                },
                pushed: r.counters().pushed.load(Ordering::Relaxed),
                overwritten: r.counters().overwritten.load(Ordering::Relaxed),
                dropped_newest: r.counters().dropped_newest.load(Ordering::Relaxed),
            })
            .collect();
        PipelineReport {
            lockstep: self.lockstep,
            duration_s,
            completed,
            fps: completed as f64 / duration_s.max(1e-9),
            dropped_total: self.dropped(),
            source: SourceReport {
                name: self.source_name.clone(),
                captured: self.source.captured.load(Ordering::Relaxed),
                errors: self.source.errors.load(Ordering::Relaxed),
                late: self.source.late.load(Ordering::Relaxed),
                pool_exhausted: self.source.pool_exhausted.load(Ordering::Relaxed),
            },
            stages,
            rings,
            pool_slots: self.pool.slots(),
            peak_rss_kib: peak_rss_kib(),
            source_error: self.source_error(),
            panicked: Vec::new(),
        }
    }
}

/// A started pipeline.
pub struct RunningPipeline {
    threads: Vec<JoinHandle<()>>,
    monitor: Monitor,
    stop: Arc<AtomicBool>,
}

impl RunningPipeline {
    /// Live statistics.
    pub fn monitor(&self) -> &Monitor {
        &self.monitor
    }

    /// Asks the source to stop; the stages then drain.
    pub fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    /// True once every thread has ended.
    pub fn is_finished(&self) -> bool {
        self.threads.iter().all(|t| t.is_finished())
    }

    /// Waits for every thread to end (after `stop`, a frame limit or the end of the source)
    /// and returns the final report, which names every thread that panicked. (A stage that
    /// panics ends its thread; the ring before it then drops what it is given, so the other
    /// threads still finish.)
    pub fn join(self) -> PipelineReport {
        let mut panicked = Vec::new();
        for t in self.threads {
            let name = t.thread().name().unwrap_or("unnamed").to_string();
            if t.join().is_err() {
                tracing::error!(thread = %name, "a pipeline thread panicked");
                panicked.push(name);
            }
        }
        let mut report = self.monitor.report();
        report.panicked = panicked;
        report
    }
}
