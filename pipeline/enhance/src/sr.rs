//! The OmDF-SR enhancer stage: the preprocessed image of keyframes (or of every Nth frame)
//! super-resolved by the network (`models::SrFrames`: tract, tiled, seamless), the DAFM state
//! carried from one enhanced frame to the next.

use crate::Cadence;
use endo_core::frame::Frame;
use endo_core::stage::{Stage, StageError};

/// The network enhancer stage.
pub struct SrEnhancer {
    sr: models::SrFrames,
    cadence: Cadence,
}

impl SrEnhancer {
    /// A stage running `sr` every `every_nth` frame.
    pub fn new(sr: models::SrFrames, every_nth: u32) -> Self {
        Self { sr, cadence: Cadence::every_nth(every_nth) }
    }

    /// Enhances the frames the tracker marked as keyframes instead of every Nth frame.
    pub fn on_keyframes(mut self, on: bool) -> Self {
        self.cadence = self.cadence.on_keyframes(on);
        self
    }
}

impl Stage for SrEnhancer {
    fn name(&self) -> &'static str {
        "enhance-omdf-sr"
    }

    fn keyframe_path(&self) -> bool {
        true
    }

    fn process(&mut self, frame: &mut Frame) -> Result<(), StageError> {
        if !self.cadence.chooses(frame) {
            return Ok(());
        }
        let Frame { pre, enhanced, stamp, .. } = frame;
        let seq = &stamp.seq;
        let fail = |reason: String| StageError::Frame { stage: "enhance-omdf-sr", seq: *seq, reason };
        let s = self.sr.net().scale();
        let (w, h) = (pre.width(), pre.height());
        enhanced.set_size(w * s, h * s).map_err(|e| fail(e.to_string()))?;
        if w == 0 || h == 0 {
            return Ok(());
        }
        self.sr.run(pre.as_bytes(), w, h, enhanced.as_bytes_mut()).map_err(|e| fail(e.to_string()))
    }
}
