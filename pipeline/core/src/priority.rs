//! Scheduling priority of the appliance's threads.
//!
//! Two classes: the **real-time path** (the source, preprocessing, depth, tracking and the
//! stage threads every frame passes through) keeps the priority the process started with; the
//! **background** work that only keyframes or subscribers cause (the mapper thread, the
//! publishers' and viewers' runtimes, the OpenIGTLink connections) lowers
//! its own thread's priority when it starts, so that on a saturated machine the scheduler takes
//! time from it first and a fusion or a slow network client cannot make frames late.
//!
//! On Linux a thread's priority is its nice value (`setpriority(2)` on the thread id; threads
//! have their own nice value there), raised by `pipeline.background_nice` (0 to 19; 0 = same
//! as the real-time path). Raising a nice value needs no privilege; lowering it again would,
//! which is why the real-time path is left alone rather than raised. Elsewhere nothing changes.
//!
//! The level is one setting for the process, set once by the binary before it starts threads
//! ([`set_background_nice`]); each background thread calls [`enter_background`] first thing.

use std::sync::atomic::{AtomicU8, AtomicU32, AtomicU64, Ordering};
use std::time::Duration;

/// Highest nice value the kernel accepts.
pub const MAX_NICE: u8 = 19;

static BACKGROUND_NICE: AtomicU8 = AtomicU8::new(0);
static LOWERED: AtomicU64 = AtomicU64::new(0);
static FAILED: AtomicU64 = AtomicU64::new(0);

/// Sets how much background threads lower their priority (clamped to [`MAX_NICE`]); applies to
/// threads that call [`enter_background`] from now on.
pub fn set_background_nice(nice: u8) {
    BACKGROUND_NICE.store(nice.min(MAX_NICE), Ordering::Relaxed);
}

/// The level set by [`set_background_nice`].
pub fn background_nice() -> u8 {
    BACKGROUND_NICE.load(Ordering::Relaxed)
}

/// Threads that lowered their priority, and threads that could not (their warning was logged).
pub fn background_threads() -> (u64, u64) {
    (LOWERED.load(Ordering::Relaxed), FAILED.load(Ordering::Relaxed))
}

/// Moves the calling thread to the background class (see the module documentation). Never
/// fails the caller: a system that refuses is logged once per thread and counted, and the
/// thread runs on at its old priority.
pub fn enter_background(what: &str) {
    let nice = background_nice();
    if nice > 0 {
        lower_counted(what, nice);
    }
}

/// Moves the calling thread below the background class, to the lowest priority there is
/// ([`MAX_NICE`]), for work that should only take what nothing else wants (the keyframe
/// texture refiner: a second of network per keyframe that must not slow the mapper or a
/// frame). With `pipeline.background_nice = 0` nothing changes, as for [`enter_background`].
pub fn enter_idle(what: &str) {
    if background_nice() > 0 {
        lower_counted(what, MAX_NICE);
    }
}

/// Lowers the calling thread's priority by `by`; counted, and logged when refused.
fn lower_counted(what: &str, by: u8) {
    match lower_this_thread(by) {
        Ok(()) => {
            LOWERED.fetch_add(1, Ordering::Relaxed);
        }
        Err(e) => {
            FAILED.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(thread = what, nice = by, "cannot lower the thread's priority: {e}");
        }
    }
}

/// How busy the real-time path is: a running mean of the tracker's time per frame, written by
/// the tracker after every frame and read by background work that yields to it (fusion waits
/// while it is above `map.yield_above_track_ms`).
#[derive(Debug, Default)]
pub struct TrackLoad {
    mean_us: AtomicU32,
}

impl TrackLoad {
    /// Adds one frame's time: the mean moves a quarter of the way to it.
    pub fn record(&self, d: Duration) {
        let us = u32::try_from(d.as_micros()).unwrap_or(u32::MAX).max(1);
        let old = self.mean_us.load(Ordering::Relaxed);
        let new = if old == 0 { us } else { ((u64::from(old) * 3 + u64::from(us)) / 4) as u32 };
        self.mean_us.store(new.max(1), Ordering::Relaxed);
    }

    /// The running mean (zero before the first frame).
    pub fn recent(&self) -> Duration {
        Duration::from_micros(u64::from(self.mean_us.load(Ordering::Relaxed)))
    }
}

/// Adds `by` to the calling thread's nice value (capped at [`MAX_NICE`]).
#[cfg(target_os = "linux")]
fn lower_this_thread(by: u8) -> std::io::Result<()> {
    let tid = rustix::thread::gettid();
    let now = rustix::process::getpriority_process(Some(tid))?;
    let target = (now + i32::from(by)).min(i32::from(MAX_NICE));
    rustix::process::setpriority_process(Some(tid), target)?;
    Ok(())
}

#[cfg(not(target_os = "linux"))]
fn lower_this_thread(_by: u8) -> std::io::Result<()> {
    Err(std::io::Error::new(std::io::ErrorKind::Unsupported, "per-thread priorities are implemented for Linux only"))
}

/// The calling thread's nice value (Linux).
#[cfg(target_os = "linux")]
pub fn this_thread_nice() -> std::io::Result<i32> {
    Ok(rustix::process::getpriority_process(Some(rustix::thread::gettid()))?)
}

#[cfg(test)]
mod load_tests {
    use super::*;

    #[test]
    fn the_load_is_a_running_mean_of_frame_times() {
        let l = TrackLoad::default();
        assert_eq!(l.recent(), Duration::ZERO);
        l.record(Duration::from_millis(8));
        assert_eq!(l.recent(), Duration::from_millis(8));
        for _ in 0..3 {
            l.record(Duration::from_millis(40));
        }
        // 8 → 16 → 22 → 26.5 ms: a spike shows within a few frames, one frame does not dominate.
        assert_eq!(l.recent(), Duration::from_micros(26_500));
        for _ in 0..20 {
            l.record(Duration::from_millis(8));
        }
        assert!(l.recent() < Duration::from_micros(8_100), "{:?}", l.recent());
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    #[test]
    fn a_background_thread_is_nicer_and_the_others_are_not() {
        set_background_nice(7);
        let main_before = this_thread_nice().expect("nice of this thread");
        let (bg, idle, other) = std::thread::scope(|s| {
            let bg = s.spawn(|| {
                let before = this_thread_nice().expect("nice");
                enter_background("test");
                (before, this_thread_nice().expect("nice"))
            });
            let idle = s.spawn(|| {
                enter_idle("test");
                this_thread_nice().expect("nice")
            });
            let other = s.spawn(|| this_thread_nice().expect("nice"));
            (bg.join().expect("thread"), idle.join().expect("thread"), other.join().expect("thread"))
        });
        assert_eq!(bg.1, (bg.0 + 7).min(19), "the background thread lowered its own priority");
        assert_eq!(idle, 19, "the idle thread went to the lowest priority");
        assert_eq!(other, main_before, "a thread that did not ask keeps the process's priority");
        assert_eq!(this_thread_nice().expect("nice"), main_before, "the calling thread is untouched");
        assert!(background_threads().0 >= 1);
        set_background_nice(0);
    }
}
