//! Camera tracking for endo-edge: the depth stage, FAST + steered BRIEF features, matching,
//! Kabsch in RANSAC and the keyframe tracker.
//!
//! Keypoints and descriptors ([`features`]), matching ([`matcher`]), depth ([`depth`]: the
//! network's or the light's own stage and the providers the tracker reads; [`shading`]: depth
//! from the light's fall-off; [`anchor`]: its metric scale from an instrument shaft), Kabsch inside RANSAC ([`kabsch`]), direct image alignment
//! against the keyframe ([`direct`]),
//! and the tracker stage with keyframes and loss recovery ([`tracker`]). The camera model lives
//! in `endo_core::camera`, shared with the map; trajectory metrics in `endo-eval`.
//!
//! The method follows "anchored" odometry for endoscopy: keypoints matched from frame to frame,
//! optionally only on a static anchor such as a held tool, lifted to 3D with depth and
//! intrinsics, relative pose by Kabsch, poses chained from the first frame.
#![forbid(unsafe_code)]

pub mod anchor;
pub mod depth;
pub mod direct;
pub mod features;
pub mod kabsch;
pub mod matcher;
pub mod shading;
pub mod tracker;

pub use depth::{DepthError, DepthMapSource, DepthProvider, DepthStage, FrameDepth, ModelDepth, RayCosine, TruthDepth};
pub use shading::ShadingDepth;
pub use tracker::{Tracker, TrackerCounters};
