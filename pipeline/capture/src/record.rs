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
    /// Frames left out because the disk was full; the recording stopped at the first.
    pub disk_full: AtomicU64,
    /// Bytes written.
    pub bytes: AtomicU64,
    /// Flushes to the disk (every `record.sync_interval_s`, and at close).
    pub syncs: AtomicU64,
    /// Set when the recording stopped early (disk full); later frames count in `disk_full`.
    pub stopped: AtomicBool,
}

impl RecordCounters {
    /// Frames captured but not in the recording for a reason other than the configured budget:
    /// the writer behind, a write error, a full disk.
    pub fn lost(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
            + self.failed.load(Ordering::Relaxed)
            + self.disk_full.load(Ordering::Relaxed)
    }
}

impl std::fmt::Display for RecordCounters {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        write!(
            f,
            "rec {} frames {:.0} MiB, lost {} (behind {}, failed {}, disk full {}), over budget {}{}",
            g(&self.written),
            g(&self.bytes) as f64 / 1_048_576.0,
            self.lost(),
            g(&self.dropped),
            g(&self.failed),
            g(&self.disk_full),
            g(&self.over_budget),
            if self.stopped.load(Ordering::Relaxed) { ", STOPPED: disk full" } else { "" }
        )
    }
}

/// Where a recording's files go: the disk, or a stand-in that fails on purpose.
pub trait Storage: Send + 'static {
    /// Writes a whole new file.
    fn write_file(&mut self, path: &Path, data: &[u8]) -> std::io::Result<()>;
    /// Flushes everything written so far to stable storage.
    fn sync(&mut self, dir: &Path) -> std::io::Result<()>;
}

/// The disk: plain files, flushed with `fsync` of each file written since the last flush.
#[derive(Default)]
pub struct Disk {
    unsynced: Vec<PathBuf>,
}

impl Storage for Disk {
    fn write_file(&mut self, path: &Path, data: &[u8]) -> std::io::Result<()> {
        std::fs::write(path, data)?;
        self.unsynced.push(path.to_path_buf());
        Ok(())
    }

    fn sync(&mut self, dir: &Path) -> std::io::Result<()> {
        for p in self.unsynced.drain(..) {
            std::fs::File::open(&p)?.sync_all()?;
        }
        // The directories hold the new names.
        std::fs::File::open(dir.join("frames"))?.sync_all()?;
        std::fs::File::open(dir)?.sync_all()
    }
}

/// True for the errors of a full disk or an exhausted quota.
fn is_disk_full(e: &std::io::Error) -> bool {
    matches!(e.kind(), std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded)
}

/// How a recording is written.
pub struct RecordOptions {
    /// Disk budget in bytes.
    pub budget_bytes: u64,
    /// PNG, or the device's MJPEG.
    pub format: RecordFormat,
    /// The source's frame rate, for the metadata.
    pub fps: f64,
    /// Time between flushes to the disk.
    pub sync_interval: Duration,
    /// Where the files go.
    pub storage: Box<dyn Storage>,
}

impl RecordOptions {
    /// To the disk, flushed every 5 s.
    pub fn new(budget_bytes: u64, format: RecordFormat, fps: f64) -> Self {
        Self { budget_bytes, format, fps, sync_interval: Duration::from_secs(5), storage: Box::new(Disk::default()) }
    }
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
    counters: Arc<RecordCounters>,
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
    stop: Option<Arc<AtomicBool>>,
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
    /// writing at most `budget_bytes`, flushed to the disk every 5 s.
    pub fn new(inner: S, dir: &Path, budget_bytes: u64, format: RecordFormat, fps: f64) -> Result<Self, RecordError> {
        Self::with_options(inner, dir, RecordOptions::new(budget_bytes, format, fps))
    }

    /// Records `inner`'s frames into `dir` as `opts` say.
    pub fn with_options(inner: S, dir: &Path, opts: RecordOptions) -> Result<Self, RecordError> {
        let RecordOptions { budget_bytes, format, fps, sync_interval, storage } = opts;
        let fail = |reason: String| RecordError { dir: dir.display().to_string(), reason };
        if dir.join("index.tsv").exists() {
            return Err(fail("already holds a recording (index.tsv); choose another directory".into()));
        }
        std::fs::create_dir_all(dir.join("frames")).map_err(|e| fail(format!("cannot create: {e}")))?;
        let (w, h) = inner.max_frame_size();
        let meta = format!(
            "{{\n  \"format\": \"{RECORDING_FORMAT}\",\n  \"version\": {RECORDING_VERSION},\n  \"source\": {:?},\n  \"max_width\": {w},\n  \"max_height\": {h},\n  \"fps\": {fps},\n  \"started_unix_s\": {}\n}}\n",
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
            counters: Arc::default(),
            wake_writer: parker.unparker().clone(),
        });
        let writer_shared = Arc::clone(&shared);
        let writer_dir = dir.to_path_buf();
        let writer = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                let mut w = Writer {
                    shared: &writer_shared,
                    dir: &writer_dir,
                    index,
                    storage,
                    budget: budget_bytes,
                    budget_reached: false,
                    sync_interval,
                    last_sync: Instant::now(),
                };
                w.run(format, &parker);
            })
            .map_err(|e| fail(format!("cannot start the writer thread: {e}")))?;
        Ok(Self {
            inner,
            dir: dir.to_path_buf(),
            shared,
            writer: Some(writer),
            first: None,
            lockstep: false,
            stop: None,
        })
    }

    /// The recording's counters.
    pub fn counters(&self) -> &RecordCounters {
        &self.shared.counters
    }

    /// The recording's counters, to read while the pipeline owns the source.
    pub fn counters_handle(&self) -> Arc<RecordCounters> {
        Arc::clone(&self.shared.counters)
    }
}

/// The `format` of `recording.json`.
pub const RECORDING_FORMAT: &str = "endo-edge recording";
/// The `version` of `recording.json` this build writes and reads.
pub const RECORDING_VERSION: u32 = 1;

/// The writer thread's state.
struct Writer<'a> {
    shared: &'a Shared,
    dir: &'a Path,
    index: std::fs::File,
    storage: Box<dyn Storage>,
    budget: u64,
    /// Once the budget is reached the recording ends there, without gaps from smaller frames.
    budget_reached: bool,
    sync_interval: Duration,
    last_sync: Instant,
}

impl Writer<'_> {
    fn run(&mut self, format: RecordFormat, parker: &Parker) {
        let mut line = String::with_capacity(64);
        loop {
            let Some(mut job) = self.shared.full.pop() else {
                if self.shared.closing.load(Ordering::Acquire) && self.shared.full.is_empty() {
                    break;
                }
                parker.park_timeout(Duration::from_millis(5));
                continue;
            };
            self.write(&mut job, format, &mut line);
            job.encoded.clear();
            // Cannot fail: every job came from `free`, which has room for all of them.
            let _ = self.shared.free.push(job);
            if self.last_sync.elapsed() >= self.sync_interval {
                self.sync();
            }
        }
        // Everything reaches the disk when the recording closes.
        self.sync();
    }

    fn sync(&mut self) {
        self.last_sync = Instant::now();
        let r = self.index.flush().and_then(|()| self.index.sync_all()).and_then(|()| self.storage.sync(self.dir));
        match r {
            Ok(()) => {
                self.shared.counters.syncs.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => tracing::warn!(dir = %self.dir.display(), error = %e, "recording not flushed to disk"),
        }
    }

    fn write(&mut self, job: &mut Job, format: RecordFormat, line: &mut String) {
        let c = &self.shared.counters;
        if c.stopped.load(Ordering::Relaxed) {
            c.disk_full.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let as_jpeg = format == RecordFormat::AsDelivered && !job.encoded.is_empty();
        let name = format!("frames/{:08}.{}", job.seq, if as_jpeg { "jpg" } else { "png" });
        let data = if as_jpeg { Ok(std::mem::take(&mut job.encoded)) } else { encode_png(job) };
        let data = match data {
            Ok(data) => data,
            Err(e) => {
                c.failed.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(seq = job.seq, error = %e, "frame not recorded");
                return;
            }
        };
        if self.budget_reached || c.bytes.load(Ordering::Relaxed) + data.len() as u64 > self.budget {
            c.over_budget.fetch_add(1, Ordering::Relaxed);
            if !self.budget_reached {
                tracing::warn!(dir = %self.dir.display(), budget = self.budget, "recording disk budget reached; later frames are not recorded");
                self.budget_reached = true;
            }
        } else {
            // One write per index line, so that a crash leaves at most one torn last line.
            line.clear();
            let _ = writeln!(line, "{}\t{}\t{}", job.seq, job.t_ns, name);
            let path = self.dir.join(&name);
            let written = self.storage.write_file(&path, &data).and_then(|()| self.index.write_all(line.as_bytes()));
            match written {
                Ok(()) => {
                    c.written.fetch_add(1, Ordering::Relaxed);
                    c.bytes.fetch_add(data.len() as u64, Ordering::Relaxed);
                }
                Err(e) => {
                    // No partial file stays behind.
                    let _ = std::fs::remove_file(&path);
                    if is_disk_full(&e) {
                        c.disk_full.fetch_add(1, Ordering::Relaxed);
                        c.stopped.store(true, Ordering::Relaxed);
                        tracing::error!(file = %path.display(), error = %e, "disk full: the recording stops here (the frames before are kept)");
                    } else {
                        c.failed.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(file = %path.display(), error = %e, "frame not recorded");
                    }
                }
            }
        }
        if as_jpeg {
            job.encoded = data;
        }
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
            disk_full = c.disk_full.load(Ordering::Relaxed),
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
    fn set_stop(&mut self, stop: Arc<AtomicBool>) {
        self.stop = Some(Arc::clone(&stop));
        self.inner.set_stop(stop);
    }
    fn encoded(&self) -> Option<&[u8]> {
        self.inner.encoded()
    }
    fn nominal_fps(&self) -> Option<f64> {
        self.inner.nominal_fps()
    }
    fn item_names(&self) -> Option<Vec<String>> {
        self.inner.item_names()
    }

    fn fill(&mut self, seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
        let filled = self.inner.fill(seq, frame)?;
        if filled == Filled::Frame {
            let first = *self.first.get_or_insert(frame.stamp.t_capture);
            let mut job = self.shared.free.pop();
            // In lockstep mode nothing is dropped: wait for the writer instead.
            while job.is_none() && self.lockstep && !self.stop.as_ref().is_some_and(|s| s.load(Ordering::Relaxed)) {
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
