//! Keyframe textures refined off the real-time path.
//!
//! A slow enhancer (the OmDF-SR network takes most of a second per keyframe on two cores) cannot
//! run in the frame pipeline without making frames late. With a [`TextureRefiner`] the map stage
//! hands each keyframe to the mapper at once, with its plain (preprocessed) texture, and also
//! copies that image into one of a few preallocated jobs for the refiner's own thread. The mapper
//! fuses and publishes the keyframe's chunks straight away; when the refined texture comes back,
//! it replaces the keyframe's texture in the map and every chunk coloured from that keyframe is
//! emitted again (a new version).
//!
//! In real time a full job queue gives up its oldest waiting job for the newest keyframe
//! (counted as skipped), so the stage never waits; in lockstep the stage waits instead, so every
//! keyframe is refined. A result whose keyframe has already left the map (evicted, or never
//! fused) is counted as unused. The refiner's state is reset when the tracker starts a new
//! segment, so nothing is carried across a tracking loss.

use endo_core::frame::Frame;
use endo_core::image::RgbImage;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crossbeam_queue::ArrayQueue;
use crossbeam_utils::sync::{Parker, Unparker};

use super::MapCounters;
use super::report::MapLatency;

/// An enhancer run on keyframe textures in a thread of its own.
pub trait TextureRefiner: Send {
    /// What it is, for the log and the report (`omdf-sr x2 (file)`).
    fn describe(&self) -> String;
    /// Output pixels per input pixel along each axis.
    fn scale(&self) -> u32;
    /// Refines the RGB8 image `rgb` (`w × h`) into `out` (`3 · w·s · h·s` bytes).
    fn refine(&mut self, rgb: &[u8], w: u32, h: u32, out: &mut [u8]) -> Result<(), String>;
    /// Forgets what earlier images left (a new tracking segment starts).
    fn reset(&mut self);
}

/// One keyframe's texture on its way through the refiner.
pub(crate) struct Job {
    /// The keyframe's frame sequence number: how the result finds its keyframe.
    pub(crate) seq: u64,
    /// The tracker's segment, to reset the refiner across a loss.
    pub(crate) segment: u32,
    /// Capture time of the keyframe.
    pub(crate) t_capture: Instant,
    /// When the job was queued.
    pub(crate) queued: Instant,
    /// The plain texture.
    pub(crate) input: RgbImage,
    /// The refined texture (valid when `ok`).
    pub(crate) output: RgbImage,
    /// True when the refiner succeeded.
    pub(crate) ok: bool,
}

/// Jobs between the map stage, the refiner thread and the mapper.
pub(crate) struct Jobs {
    /// Waiting for the refiner.
    pub(crate) waiting: ArrayQueue<Box<Job>>,
    /// Refined, waiting for the mapper.
    pub(crate) done: ArrayQueue<Box<Job>>,
    /// Free buffers.
    pub(crate) free: ArrayQueue<Box<Job>>,
    /// Set by the mapper once no keyframe can come any more.
    pub(crate) closed: AtomicBool,
    /// Set by the refiner thread when it has finished every job it will ever take.
    pub(crate) refiner_done: AtomicBool,
    pub(crate) wake_refiner: Unparker,
    /// Scale of the refiner's output.
    pub(crate) scale: u32,
}

impl Jobs {
    /// `queue` jobs may wait; two more buffers are in the refiner's and the mapper's hands.
    pub(crate) fn new(queue: usize, raw_px: usize, scale: u32, wake_refiner: Unparker) -> Self {
        let queue = queue.clamp(1, 8);
        let buffers = queue + 2;
        let free = ArrayQueue::new(buffers);
        for _ in 0..buffers {
            let _ = free.push(Box::new(Job {
                seq: 0,
                segment: 0,
                t_capture: Instant::now(),
                queued: Instant::now(),
                input: RgbImage::with_capacity(raw_px),
                output: RgbImage::with_capacity(raw_px * (scale as usize).pow(2)),
                ok: false,
            }));
        }
        Self {
            waiting: ArrayQueue::new(queue),
            done: ArrayQueue::new(buffers),
            free,
            closed: AtomicBool::new(false),
            refiner_done: AtomicBool::new(false),
            wake_refiner,
            scale,
        }
    }

    /// Queues `frame`'s plain texture (the map stage, after the keyframe was handed over). In
    /// real time, with no free buffer, the oldest waiting job is given up (counted); in
    /// lockstep this waits. False when the refiner is gone or the texture does not fit.
    pub(crate) fn submit(&self, frame: &Frame, lockstep: bool, counters: &MapCounters) -> bool {
        let mut job = loop {
            if let Some(j) = self.free.pop() {
                break j;
            }
            if self.refiner_done.load(Ordering::Acquire) {
                return false;
            }
            if !lockstep && let Some(j) = self.waiting.pop() {
                counters.sr_skipped.fetch_add(1, Ordering::Relaxed);
                break j;
            }
            self.wake_refiner.unpark();
            std::thread::sleep(Duration::from_micros(200));
        };
        if frame.pre.is_empty() || job.input.copy_from(&frame.pre).is_err() {
            let _ = self.free.push(job);
            counters.sr_failed.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        job.seq = frame.stamp.seq;
        job.segment = frame.pose.segment;
        job.t_capture = frame.stamp.t_capture;
        job.queued = Instant::now();
        job.ok = false;
        // `waiting` holds at most `queue` jobs and at most `queue + 2` exist: a push fails only
        // while the refiner is between jobs; it then takes one within its poll period.
        let mut item = job;
        loop {
            match self.waiting.push(item) {
                Ok(()) => break,
                Err(back) => {
                    item = back;
                    if !lockstep && let Some(old) = self.waiting.pop() {
                        counters.sr_skipped.fetch_add(1, Ordering::Relaxed);
                        let _ = self.free.push(old);
                        continue;
                    }
                    if self.refiner_done.load(Ordering::Acquire) {
                        let _ = self.free.push(item);
                        return false;
                    }
                    self.wake_refiner.unpark();
                    std::thread::sleep(Duration::from_micros(200));
                }
            }
        }
        counters.sr_queued.fetch_add(1, Ordering::Relaxed);
        self.wake_refiner.unpark();
        true
    }
}

/// The refiner thread: takes jobs until the mapper closes the queue and it is empty.
pub(crate) fn run_refiner(
    mut refiner: Box<dyn TextureRefiner>,
    jobs: Arc<Jobs>,
    parker: Parker,
    wake_mapper: Unparker,
    counters: Arc<MapCounters>,
    latency: Arc<std::sync::Mutex<MapLatency>>,
) {
    struct Done(Arc<Jobs>, Unparker);
    impl Drop for Done {
        fn drop(&mut self) {
            self.0.refiner_done.store(true, Ordering::Release);
            self.1.unpark();
        }
    }
    let _done = Done(Arc::clone(&jobs), wake_mapper.clone());
    let mut segment = None;
    loop {
        let Some(mut job) = jobs.waiting.pop() else {
            if jobs.closed.load(Ordering::Acquire) && jobs.waiting.is_empty() {
                break;
            }
            parker.park_timeout(Duration::from_millis(50));
            continue;
        };
        if segment.is_some_and(|s| s != job.segment) {
            refiner.reset();
        }
        segment = Some(job.segment);
        let (w, h) = (job.input.width(), job.input.height());
        let s = jobs.scale;
        let t0 = Instant::now();
        let Job { input, output, .. } = &mut *job;
        job.ok = match output.set_size(w * s, h * s) {
            Ok(()) => match refiner.refine(input.as_bytes(), w, h, output.as_bytes_mut()) {
                Ok(()) => true,
                Err(e) => {
                    tracing::warn!(seq = job.seq, "keyframe texture not refined: {e}");
                    false
                }
            },
            Err(e) => {
                tracing::warn!(seq = job.seq, "keyframe texture not refined: {e}");
                false
            }
        };
        if job.ok {
            let us = (t0.elapsed().as_micros() as u64).max(1);
            counters.sr_last_us.store(us, Ordering::Relaxed);
            if let Ok(mut l) = latency.lock() {
                let _ = l.sr_compute_us.record(us);
            }
        } else {
            counters.sr_failed.fetch_add(1, Ordering::Relaxed);
        }
        // `done` has room for every buffer there is.
        if let Err(j) = jobs.done.push(job) {
            let _ = jobs.free.push(j);
        }
        wake_mapper.unpark();
    }
}
