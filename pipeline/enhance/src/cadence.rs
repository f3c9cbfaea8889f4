//! Which frames an enhancer works on: the tracker's keyframes, or every Nth frame.

use endo_core::frame::Frame;

/// The frames an enhancer is given: every `every_nth` frame by sequence number, or, once
/// [`Cadence::on_keyframes`] is set, the frames the tracker marked as keyframes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cadence {
    every_nth: u64,
    on_keyframes: bool,
}

impl Cadence {
    /// Every `every_nth` frame (0 counts as 1: every frame).
    pub fn every_nth(every_nth: u32) -> Self {
        Self { every_nth: u64::from(every_nth.max(1)), on_keyframes: false }
    }

    /// Keyframes instead of every Nth frame when `on`.
    pub fn on_keyframes(mut self, on: bool) -> Self {
        self.on_keyframes = on;
        self
    }

    /// True when `frame` is one of the chosen frames.
    pub fn chooses(&self, frame: &Frame) -> bool {
        if self.on_keyframes { frame.pose.keyframe } else { frame.stamp.seq.is_multiple_of(self.every_nth) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_nth_counts_from_frame_zero_and_keyframes_follow_the_tracker() {
        let mut f = Frame::with_capacity(2, 2, 1, false);
        let every3 = Cadence::every_nth(3);
        let chosen: Vec<u64> = (0..10)
            .filter(|&s| {
                f.stamp.seq = s;
                every3.chooses(&f)
            })
            .collect();
        assert_eq!(chosen, [0, 3, 6, 9]);
        assert!(Cadence::every_nth(0).chooses(&f), "0 means every frame");
        let kf = Cadence::every_nth(1).on_keyframes(true);
        f.pose.keyframe = false;
        assert!(!kf.chooses(&f));
        f.pose.keyframe = true;
        assert!(kf.chooses(&f));
    }
}
