//! The standard endo-edge pipeline wired from the configuration: capture, preprocess, depth,
//! track, enhance and map.
//!
//! ```text
//! source ─▶ preprocess ─▶ [depth] ─▶ track ─▶ enhance ─▶ map ─▶ sink
//! endo-capture | hil-sim   endo-preprocess   endo-odometry   endo-enhance   endo-map
//! ```
//!
//! [`standard_pipeline`] adds the stages the configuration asks for to a
//! [`PipelineBuilder`](endo_core::runner::PipelineBuilder); every way it can refuse is a
//! [`GraphError`] that names the key or the file and keeps its source error.
//!
//! ```
//! use endo_graph::prelude::*;
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! // Replay the real phantom frames shipped beside the repository, if present.
//! let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/phantom-bowel-320x240");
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

use config::{DepthKind, EnhanceSelect, EnhancerKind, IntrinsicsSource, SrPrecision};
use endo_core::runner::{PipelineBuilder, PipelineError};
use endo_core::source::FrameSource;
use endo_odometry::{DepthError, DepthProvider};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The types most users of the assembled pipeline need, from every crate of the data flow.
pub mod prelude {
    pub use crate::{GraphError, StandardPipeline, standard_pipeline};
    pub use endo_capture::{RecordCounters, RecordFormat, RecordOptions, RecordingSource, ReplaySource};
    pub use endo_core::prelude::*;
    pub use endo_enhance::{Bicubic, BicubicEnhancer};
    pub use endo_odometry::{DepthProvider, Tracker, TrackerCounters};
    pub use endo_preprocess::Preprocess;
}

/// Why the standard pipeline could not be built from a configuration.
#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    /// `camera.intrinsics = "source"` with a source that does not know its lens.
    #[error(
        "camera.intrinsics = \"source\" needs a source that knows its lens (the simulator); \
         set camera.intrinsics = \"config\" with fx, fy, cx, cy (and distortion)"
    )]
    IntrinsicsUnknown,
    /// The depth of `[depth]` cannot be had: the network did not load, or the source has no
    /// ground truth.
    #[error(transparent)]
    Depth(#[from] DepthError),
    /// The super-resolution network of `enhancer.model` did not load.
    #[error("enhancer.model: {0}")]
    SrModel(#[source] models::ModelError),
    /// The super-resolution network upscales by another factor than `enhancer.scale`.
    #[error("enhancer.model {} upscales x{model_scale}, but enhancer.scale = {configured}", file.display())]
    SrScale {
        /// The network file.
        file: PathBuf,
        /// The factor it was exported for.
        model_scale: u32,
        /// `enhancer.scale`.
        configured: u32,
    },
    /// A stage's thread or the pipeline could not be set up.
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    /// A model file that no `MANIFEST.toml` lists, with `models.allow_unlisted = false`.
    #[error(
        "{key} = {}: not listed with its checksum in any MANIFEST.toml beside it; the appliance loads \
         only listed models (set models.allow_unlisted = true to load your own export)",
        file.display()
    )]
    UnlistedModel {
        /// The configuration key that names it.
        key: &'static str,
        /// The file.
        file: PathBuf,
    },
}

/// Refuses a model that no manifest lists, unless `models.allow_unlisted` (the loader has
/// already warned). A listed file whose checksum differs never loads at all. The check uses the
/// loader's own verification, so each file is read and hashed once at start.
fn check_listed(
    cfg: &config::Config,
    key: &'static str,
    file: &Path,
    v: &models::manifest::Verified,
) -> Result<(), GraphError> {
    if *v == models::manifest::Verified::Unlisted && !cfg.models.allow_unlisted {
        return Err(GraphError::UnlistedModel { key, file: file.to_path_buf() });
    }
    Ok(())
}

/// The standard chain of this release, ready to start, with the tracker's counters.
pub struct StandardPipeline {
    /// The pipeline, with its stages added; add a sink, limits or a stop flag and start it.
    pub builder: PipelineBuilder,
    /// The tracker's counters when odometry is enabled.
    pub tracking: Option<Arc<endo_odometry::TrackerCounters>>,
    /// The mapper when `map.enabled` (and odometry, which it needs): install a chunk sink on
    /// it before starting, and join it after the pipeline to get the map.
    pub mapping: Option<endo_map::MapperHandle>,
}

/// Builds the standard chain from the configuration, fed by `source`: preprocessing, the depth
/// network (when `depth.kind = "model"`), the tracker (when `odometry.enabled`), then the
/// configured enhancer on the keyframe path, then the map stage (when `map.enabled`), which
/// hands keyframes to the mapper thread.
///
/// Fails when the configuration asks for what the source cannot give (ground-truth depth or
/// intrinsics from a camera) or when a network cannot be loaded; the error names the key or the
/// file.
pub fn standard_pipeline(cfg: &config::Config, source: Box<dyn FrameSource>) -> Result<StandardPipeline, GraphError> {
    let (w, h) = source.max_frame_size();
    let truth = source.provides_ground_truth();
    // `camera.intrinsics = "fov"` becomes the pinhole of that field of view at the source's size.
    let resolved;
    let cfg = if cfg.camera.intrinsics == IntrinsicsSource::Fov {
        resolved = config::Config { camera: cfg.camera.resolve(w, h), ..cfg.clone() };
        &resolved
    } else {
        cfg
    };
    let rings = &cfg.pipeline.rings;
    let mut b =
        PipelineBuilder::new(source).pool_frames(cfg.pipeline.pool_frames).lockstep(cfg.pipeline.lockstep).stage(
            "capture",
            rings.capture.capacity,
            rings.capture.when_full,
            Box::new(endo_preprocess::Preprocess::new(&cfg.preprocess, w, h)),
        );
    let mut tracking = None;
    let load = Arc::new(endo_core::priority::TrackLoad::default());
    if cfg.odometry.enabled {
        let (with_depth, depth) = depth_stage(cfg, b, truth)?;
        b = with_depth;
        let tracker = endo_odometry::Tracker::new(
            &cfg.odometry,
            cfg.camera.intrinsics,
            endo_core::camera::CameraModel::from_config(&cfg.camera),
            depth,
            w,
            h,
        )
        .with_load(Arc::clone(&load));
        tracking = Some(tracker.counters());
        b = b.stage("track", rings.track.capacity, rings.track.when_full, Box::new(tracker));
    }
    b = enhance_stage(cfg, b, w as usize * h as usize)?;
    let mut mapping = None;
    if cfg.map.enabled && cfg.odometry.enabled {
        let scale = if cfg.enhancer.kind == EnhancerKind::None { 1 } else { cfg.enhancer.scale };
        let refiner: Option<Box<dyn endo_map::TextureRefiner>> =
            if cfg.sr_in_background() { Some(Box::new(SrTextures(load_sr(cfg)?))) } else { None };
        let (stage, handle) = endo_map::mapper(cfg, w, h, scale, w as usize * h as usize, Some(load), refiner)
            .map_err(|source| PipelineError::Spawn { name: "mapper".into(), source })?;
        b = b.stage("map", rings.map.capacity, rings.map.when_full, Box::new(stage));
        mapping = Some(handle);
    }
    Ok(StandardPipeline { builder: b, tracking, mapping })
}

/// The tracker's depth: with `depth.kind = "model"` (the network) or `"shading"` (the light's
/// fall-off) a `depth` stage of its own (so it and tracking overlap) and the tracker reading the
/// map it leaves in the frame; with `"truth"` the simulator's depth.
fn depth_stage(
    cfg: &config::Config,
    mut b: PipelineBuilder,
    truth: bool,
) -> Result<(PipelineBuilder, Box<dyn DepthProvider>), GraphError> {
    if cfg.camera.intrinsics == IntrinsicsSource::Source && !truth {
        return Err(GraphError::IntrinsicsUnknown);
    }
    let rings = &cfg.pipeline.rings;
    let source: Box<dyn endo_odometry::DepthMapSource> = match cfg.depth.kind {
        DepthKind::Truth => return Ok((b, endo_odometry::depth::provider(&cfg.depth, &cfg.camera, truth)?)),
        DepthKind::Model => {
            let model = endo_odometry::ModelDepth::new(&cfg.depth)?.with_camera(&cfg.camera);
            check_listed(cfg, "depth.model", &cfg.depth.model, model.verified())?;
            Box::new(model)
        }
        DepthKind::Shading => Box::new(endo_odometry::ShadingDepth::new(&cfg.depth).with_camera(&cfg.camera)),
    };
    let stage = endo_odometry::DepthStage::new(source);
    b = b.depth_pixels(stage.map_pixels()).stage("depth", rings.depth.capacity, rings.depth.when_full, Box::new(stage));
    let depth: Box<dyn DepthProvider> = Box::new(endo_odometry::FrameDepth::new(&cfg.depth));
    Ok((b, depth))
}

/// The configured enhancer on keyframes (or every Nth frame), for frames of up to `px` pixels.
fn enhance_stage(cfg: &config::Config, b: PipelineBuilder, px: usize) -> Result<PipelineBuilder, GraphError> {
    let e = &cfg.enhancer;
    let ring = &cfg.pipeline.rings.enhance;
    let on_keyframes = cfg.odometry.enabled && e.select == EnhanceSelect::Keyframes;
    let stage: Box<dyn endo_core::stage::Stage> = match e.kind {
        EnhancerKind::None => return Ok(b),
        EnhancerKind::Bicubic => {
            Box::new(endo_enhance::BicubicEnhancer::new(e.scale, e.every_nth, px).on_keyframes(on_keyframes))
        }
        // Off the real-time path: the mapper's refiner (see `standard_pipeline`).
        EnhancerKind::OmdfSr if cfg.sr_in_background() => return Ok(b),
        EnhancerKind::OmdfSr => {
            Box::new(endo_enhance::SrEnhancer::new(load_sr(cfg)?, e.every_nth).on_keyframes(on_keyframes))
        }
    };
    Ok(b.max_scale(e.scale).stage("enhance", ring.capacity, ring.when_full, stage))
}

/// The configured OmDF-SR network in the file `enhancer.precision` picks, checked against the
/// manifest and `enhancer.scale`.
fn load_sr(cfg: &config::Config) -> Result<models::SrFrames, GraphError> {
    let e = &cfg.enhancer;
    let load = |file: &Path| -> Result<models::SrNet, GraphError> {
        let net = models::SrNet::load(file).map_err(GraphError::SrModel)?;
        check_listed(cfg, "enhancer.model", file, net.verified())?;
        if net.scale() != e.scale {
            return Err(GraphError::SrScale {
                file: file.to_path_buf(),
                model_scale: net.scale(),
                configured: e.scale,
            });
        }
        Ok(net)
    };
    let (fp32, int8) = models::precision_files(&e.model);
    let net = match e.precision {
        SrPrecision::Fp32 => load(&fp32)?,
        SrPrecision::Int8 => load(&int8)?,
        SrPrecision::Auto => {
            // The named file must load; its sibling is a candidate only when it does too.
            let mut named = load(&e.model)?;
            let other_file = if e.model == fp32 { &int8 } else { &fp32 };
            let other = if other_file == &e.model || !other_file.is_file() {
                None
            } else {
                match load(other_file) {
                    Ok(n) => Some(n),
                    Err(err) => {
                        tracing::warn!("enhancer.precision = auto: {err}; keeping {}", e.model.display());
                        None
                    }
                }
            };
            match other {
                None => named,
                Some(mut other) => {
                    // The faster of two tiles each, taken in turn so that a change in the
                    // machine's load falls on both.
                    let (mut a, mut b) = (std::time::Duration::MAX, std::time::Duration::MAX);
                    for _ in 0..2 {
                        a = a.min(named.time_tile().map_err(GraphError::SrModel)?);
                        b = b.min(other.time_tile().map_err(GraphError::SrModel)?);
                    }
                    let keep = if b < a { other } else { named };
                    tracing::info!(
                        vnni = cpu_has_vnni(),
                        "enhancer.precision = auto: {:.0} ms per tile for {}, {:.0} ms for {}; running {}",
                        a.as_secs_f64() * 1e3,
                        e.model.display(),
                        b.as_secs_f64() * 1e3,
                        other_file.display(),
                        keep.file().display(),
                    );
                    keep
                }
            }
        }
    };
    models::SrFrames::with_threads(net, e.overlap, e.threads as usize).map_err(GraphError::SrModel)
}

/// True when the CPU has 8-bit integer dot products (AVX-512 VNNI or AVX-VNNI), which int8
/// networks need to beat fp32; logged beside the measured choice.
fn cpu_has_vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512vnni") || std::arch::is_x86_feature_detected!("avxvnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// OmDF-SR as the mapper's texture refiner: keyframe textures super-resolved in a thread of
/// their own, the DAFM state carried from keyframe to keyframe within a tracking segment.
struct SrTextures(models::SrFrames);

impl endo_map::TextureRefiner for SrTextures {
    fn describe(&self) -> String {
        format!("omdf-sr x{} ({})", self.0.net().scale(), self.0.net().file().display())
    }
    fn scale(&self) -> u32 {
        self.0.net().scale()
    }
    fn refine(&mut self, rgb: &[u8], w: u32, h: u32, out: &mut [u8]) -> Result<(), String> {
        self.0.run(rgb, w, h, out).map_err(|e| e.to_string())
    }
    fn reset(&mut self) {
        self.0.reset();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use endo_core::frame::Frame;
    use endo_core::source::{Filled, Pacing, SourceError};
    use std::error::Error;

    /// A camera-like source: no ground truth, never asked for a frame here.
    struct Camera;
    impl FrameSource for Camera {
        fn name(&self) -> &str {
            "camera"
        }
        fn max_frame_size(&self) -> (u32, u32) {
            (64, 48)
        }
        fn pacing(&self) -> Pacing {
            Pacing::Device
        }
        fn fill(&mut self, _seq: u64, _frame: &mut Frame) -> Result<Filled, SourceError> {
            Ok(Filled::End)
        }
    }

    fn refused(cfg: &config::Config) -> GraphError {
        match standard_pipeline(cfg, Box::new(Camera)) {
            Ok(_) => panic!("the configuration was accepted"),
            Err(e) => e,
        }
    }

    #[test]
    fn a_missing_depth_network_keeps_the_io_error_as_its_source() {
        let mut cfg = config::Config::default();
        cfg.camera.intrinsics = IntrinsicsSource::Config;
        cfg.depth.kind = DepthKind::Model;
        cfg.depth.model = PathBuf::from("/nonexistent/depth.onnx");
        let e = refused(&cfg);
        assert!(matches!(e, GraphError::Depth(_)), "{e:?}");
        assert!(e.to_string().contains("/nonexistent/depth.onnx"), "{e}");
        let mut chain = e.source();
        let mut io = false;
        while let Some(s) = chain {
            io |= s.downcast_ref::<std::io::Error>().is_some();
            chain = s.source();
        }
        assert!(io, "the OS error is reachable through source(): {e:?}");
    }

    #[test]
    fn refusals_name_the_key() {
        let cfg = config::Config {
            camera: config::CameraConfig { intrinsics: IntrinsicsSource::Source, ..Default::default() },
            ..Default::default()
        };
        let e = refused(&cfg);
        assert!(matches!(e, GraphError::IntrinsicsUnknown) && e.to_string().contains("camera.intrinsics"), "{e}");
        let mut cfg = config::Config::default();
        cfg.camera.intrinsics = IntrinsicsSource::Config;
        cfg.odometry.enabled = false;
        cfg.enhancer.kind = EnhancerKind::OmdfSr;
        cfg.enhancer.model = PathBuf::from("/nonexistent/sr.onnx");
        let e = refused(&cfg);
        assert!(matches!(e, GraphError::SrModel(_)) && e.to_string().starts_with("enhancer.model: "), "{e}");
        assert!(e.source().is_some(), "the model error is kept as the source");
    }
}
