//! Frames, the ground truth a simulator attaches to them, and camera intrinsics.

use crate::image::{RgbImage, touched_empty};
use nalgebra::Isometry3;
use std::time::Instant;

/// Intrinsics in pixels (OpenCV convention: pixel centres at integer coordinates), with the
/// lens's distortion in OpenCV's radial-tangential model (see [`crate::camera::CameraModel`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    /// Focal length along x.
    pub fx: f64,
    /// Focal length along y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// `[k1, k2, p1, p2, k3]` on normalised image coordinates, OpenCV order; all zero for a
    /// pinhole. Unchanged by scaling and cropping (they do not change normalised coordinates).
    #[serde(default)]
    pub distortion: [f64; 5],
}

impl Intrinsics {
    /// The intrinsics of the same camera sampled `s` times more densely.
    pub fn scaled(&self, s: u32) -> Self {
        let k = f64::from(s);
        Self {
            fx: self.fx * k,
            fy: self.fy * k,
            cx: (self.cx + 0.5) * k - 0.5,
            cy: (self.cy + 0.5) * k - 0.5,
            width: self.width * s,
            height: self.height * s,
            distortion: self.distortion,
        }
    }
    /// The intrinsics of a crop whose top-left pixel is `(x0, y0)` of this image.
    pub fn cropped(&self, x0: u32, y0: u32, width: u32, height: u32) -> Self {
        Self { cx: self.cx - f64::from(x0), cy: self.cy - f64::from(y0), width, height, ..*self }
    }
}

/// What a simulator knows about a frame. Buffers are preallocated with the frame.
#[derive(Debug, Clone)]
pub struct GroundTruth {
    /// True when the fields below describe the frame they travel with.
    pub valid: bool,
    /// Camera pose, `world_from_camera`, millimetres.
    pub world_from_camera: Isometry3<f64>,
    /// Intrinsics of the raw frame.
    pub intrinsics: Intrinsics,
    /// Metric z-depth in millimetres per raw pixel, row-major; 0 = no surface.
    pub depth_mm: Vec<f32>,
    /// 255 where the surgical tool is seen, else 0.
    pub tool_mask: Vec<u8>,
}

impl GroundTruth {
    /// Buffers for frames of up to `max_pixels` pixels.
    pub fn with_capacity(max_pixels: usize) -> Self {
        Self {
            valid: false,
            world_from_camera: Isometry3::identity(),
            intrinsics: Intrinsics { fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0, width: 0, height: 0, distortion: [0.0; 5] },
            depth_mm: touched_empty(max_pixels, 0.0),
            tool_mask: touched_empty(max_pixels, 0),
        }
    }
}

/// Where the preprocessed image lies in the raw one, and the optics' circle inside it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CropInfo {
    /// Left column of the crop in the raw frame.
    pub x0: u32,
    /// Top row of the crop in the raw frame.
    pub y0: u32,
    /// Circle centre x in crop coordinates (0 when no circle is known).
    pub cx: f32,
    /// Circle centre y in crop coordinates.
    pub cy: f32,
    /// Circle radius in pixels; 0 when the whole crop is valid.
    pub radius: f32,
}

/// A depth map written by the depth stage, at the resolution of the network that made it.
#[derive(Debug, Clone, Default)]
pub struct DepthMap {
    /// True when `mm` describes the frame it travels with.
    pub valid: bool,
    /// Map width.
    pub width: u32,
    /// Map height.
    pub height: u32,
    /// Z-depth in millimetres, row-major; 0 = unknown. The map covers the whole raw frame.
    pub mm: Vec<f32>,
}

impl DepthMap {
    /// Buffers for maps of up to `max_pixels` values, touched now.
    pub fn with_capacity(max_pixels: usize) -> Self {
        Self { valid: false, width: 0, height: 0, mm: touched_empty(max_pixels, 0.0) }
    }
}

/// Where the tracker stands on a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrackState {
    /// The tracker has not looked at this frame (it is disabled, or the frame skipped it).
    #[default]
    NotRun,
    /// This frame starts a track segment: its pose is the segment's origin, by definition.
    Initialised,
    /// The pose was measured against the keyframe (or the previous frame).
    Tracking,
    /// No trustworthy pose: too few keypoints, matches or inliers, or an implausible motion.
    Lost,
}

impl TrackState {
    /// Its name in payloads and status lines: `not-run`, `initialised`, `tracking`, `lost`.
    pub fn name(self) -> &'static str {
        match self {
            TrackState::NotRun => "not-run",
            TrackState::Initialised => "initialised",
            TrackState::Tracking => "tracking",
            TrackState::Lost => "lost",
        }
    }

    /// A one-byte code, to keep the latest state in an atomic ([`TrackState::from_code`]).
    pub fn code(self) -> u8 {
        match self {
            TrackState::NotRun => 0,
            TrackState::Initialised => 1,
            TrackState::Tracking => 2,
            TrackState::Lost => 3,
        }
    }

    /// The state of a [`TrackState::code`]; `NotRun` for any other byte.
    pub fn from_code(code: u8) -> Self {
        match code {
            1 => TrackState::Initialised,
            2 => TrackState::Tracking,
            3 => TrackState::Lost,
            _ => TrackState::NotRun,
        }
    }
}

/// The tracker's result for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseEstimate {
    /// Tracking state; the pose below is meaningful for `Initialised` and `Tracking` only.
    pub state: TrackState,
    /// `T_world_camera` in millimetres; the world is the first frame's camera.
    pub world_from_camera: Isometry3<f64>,
    /// Keypoints detected in this frame.
    pub features: u32,
    /// Keypoints with a valid depth.
    pub features_3d: u32,
    /// Matches with the reference (keyframe or previous frame) that have 3D on both sides.
    pub matches: u32,
    /// RANSAC inliers of the final pose.
    pub inliers: u32,
    /// RMS 3D residual of the inliers in millimetres.
    pub residual_mm: f32,
    /// True when this frame became a keyframe.
    pub keyframe: bool,
    /// Id of the keyframe this pose was measured against (or this frame's, if it is one).
    pub keyframe_id: u32,
    /// Track segment: increments when tracking restarts after a loss it could not recover.
    pub segment: u32,
    /// Factor the tracker applied to this frame's estimated depth: to keep it at the scale of
    /// its keyframe (`odometry.depth_scale = "segment"`) times the metric factor measured on an
    /// instrument shaft (`odometry.anchor_diameter_mm`); 1 when neither applies. The depth map
    /// in the frame is as the estimator gave it: whoever fuses it with the pose multiplies by
    /// this.
    pub depth_scale: f32,
}

impl Default for PoseEstimate {
    fn default() -> Self {
        Self {
            state: TrackState::NotRun,
            world_from_camera: Isometry3::identity(),
            features: 0,
            features_3d: 0,
            matches: 0,
            inliers: 0,
            residual_mm: 0.0,
            keyframe: false,
            keyframe_id: 0,
            segment: 0,
            depth_scale: 1.0,
        }
    }
}

impl PoseEstimate {
    /// True when the pose can be used.
    pub fn has_pose(&self) -> bool {
        matches!(self.state, TrackState::Initialised | TrackState::Tracking)
    }
}

/// Which frame a result belongs to and when it was captured: carried from the source to every
/// output (keyframes, chunk updates, published samples).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamp {
    /// Sequence number from the source, from 0, without gaps except for frames the source lost.
    pub seq: u64,
    /// When the frame was captured (monotonic clock of this process).
    pub t_capture: Instant,
    /// Source clock in seconds since the first frame (the simulator's time, the recording's).
    pub t_source_s: f64,
}

impl Stamp {
    /// Frame 0, captured now, at source time 0.
    pub fn now() -> Self {
        Self { seq: 0, t_capture: Instant::now(), t_source_s: 0.0 }
    }
}

/// One frame and everything the stages write about it, in one pooled slot.
#[derive(Debug)]
pub struct Frame {
    /// Sequence number, capture time and source time.
    pub stamp: Stamp,
    /// The frame as captured.
    pub raw: RgbImage,
    /// After preprocessing: cropped to the field of view, brightness normalised.
    pub pre: RgbImage,
    /// Preprocessing details.
    pub crop: CropInfo,
    /// Brightness gain applied by preprocessing.
    pub gain: f32,
    /// Output of the enhancer; empty when this frame was not enhanced.
    pub enhanced: RgbImage,
    /// Ground truth when the source is a simulator, else `valid == false`.
    pub truth: GroundTruth,
    /// The tracker's pose and quality figures.
    pub pose: PoseEstimate,
    /// Depth from a depth network, when a depth stage runs; empty otherwise.
    pub depth: DepthMap,
    /// Which item of the source this frame is, when the source has named items: the index of
    /// the file in a replay's list ([`crate::source::FrameSource::item_names`]); `None` else.
    pub source_item: Option<u32>,
}

impl Frame {
    /// A frame with buffers for raw frames up to `max_w × max_h` and enhancement by `max_scale`.
    pub fn with_capacity(max_w: u32, max_h: u32, max_scale: u32, ground_truth: bool) -> Self {
        let px = max_w as usize * max_h as usize;
        let s = max_scale.max(1) as usize;
        Self {
            stamp: Stamp::now(),
            raw: RgbImage::with_capacity(px),
            pre: RgbImage::with_capacity(px),
            crop: CropInfo::default(),
            gain: 1.0,
            enhanced: RgbImage::with_capacity(px * s * s),
            truth: GroundTruth::with_capacity(if ground_truth { px } else { 0 }),
            pose: PoseEstimate::default(),
            depth: DepthMap::default(),
            source_item: None,
        }
    }

    /// Gives the frame a depth map buffer of up to `max_pixels` values.
    pub fn with_depth_capacity(mut self, max_pixels: usize) -> Self {
        self.depth = DepthMap::with_capacity(max_pixels);
        self
    }

    /// Clears the per-frame results before the slot is filled again.
    pub fn reset(&mut self) {
        self.crop = CropInfo::default();
        self.gain = 1.0;
        // Unwrap-free: a zero size always fits.
        let _ = self.enhanced.set_size(0, 0);
        let _ = self.pre.set_size(0, 0);
        self.truth.valid = false;
        self.pose = PoseEstimate::default();
        self.depth.valid = false;
        self.source_item = None;
    }
}

#[cfg(test)]
mod tests {
    use super::TrackState;

    #[test]
    fn track_state_codes_and_names_round_trip() {
        let all = [TrackState::NotRun, TrackState::Initialised, TrackState::Tracking, TrackState::Lost];
        for s in all {
            assert_eq!(TrackState::from_code(s.code()), s);
        }
        let names: Vec<&str> = all.iter().map(|s| s.name()).collect();
        assert_eq!(names, ["not-run", "initialised", "tracking", "lost"]);
        assert_eq!(TrackState::from_code(200), TrackState::NotRun);
    }
}
