//! The runtime of the endo-edge pipeline: frames with their stamps, the frame pool, rings, the
//! stage and source traits, the runner and latency statistics.
//!
//! Frames live in a pool allocated at start ([`pool`]); stages run in their own threads and hand
//! frames on through fixed-capacity rings ([`ring`]) whose policy, when full, is to overwrite
//! the oldest or drop the newest frame, counting each drop. Every frame carries its sequence
//! number and capture time, and every stage records its own latency and the latency since capture
//! ([`stats`]). Lockstep mode processes every frame in order, for tests and evaluation.
//!
//! The stages themselves live in the crates that follow the data flow (`endo-capture`,
//! `endo-preprocess`, `endo-odometry`, `endo-enhance`, `endo-map`); `endo-graph` wires them.
//!
//! ```
//! use endo_core::prelude::*;
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! /// A source of eight grey frames.
//! struct Grey(u64);
//! impl FrameSource for Grey {
//!     fn name(&self) -> &str { "grey" }
//!     fn max_frame_size(&self) -> (u32, u32) { (4, 4) }
//!     fn pacing(&self) -> Pacing { Pacing::Rate(1000.0) }
//!     fn fill(&mut self, _seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
//!         if self.0 == 8 { return Ok(Filled::End); }
//!         self.0 += 1;
//!         frame.raw.set_size(4, 4).map_err(|e| SourceError::Fatal { input: "grey".into(), reason: e.to_string() })?;
//!         frame.raw.as_bytes_mut().fill(128);
//!         Ok(Filled::Frame)
//!     }
//! }
//! /// A stage that checks every frame.
//! struct Check;
//! impl Stage for Check {
//!     fn name(&self) -> &'static str { "check" }
//!     fn process(&mut self, frame: &mut Frame) -> Result<(), StageError> {
//!         assert_eq!(frame.raw.as_bytes()[0], 128);
//!         Ok(())
//!     }
//! }
//! let report = PipelineBuilder::new(Box::new(Grey(0)))
//!     .lockstep(true)
//!     .stage("capture", 4, WhenFull::OverwriteOldest, Box::new(Check))
//!     .start()?
//!     .join();
//! assert_eq!(report.completed, 8);
//! # Ok(()) }
//! ```
#![forbid(unsafe_code)]

pub mod camera;
pub mod frame;
pub mod frame_stream;
pub mod image;
pub mod pool;
pub mod priority;
pub mod ring;
pub mod runner;
pub mod source;
pub mod stage;
pub mod stats;

/// The types most users of the runtime need.
pub mod prelude {
    pub use crate::camera::CameraModel;
    pub use crate::frame::{CropInfo, Frame, GroundTruth, Intrinsics, PoseEstimate, TrackState};
    pub use crate::image::RgbImage;
    pub use crate::pool::{FrameHandle, FramePool};
    pub use crate::ring::WhenFull;
    pub use crate::runner::{Monitor, PipelineBuilder, PipelineError, RunningPipeline, Sink, StatusCursor};
    pub use crate::source::{Filled, FrameSource, Pacing, SourceError};
    pub use crate::stage::{Stage, StageError};
    pub use crate::stats::PipelineReport;
}
