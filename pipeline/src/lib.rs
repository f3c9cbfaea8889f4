//! The fixed-latency frame pipeline of endo-edge: frame pool, rings, stages, sources and latency
//! statistics.
//!
//! Frames live in a pool allocated at start ([`pool`]); stages run in their own threads and hand
//! frames on through fixed-capacity rings ([`ring`]) whose policy, when full, is to overwrite
//! the oldest or drop the newest frame, counting each drop. Every frame carries its sequence
//! number and capture time, and every stage records its own latency and the latency since capture
//! ([`stats`]). Lockstep mode processes every frame in order, for tests and evaluation.
//!
//! ```
//! use pipeline::prelude::*;
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! // Replay the real phantom frames shipped beside the repository, if present.
//! let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/phantom-bowel-320x240");
//! if !dir.exists() { return Ok(()); }
//! let cfg = config::Config::default();
//! let source = ReplaySource::open(&dir, 30.0, false)?;
//! let (w, h) = source.max_frame_size();
//! let report = PipelineBuilder::new(Box::new(source))
//!     .lockstep(true)
//!     .stage("capture", 4, WhenFull::OverwriteOldest, Box::new(Preprocess::new(&cfg.preprocess, w, h)))
//!     .start()?
//!     .join();
//! assert_eq!(report.completed, 50);
//! # Ok(()) }
//! ```
#![forbid(unsafe_code)]

pub mod bicubic;
pub mod convert;
pub mod frame;
pub mod image;
pub mod pool;
pub mod preprocess;
pub mod record;
pub mod replay;
pub mod ring;
pub mod runner;
pub mod source;
pub mod stage;
pub mod stats;
#[cfg(feature = "v4l2")]
pub mod v4l2;

/// The types most users need.
pub mod prelude {
    pub use crate::bicubic::{Bicubic, BicubicEnhancer};
    pub use crate::frame::{CropInfo, Frame, GroundTruth, Intrinsics};
    pub use crate::image::RgbImage;
    pub use crate::pool::{FrameHandle, FramePool};
    pub use crate::preprocess::Preprocess;
    pub use crate::record::{RecordFormat, RecordingSource};
    pub use crate::replay::ReplaySource;
    pub use crate::ring::WhenFull;
    pub use crate::runner::{Monitor, PipelineBuilder, PipelineError, RunningPipeline, Sink, StatusCursor};
    pub use crate::source::{Filled, FrameSource, Pacing, SourceError};
    pub use crate::stage::{Stage, StageError};
    pub use crate::stats::PipelineReport;
}

/// Builds the standard chain of this release from the configuration: preprocessing, then the
/// configured enhancer, fed by `source`.
pub fn standard_pipeline(
    cfg: &config::Config,
    source: Box<dyn source::FrameSource>,
) -> runner::PipelineBuilder {
    use config::EnhancerKind;
    let (w, h) = source.max_frame_size();
    let px = w as usize * h as usize;
    let rings = &cfg.pipeline.rings;
    let mut b = runner::PipelineBuilder::new(source)
        .pool_frames(cfg.pipeline.pool_frames)
        .lockstep(cfg.pipeline.lockstep)
        .stage(
            "capture",
            rings.capture.capacity,
            rings.capture.when_full,
            Box::new(preprocess::Preprocess::new(&cfg.preprocess, w, h)),
        );
    match cfg.enhancer.kind {
        EnhancerKind::Bicubic => {
            b = b.max_scale(cfg.enhancer.scale).stage(
                "enhance",
                rings.enhance.capacity,
                rings.enhance.when_full,
                Box::new(bicubic::BicubicEnhancer::new(cfg.enhancer.scale, cfg.enhancer.every_nth, px)),
            );
        }
        EnhancerKind::None => {}
    }
    b
}
