//! The one interface every frame source implements: the simulator, replay, and V4L2 devices.

use crate::frame::Frame;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How often a waiting source looks at the stop flag.
pub const STOP_POLL: Duration = Duration::from_millis(50);

/// Sleeps until `until`, waking every [`STOP_POLL`] to look at `stop`; false when it was set.
pub fn sleep_unless_stopped(until: Instant, stop: Option<&AtomicBool>) -> bool {
    loop {
        if stop.is_some_and(|s| s.load(Ordering::Relaxed)) {
            return false;
        }
        let now = Instant::now();
        if now >= until {
            return true;
        }
        std::thread::sleep((until - now).min(STOP_POLL));
    }
}

/// How a source is timed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pacing {
    /// The pipeline paces the source at this rate in real-time mode (simulator, replay); in
    /// lockstep mode it runs as fast as the stages allow.
    Rate(f64),
    /// The source waits for its device and stamps frames itself (V4L2).
    Device,
}

/// What [`FrameSource::fill`] delivered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filled {
    /// The frame's `raw` image (and ground truth, if any) now holds a new frame.
    Frame,
    /// The source has no more frames.
    End,
}

/// Why a source could not deliver a frame.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// This frame is lost but the source goes on (a corrupt file, a bad JPEG from a device).
    #[error("{input}: {reason}")]
    Skipped {
        /// The file, device or frame that failed.
        input: String,
        /// What went wrong.
        reason: String,
    },
    /// The source cannot go on.
    #[error("{input}: {reason}")]
    Fatal {
        /// The file, device or directory that failed.
        input: String,
        /// What went wrong.
        reason: String,
    },
}

/// A producer of frames. Implementations write into the pooled frame they are given and must
/// not allocate per frame in steady state where they can avoid it.
pub trait FrameSource: Send {
    /// A short name for logs and reports.
    fn name(&self) -> &str;
    /// Largest frame this source delivers, `(width, height)`, to size the pool.
    fn max_frame_size(&self) -> (u32, u32);
    /// Whether frames carry ground truth (pool slots then hold depth and masks).
    fn provides_ground_truth(&self) -> bool {
        false
    }
    /// How this source is timed.
    fn pacing(&self) -> Pacing;
    /// Writes frame number `seq` into `frame.raw` (sized by the source) and sets
    /// `frame.t_source_s`. Sources timed by [`Pacing::Device`] also set `frame.t_capture`.
    fn fill(&mut self, seq: u64, frame: &mut Frame) -> Result<Filled, SourceError>;
    /// Told once before the first frame: in lockstep mode a self-timed source must not wait
    /// for its timing (a recording plays as fast as the stages allow).
    fn set_lockstep(&mut self, _on: bool) {}
    /// Told once before the first frame: the flag that stops the pipeline. A source that waits
    /// (for a device, or for a recorded time) must notice it within [`STOP_POLL`] and return.
    fn set_stop(&mut self, _stop: Arc<AtomicBool>) {}
    /// The frame last filled as the device compressed it (MJPEG), when there is one.
    fn encoded(&self) -> Option<&[u8]> {
        None
    }
    /// The frame rate this source should deliver, for spotting a slow device in the status.
    fn nominal_fps(&self) -> Option<f64> {
        match self.pacing() {
            Pacing::Rate(fps) => Some(fps),
            Pacing::Device => None,
        }
    }
    /// The names of the source's items (a replay's file names, in playing order), asked once
    /// before the first frame; frames then carry their item's index in
    /// [`crate::frame::Frame::source_item`]. `None` for sources without named items.
    fn item_names(&self) -> Option<Vec<String>> {
        None
    }
}

impl<S: FrameSource + ?Sized> FrameSource for Box<S> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn max_frame_size(&self) -> (u32, u32) {
        (**self).max_frame_size()
    }
    fn provides_ground_truth(&self) -> bool {
        (**self).provides_ground_truth()
    }
    fn pacing(&self) -> Pacing {
        (**self).pacing()
    }
    fn fill(&mut self, seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
        (**self).fill(seq, frame)
    }
    fn set_lockstep(&mut self, on: bool) {
        (**self).set_lockstep(on);
    }
    fn set_stop(&mut self, stop: Arc<AtomicBool>) {
        (**self).set_stop(stop);
    }
    fn encoded(&self) -> Option<&[u8]> {
        (**self).encoded()
    }
    fn nominal_fps(&self) -> Option<f64> {
        (**self).nominal_fps()
    }
    fn item_names(&self) -> Option<Vec<String>> {
        (**self).item_names()
    }
}
