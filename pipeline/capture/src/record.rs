//! Recording: every frame a source captures is written to a directory with its capture time,
//! within a disk budget, by a writer thread — the capture loop only copies the frame into a
//! preallocated job and never waits; when the writer falls behind, the frame is left out of the
//! recording and counted. In lockstep mode the capture waits for the writer instead, so a
//! recording holds every frame.
//!
//! ```text
//! DIR/recording.json   what was recorded: source, size, rate, start time, format version
//! DIR/index.tsv        seq <TAB> capture time in ns since the first frame <TAB> file
//! DIR/frames/NNNNNNNN.png   lossless RGB, or NNNNNNNN.jpg: the device's MJPEG as delivered
//! ```
//!
//! [`crate::replay::ReplaySource`] plays such a directory at its recorded timing.

use crossbeam_queue::ArrayQueue;
use crossbeam_utils::sync::{Parker, Unparker};
use endo_core::frame::Frame;
use endo_core::source::{Filled, FrameSource, Pacing, SourceError};
use std::fmt::Write as _;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Frames that may wait for the writer at once.
const QUEUE: usize = 8;

/// How frames are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordFormat {
    /// Lossless PNG of the RGB frame.
    Png,
    /// The device's compressed frame (MJPEG) as delivered where there is one, else PNG.
    AsDelivered,
}

/// Counters of a recording.
#[derive(Debug, Default)]
pub struct RecordCounters {
    /// Frames written.
    pub written: AtomicU64,
    /// Frames left out because the writer was behind.
    pub dropped: AtomicU64,
    /// Frames left out because the disk budget was used up.
    pub over_budget: AtomicU64,
    /// Frames that failed to write (I/O error).
    pub failed: AtomicU64,
    /// Bytes written.
    pub bytes: AtomicU64,
}

struct Job {
    seq: u64,
    t_ns: u64,
    width: u32,
    height: u32,
    rgb: Vec<u8>,
    encoded: Vec<u8>,
}

struct Shared {
    free: ArrayQueue<Job>,
    full: ArrayQueue<Job>,
    closing: AtomicBool,
    counters: RecordCounters,
    wake_writer: Unparker,
}

/// A source that records what another source captures.
pub struct RecordingSource<S: FrameSource> {
    inner: S,
    dir: PathBuf,
    shared: Arc<Shared>,
    writer: Option<std::thread::JoinHandle<()>>,
    first: Option<Instant>,
    lockstep: bool,
}

/// Why a recording could not start.
#[derive(Debug, thiserror::Error)]
#[error("recording to {dir}: {reason}")]
pub struct RecordError {
    /// The recording directory.
    pub dir: String,
    /// What went wrong.
    pub reason: String,
}

impl<S: FrameSource> RecordingSource<S> {
    /// Records `inner`'s frames into `dir` (created; it must not already hold a recording),
    /// writing at most `budget_bytes`.
    pub fn new(inner: S, dir: &Path, budget_bytes: u64, format: RecordFormat, fps: f64) -> Result<Self, RecordError> {
        let fail = |reason: String| RecordError { dir: dir.display().to_string(), reason };
        if dir.join("index.tsv").exists() {
            return Err(fail("already holds a recording (index.tsv); choose another directory".into()));
        }
        std::fs::create_dir_all(dir.join("frames")).map_err(|e| fail(format!("cannot create: {e}")))?;
        let (w, h) = inner.max_frame_size();
        let meta = format!(
            "{{\n  \"format\": \"endo-edge recording\",\n  \"version\": 1,\n  \"source\": {:?},\n  \"max_width\": {w},\n  \"max_height\": {h},\n  \"fps\": {fps},\n  \"started_unix_s\": {}\n}}\n",
            inner.name(),
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs())
        );
        std::fs::write(dir.join("recording.json"), meta)
            .map_err(|e| fail(format!("cannot write recording.json: {e}")))?;
        let mut index =
            std::fs::File::create(dir.join("index.tsv")).map_err(|e| fail(format!("cannot write index.tsv: {e}")))?;
        writeln!(index, "# seq\tt_capture_ns\tfile").map_err(|e| fail(e.to_string()))?;
        let px = w as usize * h as usize;
        let free = ArrayQueue::new(QUEUE);
        for _ in 0..QUEUE {
            let job = Job {
                seq: 0,
                t_ns: 0,
                width: 0,
                height: 0,
                rgb: Vec::with_capacity(px * 3),
                encoded: Vec::with_capacity(px),
            };
            // Cannot fail: the queue was made for QUEUE jobs.
            let _ = free.push(job);
        }
        let parker = Parker::new();
        let shared = Arc::new(Shared {
            free,
            full: ArrayQueue::new(QUEUE),
            closing: AtomicBool::new(false),
            counters: RecordCounters::default(),
            wake_writer: parker.unparker().clone(),
        });
        let writer_shared = Arc::clone(&shared);
        let writer_dir = dir.to_path_buf();
        let writer = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || write_loop(&writer_shared, &writer_dir, index, budget_bytes, format, &parker))
            .map_err(|e| fail(format!("cannot start the writer thread: {e}")))?;
        Ok(Self { inner, dir: dir.to_path_buf(), shared, writer: Some(writer), first: None, lockstep: false })
    }

    /// The recording's counters.
    pub fn counters(&self) -> &RecordCounters {
        &self.shared.counters
    }
}

fn write_loop(
    shared: &Shared,
    dir: &Path,
    mut index: std::fs::File,
    budget: u64,
    format: RecordFormat,
    parker: &Parker,
) {
    let c = &shared.counters;
    // Once the budget is reached the recording ends there, without gaps from smaller frames.
    let mut budget_reached = false;
    let mut line = String::with_capacity(64);
    loop {
        let Some(mut job) = shared.full.pop() else {
            if shared.closing.load(Ordering::Acquire) && shared.full.is_empty() {
                break;
            }
            parker.park_timeout(Duration::from_millis(5));
            continue;
        };
        let as_jpeg = format == RecordFormat::AsDelivered && !job.encoded.is_empty();
        let name = format!("frames/{:08}.{}", job.seq, if as_jpeg { "jpg" } else { "png" });
        let bytes = if as_jpeg { Ok(std::mem::take(&mut job.encoded)) } else { encode_png(&job) };
        match bytes {
            Ok(data) if budget_reached || c.bytes.load(Ordering::Relaxed) + data.len() as u64 > budget => {
                c.over_budget.fetch_add(1, Ordering::Relaxed);
                if !budget_reached {
                    tracing::warn!(dir = %dir.display(), budget, "recording disk budget reached; later frames are not recorded");
                    budget_reached = true;
                }
                if as_jpeg {
                    job.encoded = data;
                }
            }
            Ok(data) => {
                // One write per index line, so that a crash leaves at most one torn last line.
                line.clear();
                let _ = writeln!(line, "{}\t{}\t{}", job.seq, job.t_ns, name);
                let written = std::fs::write(dir.join(&name), &data).and_then(|()| index.write_all(line.as_bytes()));
                match written {
                    Ok(()) => {
                        c.written.fetch_add(1, Ordering::Relaxed);
                        c.bytes.fetch_add(data.len() as u64, Ordering::Relaxed);
                    }
                    Err(e) => {
                        c.failed.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(file = %dir.join(&name).display(), error = %e, "frame not recorded");
                    }
                }
                if as_jpeg {
                    job.encoded = data;
                }
            }
            Err(e) => {
                c.failed.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(seq = job.seq, error = %e, "frame not recorded");
            }
        }
        job.encoded.clear();
        // Cannot fail: every job came from `free`, which has room for all of them.
        let _ = shared.free.push(job);
    }
    // The index reaches the disk when the recording closes.
    if let Err(e) = index.flush().and_then(|()| index.sync_all()) {
        tracing::warn!(dir = %dir.display(), error = %e, "recording index not synced to disk");
    }
}

fn encode_png(job: &Job) -> Result<Vec<u8>, String> {
    use image::ImageEncoder;
    let mut out = Vec::with_capacity(job.rgb.len() / 2);
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(&job.rgb, job.width, job.height, image::ExtendedColorType::Rgb8)
    .map_err(|e| e.to_string())?;
    Ok(out)
}

impl<S: FrameSource> Drop for RecordingSource<S> {
    /// Finishes the recording: the writer drains what is queued and closes the index.
    fn drop(&mut self) {
        self.shared.closing.store(true, Ordering::Release);
        self.shared.wake_writer.unpark();
        if let Some(w) = self.writer.take() {
            let _ = w.join();
        }
        let c = &self.shared.counters;
        tracing::info!(
            dir = %self.dir.display(),
            written = c.written.load(Ordering::Relaxed),
            dropped = c.dropped.load(Ordering::Relaxed),
            over_budget = c.over_budget.load(Ordering::Relaxed),
            failed = c.failed.load(Ordering::Relaxed),
            mib = c.bytes.load(Ordering::Relaxed) as f64 / 1_048_576.0,
            "recording closed"
        );
    }
}

impl<S: FrameSource> FrameSource for RecordingSource<S> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn max_frame_size(&self) -> (u32, u32) {
        self.inner.max_frame_size()
    }
    fn provides_ground_truth(&self) -> bool {
        self.inner.provides_ground_truth()
    }
    fn pacing(&self) -> Pacing {
        self.inner.pacing()
    }
    fn set_lockstep(&mut self, on: bool) {
        self.lockstep = on;
        self.inner.set_lockstep(on);
    }
    fn encoded(&self) -> Option<&[u8]> {
        self.inner.encoded()
    }
    fn nominal_fps(&self) -> Option<f64> {
        self.inner.nominal_fps()
    }

    fn fill(&mut self, seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
        let filled = self.inner.fill(seq, frame)?;
        if filled == Filled::Frame {
            let first = *self.first.get_or_insert(frame.stamp.t_capture);
            let mut job = self.shared.free.pop();
            // In lockstep mode nothing is dropped: wait for the writer instead.
            while job.is_none() && self.lockstep {
                std::thread::sleep(Duration::from_micros(200));
                job = self.shared.free.pop();
            }
            match job {
                Some(mut job) => {
                    job.seq = seq;
                    job.t_ns = u64::try_from(frame.stamp.t_capture.saturating_duration_since(first).as_nanos())
                        .unwrap_or(u64::MAX);
                    job.width = frame.raw.width();
                    job.height = frame.raw.height();
                    job.rgb.clear();
                    job.rgb.extend_from_slice(frame.raw.as_bytes());
                    job.encoded.clear();
                    if let Some(bytes) = self.inner.encoded() {
                        job.encoded.extend_from_slice(bytes);
                    }
                    // Cannot fail: `full` has room for every job.
                    let _ = self.shared.full.push(job);
                    self.shared.wake_writer.unpark();
                }
                None => {
                    self.shared.counters.dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        Ok(filled)
    }
}
