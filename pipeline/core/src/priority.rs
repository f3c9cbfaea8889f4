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
//! Below the background class is the **keyframe work**: the mapper (fusion, meshing, texture
//! atlases: bursts of tens of milliseconds per keyframe) and the OmDF-SR texture refiner. By
//! default (`pipeline.keyframe_priority = "idle"`) they run under Linux's `SCHED_IDLE` policy
//! ([`enter_keyframe_work`]). A nice value only shrinks a thread's share: a nice-10 thread that
//! holds a core when a frame thread wakes may keep it for the rest of its slice, and the frames
//! saw that as tracking p99 well above the map-off run. A `SCHED_IDLE` thread is preempted by any
//! waking normal thread at once and runs only on a core nothing else wants. Entering it needs no
//! privilege. The cost: on a machine the real-time path keeps saturated, the keyframe work gets
//! almost nothing (keyframes wait in the mapper's inbox and, once it is full, are skipped and
//! counted), which is the order the appliance wants. With `keyframe_priority = "nice"` the
//! mapper takes the background class's nice value and the refiner nice 19, as before; where
//! `SCHED_IDLE` is refused (or off Linux), nice 19 is used and the refusal logged.
//!
//! Between the two are the **keyframe path's stages**: the enhancer and the map stage threads,
//! which every frame passes on its way to the pose publisher but which only the frames they
//! choose load (an upscaled texture, a copy into the mapper's inbox: milliseconds per
//! keyframe). A higher nice value would make every frame's pose wait behind the background, and
//! a ring in front of them that filled would drop frames. So they keep the real-time path's nice
//! value, and with it its share, but run under Linux's `SCHED_BATCH` policy
//! ([`enter_keyframe_path`]): a waking batch thread does not preempt a running thread of the
//! normal policy; it waits for that thread to sleep, or for the scheduler's tick. Under the
//! normal policy a keyframe's enhancement that woke on the tracker's core took it mid-frame
//! (a scheduler trace with a keyframe every other frame: the tracker spent 401 ms of 12 s
//! preempted, 68 ms with the stages under `SCHED_BATCH`, 34 ms with the map off; BENCHMARKS.md,
//! "The mapper at saturation"). Entering it needs no privilege.
//!
//! The levels are one setting for the process, set once by the binary before it starts threads
//! ([`set_background_nice`], [`set_keyframe_idle`]); each background thread calls
//! [`enter_background`] (or [`enter_keyframe_work`]) first thing.

use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU32, AtomicU64, Ordering};
use std::time::Duration;

/// Highest nice value the kernel accepts.
pub const MAX_NICE: u8 = 19;

static BACKGROUND_NICE: AtomicU8 = AtomicU8::new(0);
static KEYFRAME_IDLE: AtomicBool = AtomicBool::new(true);
static LOWERED: AtomicU64 = AtomicU64::new(0);
static IDLE: AtomicU64 = AtomicU64::new(0);
static BATCH: AtomicU64 = AtomicU64::new(0);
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

/// Whether keyframe work enters `SCHED_IDLE` (true, the default) or takes nice levels; applies
/// to threads that call [`enter_keyframe_work`] from now on.
pub fn set_keyframe_idle(idle: bool) {
    KEYFRAME_IDLE.store(idle, Ordering::Relaxed);
}

/// The choice set by [`set_keyframe_idle`].
pub fn keyframe_idle() -> bool {
    KEYFRAME_IDLE.load(Ordering::Relaxed)
}

/// Threads that lowered their priority, and threads that could not (their warning was logged).
pub fn background_threads() -> (u64, u64) {
    (LOWERED.load(Ordering::Relaxed), FAILED.load(Ordering::Relaxed))
}

/// Of [`background_threads`]' lowered threads, those that run under `SCHED_IDLE`.
pub fn idle_threads() -> u64 {
    IDLE.load(Ordering::Relaxed)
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

/// Moves the calling thread to the keyframe work's class (see the module documentation):
/// `SCHED_IDLE`, or with [`set_keyframe_idle`]`(false)` the background class's nice value
/// (`lowest = false`, the mapper) or the lowest there is, [`MAX_NICE`] (`lowest = true`, the
/// texture refiner: a second of network per keyframe that must not slow the mapper). With
/// `pipeline.background_nice = 0` nothing changes, as for [`enter_background`].
pub fn enter_keyframe_work(what: &str, lowest: bool) {
    let nice = background_nice();
    if nice == 0 {
        return;
    }
    if keyframe_idle() {
        match enter_sched_idle() {
            Ok(()) => {
                LOWERED.fetch_add(1, Ordering::Relaxed);
                IDLE.fetch_add(1, Ordering::Relaxed);
                return;
            }
            Err(e) => tracing::warn!(thread = what, "cannot enter SCHED_IDLE, using nice {MAX_NICE}: {e}"),
        }
        lower_counted(what, MAX_NICE);
    } else {
        lower_counted(what, if lowest { MAX_NICE } else { nice });
    }
}

/// Moves the calling thread, a stage on the keyframe path, to `SCHED_BATCH` at the nice value
/// it has (see the module documentation). With `pipeline.background_nice = 0` nothing changes,
/// as for [`enter_background`]. Never fails the caller: a refusal is logged and counted, and the
/// thread runs on under the normal policy.
pub fn enter_keyframe_path(what: &str) {
    if background_nice() == 0 {
        return;
    }
    match enter_sched_batch() {
        Ok(()) => {
            BATCH.fetch_add(1, Ordering::Relaxed);
        }
        Err(e) => {
            FAILED.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(thread = what, "cannot enter SCHED_BATCH: {e}");
        }
    }
}

/// Threads that run under `SCHED_BATCH` ([`enter_keyframe_path`]); they are not among
/// [`background_threads`]' lowered ones, since their nice value is the real-time path's.
pub fn batch_threads() -> u64 {
    BATCH.load(Ordering::Relaxed)
}

/// Puts the calling thread under `SCHED_BATCH`, keeping its nice value.
#[cfg(target_os = "linux")]
fn enter_sched_batch() -> Result<(), String> {
    use thread_priority::unix::{NormalThreadSchedulePolicy, ThreadSchedulePolicy, thread_native_id};
    use thread_priority::{ThreadPriority, ThreadPriorityValue};
    let nice = this_thread_nice().map_err(|e| format!("cannot read the nice value: {e}"))?;
    let policy = ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Batch);
    // The crate sets a normal policy's priority as a nice value mapped from 0–99; take the value
    // that maps to the thread's own, so that the call changes the policy and nothing else.
    let same = (0..=99u8)
        .filter_map(|p| ThreadPriorityValue::try_from(p).ok())
        .map(ThreadPriority::Crossplatform)
        .find(|p| p.to_posix(policy).ok() == Some(nice))
        .ok_or_else(|| format!("no priority of the crate maps to nice {nice}"))?;
    thread_priority::unix::set_thread_priority_and_policy(thread_native_id(), same, policy)
        .map_err(|e| e.to_string())?;
    match (this_thread_is_batch(), this_thread_nice()) {
        (true, Ok(n)) if n == nice => Ok(()),
        (batch, n) => Err(format!(
            "after the call the policy is {} and the nice value {n:?}, was {nice}",
            if batch { "SCHED_BATCH" } else { "not SCHED_BATCH" }
        )),
    }
}

#[cfg(not(target_os = "linux"))]
fn enter_sched_batch() -> Result<(), String> {
    Err("SCHED_BATCH is a Linux policy".to_owned())
}

/// Whether the calling thread runs under `SCHED_BATCH` (Linux).
#[cfg(target_os = "linux")]
pub fn this_thread_is_batch() -> bool {
    this_thread_has(thread_priority::unix::NormalThreadSchedulePolicy::Batch)
}

/// Whether the calling thread runs under the normal-class policy `policy` (Linux).
#[cfg(target_os = "linux")]
fn this_thread_has(policy: thread_priority::unix::NormalThreadSchedulePolicy) -> bool {
    use thread_priority::unix::ThreadSchedulePolicy;
    thread_priority::unix::thread_schedule_policy().is_ok_and(|p| p == ThreadSchedulePolicy::Normal(policy))
}

/// Puts the calling thread under `SCHED_IDLE`.
#[cfg(target_os = "linux")]
fn enter_sched_idle() -> Result<(), String> {
    use thread_priority::unix::{NormalThreadSchedulePolicy, ThreadSchedulePolicy, thread_native_id};
    let set = thread_priority::unix::set_thread_priority_and_policy(
        thread_native_id(),
        thread_priority::ThreadPriority::Min,
        ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Idle),
    );
    // After the policy the crate also sets the nice value to 0, which a process already started
    // at a higher one may not do; `SCHED_IDLE` ignores nice, so the policy is what counts.
    if this_thread_is_idle() {
        Ok(())
    } else {
        Err(set.err().map_or_else(|| "the policy did not change".to_owned(), |e| e.to_string()))
    }
}

#[cfg(not(target_os = "linux"))]
fn enter_sched_idle() -> Result<(), String> {
    Err("SCHED_IDLE is a Linux policy".to_owned())
}

/// Whether the calling thread runs under `SCHED_IDLE` (Linux).
#[cfg(target_os = "linux")]
pub fn this_thread_is_idle() -> bool {
    this_thread_has(thread_priority::unix::NormalThreadSchedulePolicy::Idle)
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

    // One test, because the settings are the process's.
    #[test]
    fn background_and_keyframe_threads_lower_themselves_and_the_others_do_not() {
        set_background_nice(7);
        set_keyframe_idle(false);
        let main_before = this_thread_nice().expect("nice of this thread");
        let (bg, mapper, refiner, other) = std::thread::scope(|s| {
            let bg = s.spawn(|| {
                let before = this_thread_nice().expect("nice");
                enter_background("test");
                (before, this_thread_nice().expect("nice"), this_thread_is_idle())
            });
            let mapper = s.spawn(|| {
                let before = this_thread_nice().expect("nice");
                enter_keyframe_work("test", false);
                (before, this_thread_nice().expect("nice"), this_thread_is_idle())
            });
            let refiner = s.spawn(|| {
                enter_keyframe_work("test", true);
                (this_thread_nice().expect("nice"), this_thread_is_idle())
            });
            let other = s.spawn(|| this_thread_nice().expect("nice"));
            (
                bg.join().expect("thread"),
                mapper.join().expect("thread"),
                refiner.join().expect("thread"),
                other.join().expect("thread"),
            )
        });
        assert_eq!(bg.1, (bg.0 + 7).min(19), "the background thread lowered its own priority");
        assert!(!bg.2, "a background thread stays under the normal policy");
        assert_eq!(mapper.1, (mapper.0 + 7).min(19), "with nice levels the mapper takes the background level");
        assert!(!mapper.2);
        assert_eq!(refiner, (19, false), "with nice levels the refiner goes to the lowest priority");
        assert_eq!(other, main_before, "a thread that did not ask keeps the process's priority");

        let batch_before = batch_threads();
        let (stage, other) = std::thread::scope(|s| {
            let stage = s.spawn(|| {
                let before = this_thread_nice().expect("nice");
                enter_keyframe_path("test");
                (before, this_thread_nice().expect("nice"), this_thread_is_batch(), this_thread_is_idle())
            });
            let other = s.spawn(this_thread_is_batch);
            (stage.join().expect("thread"), other.join().expect("thread"))
        });
        assert_eq!(stage.1, stage.0, "a keyframe path stage keeps the real-time path's nice value");
        assert!(stage.2 && !stage.3, "a keyframe path stage runs under SCHED_BATCH");
        assert!(!other, "a thread that did not ask keeps the normal policy");
        assert_eq!(batch_threads() - batch_before, 1);

        set_keyframe_idle(true);
        let idle_before = idle_threads();
        let (mapper, refiner, other) = std::thread::scope(|s| {
            let mapper = s.spawn(|| {
                enter_keyframe_work("test", false);
                this_thread_is_idle()
            });
            let refiner = s.spawn(|| {
                enter_keyframe_work("test", true);
                this_thread_is_idle()
            });
            let other = s.spawn(this_thread_is_idle);
            (mapper.join().expect("thread"), refiner.join().expect("thread"), other.join().expect("thread"))
        });
        assert!(mapper && refiner, "keyframe work runs under SCHED_IDLE by default");
        assert!(!other, "a thread that did not ask keeps the normal policy");
        assert_eq!(idle_threads() - idle_before, 2);

        set_background_nice(0);
        let untouched = std::thread::scope(|s| {
            s.spawn(|| {
                let before = this_thread_nice().expect("nice");
                enter_keyframe_work("test", true);
                (this_thread_nice().expect("nice") == before, this_thread_is_idle())
            })
            .join()
            .expect("thread")
        });
        assert_eq!(untouched, (true, false), "background_nice = 0 leaves keyframe work alone too");
        let untouched = std::thread::scope(|s| {
            s.spawn(|| {
                enter_keyframe_path("test");
                this_thread_is_batch()
            })
            .join()
            .expect("thread")
        });
        assert!(!untouched, "background_nice = 0 leaves the keyframe path's stages alone too");
        assert!(!this_thread_is_idle());
        assert_eq!(this_thread_nice().expect("nice"), main_before, "the calling thread is untouched");
        assert!(background_threads().0 >= 4);
    }
}
