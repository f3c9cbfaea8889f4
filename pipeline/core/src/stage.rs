//! Stages: transforms that run on every frame (or every Nth) in their own thread.

use crate::frame::Frame;

/// Why a stage failed on a frame.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// This frame could not be processed; the stage goes on with the next one.
    #[error("stage {stage}: frame {seq}: {reason}")]
    Frame {
        /// Stage name.
        stage: &'static str,
        /// Frame sequence number.
        seq: u64,
        /// What went wrong.
        reason: String,
    },
}

/// A transform on frames. It writes its results into the frame's preallocated buffers.
pub trait Stage: Send {
    /// A short, stable name for logs, reports and JSON keys.
    fn name(&self) -> &'static str;
    /// Called once in the stage's thread before the first frame.
    fn start(&mut self) -> Result<(), StageError> {
        Ok(())
    }
    /// Processes one frame in place.
    fn process(&mut self, frame: &mut Frame) -> Result<(), StageError>;
    /// Whether this stage is on the keyframe path (enhancement, the hand-over to the mapper:
    /// every frame passes it, the frames it works on are chosen ones): its thread then runs in
    /// the keyframe path's class, with the real-time path's share but without preempting it
    /// ([`crate::priority::enter_keyframe_path`]). Default `false`.
    fn keyframe_path(&self) -> bool {
        false
    }
}

impl<S: Stage + ?Sized> Stage for Box<S> {
    fn name(&self) -> &'static str {
        (**self).name()
    }
    fn start(&mut self) -> Result<(), StageError> {
        (**self).start()
    }
    fn process(&mut self, frame: &mut Frame) -> Result<(), StageError> {
        (**self).process(frame)
    }
    fn keyframe_path(&self) -> bool {
        (**self).keyframe_path()
    }
}
