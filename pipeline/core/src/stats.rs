//! Latency histograms and counters, and the report a run ends with.
//!
//! Histograms are `hdrhistogram` in microseconds from 1 µs to 60 s at 3 significant digits,
//! allocated once; recording never allocates (values above the range saturate).

use hdrhistogram::Histogram;
use serde::Serialize;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Highest latency a histogram tracks, in microseconds.
const MAX_US: u64 = 60_000_000;

fn histogram() -> Histogram<u64> {
    // Cannot fail: the bounds are constants that satisfy hdrhistogram's rules.
    Histogram::new_with_bounds(1, MAX_US, 3).unwrap_or_else(|_| unreachable!("valid bounds"))
}

fn micros(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX).max(1)
}

/// Latency statistics of one stage.
#[derive(Debug)]
pub struct StageStats {
    name: &'static str,
    own: Mutex<Histogram<u64>>,
    since_capture: Mutex<Histogram<u64>>,
    /// Frames this stage finished.
    pub processed: AtomicU64,
    /// Frames this stage failed on (logged and counted, then passed on or dropped).
    pub errors: AtomicU64,
}

impl StageStats {
    /// Empty statistics for the stage `name`.
    pub fn new(name: &'static str) -> Self {
        Self {
            name,
            own: Mutex::new(histogram()),
            since_capture: Mutex::new(histogram()),
            processed: AtomicU64::new(0),
            errors: AtomicU64::new(0),
        }
    }

    /// The stage's name.
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// Records one frame: the stage's own time and the time since the frame was captured.
    pub fn record(&self, own: Duration, since_capture: Duration) {
        if let Ok(mut h) = self.own.lock() {
            h.saturating_record(micros(own));
        }
        if let Ok(mut h) = self.since_capture.lock() {
            h.saturating_record(micros(since_capture));
        }
        self.processed.fetch_add(1, Ordering::Relaxed);
    }

    /// A snapshot for reports.
    pub fn report(&self) -> StageReport {
        let summary = |h: &Mutex<Histogram<u64>>| h.lock().map(|h| Percentiles::of(&h)).unwrap_or_default();
        StageReport {
            name: self.name.to_string(),
            processed: self.processed.load(Ordering::Relaxed),
            errors: self.errors.load(Ordering::Relaxed),
            latency_us: summary(&self.own),
            since_capture_us: summary(&self.since_capture),
        }
    }
}

/// Counters of the source thread.
#[derive(Debug, Default)]
pub struct SourceCounters {
    /// Frames captured and handed to the pipeline.
    pub captured: AtomicU64,
    /// Frames the source could not deliver (unreadable file, corrupt data); logged and skipped.
    pub errors: AtomicU64,
    /// Frame times missed because capture ran late (real-time mode only).
    pub late: AtomicU64,
    /// Frames dropped because no pool slot was free (real-time mode only).
    pub pool_exhausted: AtomicU64,
}

/// p50 / p99 / max / mean of a histogram, in microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Percentiles {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50: u64,
    /// 99th percentile.
    pub p99: u64,
    /// Largest.
    pub max: u64,
    /// Mean.
    pub mean: f64,
}

impl Percentiles {
    /// Summarises `h`.
    pub fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        Self {
            count: h.len(),
            p50: h.value_at_quantile(0.5),
            p99: h.value_at_quantile(0.99),
            max: h.max(),
            mean: h.mean(),
        }
    }
}

/// One stage in a report.
#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    /// Stage name.
    pub name: String,
    /// Frames finished.
    pub processed: u64,
    /// Frames failed.
    pub errors: u64,
    /// The stage's own processing time.
    pub latency_us: Percentiles,
    /// Time from capture to the end of this stage.
    pub since_capture_us: Percentiles,
}

/// One ring in a report.
#[derive(Debug, Clone, Serialize)]
pub struct RingReport {
    /// Ring name.
    pub name: String,
    /// Capacity in frames.
    pub capacity: usize,
    /// Policy when full.
    pub when_full: String,
    /// Frames accepted.
    pub pushed: u64,
    /// Queued frames evicted.
    pub overwritten: u64,
    /// New frames refused.
    pub dropped_newest: u64,
}

/// The source in a report.
#[derive(Debug, Clone, Serialize)]
pub struct SourceReport {
    /// Source name.
    pub name: String,
    /// Frames captured.
    pub captured: u64,
    /// Frames skipped for errors.
    pub errors: u64,
    /// Frame times missed for running late.
    pub late: u64,
    /// Frames dropped with no free pool slot.
    pub pool_exhausted: u64,
}

/// Everything a run measured.
#[derive(Debug, Clone, Serialize)]
pub struct PipelineReport {
    /// `true` in lockstep mode.
    pub lockstep: bool,
    /// Wall-clock seconds from start to the last frame drained.
    pub duration_s: f64,
    /// Frames that reached the end of the pipeline.
    pub completed: u64,
    /// Completed frames per second.
    pub fps: f64,
    /// Frames dropped anywhere (rings and pool), the sum of the counters below.
    pub dropped_total: u64,
    /// The source.
    pub source: SourceReport,
    /// Every stage, in order.
    pub stages: Vec<StageReport>,
    /// Every ring, in order.
    pub rings: Vec<RingReport>,
    /// Frame slots in the pool.
    pub pool_slots: usize,
    /// The error that stopped the source, if one did.
    pub source_error: Option<String>,
    /// Threads that panicked (`source`, `stage-<name>`), in the order they were joined; a run
    /// with any is a failed run.
    pub panicked: Vec<String>,
    /// Peak resident set size of the process in KiB (Linux `VmHWM`), when known.
    pub peak_rss_kib: Option<u64>,
}

/// Peak resident set size of this process in KiB, read from `/proc/self/status`.
pub fn peak_rss_kib() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// Elapsed time since `t`, saturating at zero.
pub fn since(t: Instant) -> Duration {
    Instant::now().saturating_duration_since(t)
}

/// The run summary as `endo-edge run` prints it at exit: a headline, one row per stage
/// (own latency and latency since capture), one per ring, and the peak memory.
impl std::fmt::Display for PipelineReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let ms = |us: u64| us as f64 / 1000.0;
        let mode = if self.lockstep { "lockstep" } else { "real-time" };
        writeln!(
            f,
            "{} frames in {:.1} s ({:.1} fps), {} dropped, {} source errors, {} late, mode {mode}",
            self.completed, self.duration_s, self.fps, self.dropped_total, self.source.errors, self.source.late
        )?;
        writeln!(
            f,
            "{:<18} {:>8} {:>9} {:>9} {:>9} {:>12} {:>12} {:>12}",
            "stage", "frames", "p50 ms", "p99 ms", "max ms", "cap p50 ms", "cap p99 ms", "cap max ms"
        )?;
        for s in &self.stages {
            let (l, c) = (&s.latency_us, &s.since_capture_us);
            writeln!(
                f,
                "{:<18} {:>8} {:>9.2} {:>9.2} {:>9.2} {:>12.2} {:>12.2} {:>12.2}",
                s.name,
                s.processed,
                ms(l.p50),
                ms(l.p99),
                ms(l.max),
                ms(c.p50),
                ms(c.p99),
                ms(c.max)
            )?;
        }
        for r in &self.rings {
            writeln!(
                f,
                "ring {:<10} capacity {:>2} {:<16} pushed {:>7} overwritten {:>5} dropped {:>5}",
                r.name, r.capacity, r.when_full, r.pushed, r.overwritten, r.dropped_newest
            )?;
        }
        if let Some(kib) = self.peak_rss_kib {
            writeln!(f, "peak RSS {:.1} MiB", kib as f64 / 1024.0)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_follow_the_samples() {
        let s = StageStats::new("x");
        for us in 1..=1000u64 {
            s.record(Duration::from_micros(us), Duration::from_micros(us * 2));
        }
        s.record(Duration::from_secs(3600), Duration::from_secs(3600));
        let r = s.report();
        assert_eq!(r.processed, 1001);
        assert!((495..=505).contains(&r.latency_us.p50), "{:?}", r.latency_us);
        assert!((985..=1000).contains(&r.latency_us.p99), "{:?}", r.latency_us);
        assert!(r.latency_us.max >= MAX_US - MAX_US / 1000, "saturated, not lost");
        assert!((990..=1010).contains(&r.since_capture_us.p50));
    }

    #[test]
    fn peak_rss_is_read_on_linux() {
        if cfg!(target_os = "linux") {
            assert!(peak_rss_kib().is_some_and(|k| k > 0));
        }
    }
}
