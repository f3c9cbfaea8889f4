//! Anchored Kabsch odometry: keypoints and descriptors ([`features`]), matching ([`matcher`]),
//! depth ([`depth`]), the camera model with undistortion ([`camera`]), Kabsch inside RANSAC
//! ([`kabsch`]), the tracker stage with keyframes and loss recovery ([`tracker`]), and trajectory
//! error metrics ([`metrics`]).
//!
//! The method follows "anchored" odometry for endoscopy: keypoints matched from frame to frame,
//! optionally only on a static anchor such as a held tool, lifted to 3D with depth and
//! intrinsics, relative pose by Kabsch, poses chained from the first frame.

pub mod camera;
pub mod depth;
pub mod features;
pub mod kabsch;
pub mod matcher;
pub mod metrics;
pub mod tracker;

pub use camera::CameraModel;
pub use depth::{DepthError, DepthProvider, DepthStage, FrameDepth, ModelDepth, TruthDepth};
pub use metrics::{PosePair, TrajectoryErrors, trajectory_errors};
pub use tracker::{Tracker, TrackerCounters};
