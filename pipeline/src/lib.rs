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
pub mod map;
pub mod odometry;
pub mod pool;
pub mod preprocess;
pub mod record;
pub mod replay;
pub mod ring;
pub mod runner;
pub mod source;
pub mod sr;
pub mod stage;
pub mod stats;
#[cfg(feature = "v4l2")]
pub mod v4l2;

/// The types most users need.
pub mod prelude {
    pub use crate::bicubic::{Bicubic, BicubicEnhancer};
    pub use crate::frame::{CropInfo, Frame, GroundTruth, Intrinsics, PoseEstimate, TrackState};
    pub use crate::image::RgbImage;
    pub use crate::odometry::{CameraModel, DepthProvider, Tracker, TrackerCounters};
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

/// The standard chain of this release, ready to start, with the tracker's counters.
pub struct StandardPipeline {
    /// The pipeline, with its stages added; add a sink, limits or a stop flag and start it.
    pub builder: runner::PipelineBuilder,
    /// The tracker's counters when odometry is enabled.
    pub tracking: Option<std::sync::Arc<odometry::TrackerCounters>>,
    /// The mapper when `map.enabled` (and odometry, which it needs): install a chunk sink on
    /// it before starting, and join it after the pipeline to get the map.
    pub mapping: Option<map::MapperHandle>,
}

/// Builds the standard chain from the configuration, fed by `source`: preprocessing, the depth
/// network (when `depth.kind = "model"`), the tracker (when `odometry.enabled`), then the
/// configured enhancer on the keyframe path, then the map stage (when `map.enabled`), which
/// hands keyframes to the mapper thread.
///
/// Fails when the configuration asks for what the source cannot give (ground-truth depth or
/// intrinsics from a camera) or when the depth network cannot be loaded; the error names the
/// key or the file.
pub fn standard_pipeline(
    cfg: &config::Config,
    source: Box<dyn source::FrameSource>,
) -> Result<StandardPipeline, runner::PipelineError> {
    use config::{EnhanceSelect, EnhancerKind, IntrinsicsSource};
    let (w, h) = source.max_frame_size();
    let truth = source.provides_ground_truth();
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
    let mut tracking = None;
    if cfg.odometry.enabled {
        if cfg.camera.intrinsics == IntrinsicsSource::Source && !truth {
            return Err(runner::PipelineError::Setup(
                "camera.intrinsics = \"source\" needs a source that knows its lens (the simulator); \
                 set camera.intrinsics = \"config\" with fx, fy, cx, cy (and distortion)"
                    .into(),
            ));
        }
        let depth: Box<dyn odometry::DepthProvider> = match cfg.depth.kind {
            // The network runs in its own stage, so inference and tracking overlap.
            config::DepthKind::Model => {
                let model =
                    odometry::ModelDepth::new(&cfg.depth).map_err(|e| runner::PipelineError::Setup(e.to_string()))?;
                let stage = odometry::DepthStage::new(model);
                b = b.depth_pixels(stage.map_pixels()).stage(
                    "depth",
                    rings.depth.capacity,
                    rings.depth.when_full,
                    Box::new(stage),
                );
                Box::new(odometry::FrameDepth::new(&cfg.depth))
            }
            config::DepthKind::Truth => {
                odometry::depth::provider(&cfg.depth, truth).map_err(|e| runner::PipelineError::Setup(e.to_string()))?
            }
        };
        let tracker = odometry::Tracker::new(
            &cfg.odometry,
            cfg.camera.intrinsics,
            odometry::CameraModel::from_config(&cfg.camera),
            depth,
            w,
            h,
        );
        tracking = Some(tracker.counters());
        b = b.stage("track", rings.track.capacity, rings.track.when_full, Box::new(tracker));
    }
    let on_keyframes = cfg.odometry.enabled && cfg.enhancer.select == EnhanceSelect::Keyframes;
    match cfg.enhancer.kind {
        EnhancerKind::Bicubic => {
            b = b.max_scale(cfg.enhancer.scale).stage(
                "enhance",
                rings.enhance.capacity,
                rings.enhance.when_full,
                Box::new(
                    bicubic::BicubicEnhancer::new(cfg.enhancer.scale, cfg.enhancer.every_nth, px)
                        .on_keyframes(on_keyframes),
                ),
            );
        }
        EnhancerKind::OmdfSr => {
            let e = &cfg.enhancer;
            let net = models::SrNet::load(&e.model)
                .map_err(|err| runner::PipelineError::Setup(format!("enhancer.model: {err}")))?;
            if net.scale() != e.scale {
                return Err(runner::PipelineError::Setup(format!(
                    "enhancer.model {} upscales x{}, but enhancer.scale = {}",
                    e.model.display(),
                    net.scale(),
                    e.scale
                )));
            }
            let frames = models::SrFrames::with_threads(net, e.overlap, e.threads as usize)
                .map_err(|err| runner::PipelineError::Setup(format!("enhancer.model: {err}")))?;
            b = b.max_scale(e.scale).stage(
                "enhance",
                rings.enhance.capacity,
                rings.enhance.when_full,
                Box::new(sr::SrEnhancer::new(frames, e.every_nth).on_keyframes(on_keyframes)),
            );
        }
        EnhancerKind::None => {}
    }
    let mut mapping = None;
    if cfg.map.enabled && cfg.odometry.enabled {
        let scale = if cfg.enhancer.kind == EnhancerKind::None { 1 } else { cfg.enhancer.scale };
        let (stage, handle) = map::mapper(cfg, w, h, scale, px)
            .map_err(|source| runner::PipelineError::Spawn { name: "mapper".into(), source })?;
        b = b.stage("map", rings.map.capacity, rings.map.when_full, Box::new(stage));
        mapping = Some(handle);
    }
    Ok(StandardPipeline { builder: b, tracking, mapping })
}
