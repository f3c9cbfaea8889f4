//! What the odometry tests share: simulator frames as the tracker sees them, and a depth
//! estimator whose unit is wrong by a known factor.

use endo_core::frame::{CropInfo, Frame};
use endo_odometry::{DepthError, DepthProvider, TruthDepth};
use hil_sim::SimFrame;

/// The simulator's depth times a factor: an estimator whose unit is wrong.
pub struct Scaled(pub TruthDepth, pub f32);

impl DepthProvider for Scaled {
    fn name(&self) -> &'static str {
        "scaled truth"
    }
    fn prepare(&mut self, frame: &Frame) -> Result<(), DepthError> {
        self.0.prepare(frame)
    }
    fn depth_at(&self, frame: &Frame, u: f32, v: f32) -> Option<f32> {
        self.0.depth_at(frame, u, v).map(|z| z * self.1)
    }
}

/// Simulator frame `s` as the tracker sees it: raw and preprocessed image (the same, no crop),
/// the optics' circle of `fov_radius_px`, the truth (the tool mask only when `mask`).
pub fn to_frame(s: &SimFrame, fov_radius_px: f32, seq: u64, mask: bool) -> Frame {
    let (w, h) = (s.intrinsics.width, s.intrinsics.height);
    let mut f = Frame::with_capacity(w, h, 1, true);
    f.stamp.seq = seq;
    f.stamp.t_source_s = s.time_s;
    f.raw.set_size(w, h).expect("fits");
    f.raw.as_bytes_mut().copy_from_slice(&s.rgb);
    f.pre.set_size(w, h).expect("fits");
    f.pre.as_bytes_mut().copy_from_slice(&s.rgb);
    f.crop = CropInfo { x0: 0, y0: 0, cx: w as f32 / 2.0, cy: h as f32 / 2.0, radius: fov_radius_px };
    f.truth.valid = true;
    f.truth.intrinsics = s.intrinsics;
    f.truth.world_from_camera = s.world_from_camera;
    f.truth.depth_mm.clear();
    f.truth.depth_mm.extend_from_slice(&s.depth_mm);
    f.truth.tool_mask.clear();
    if mask {
        f.truth.tool_mask.extend_from_slice(&s.tool_mask);
    }
    f
}
