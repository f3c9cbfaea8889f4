//! The schema: one struct per TOML table. Defaults here mirror `config/sim.toml`.

use serde::Deserialize;
use std::path::PathBuf;

/// The whole configuration file.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// `[device]`: identity of this appliance.
    pub device: DeviceConfig,
    /// `[source]`: where frames come from and how fast.
    pub source: SourceConfig,
    /// `[sim]`: the simulated endoscope, used when `source.kind = "sim"`.
    pub sim: SimConfig,
    /// `[replay]`: a directory of recorded frames, used when `source.kind = "replay"`.
    pub replay: ReplayConfig,
    /// `[v4l2]`: a live video device, used when `source.kind = "v4l2"`.
    pub v4l2: V4l2Config,
    /// `[record]`: recording of the captured frames.
    pub record: RecordConfig,
    /// `[pipeline]`: pool, rings and scheduling mode.
    pub pipeline: PipelineConfig,
    /// `[preprocess]`: field-of-view crop and brightness normalisation.
    pub preprocess: PreprocessConfig,
    /// `[camera]`: intrinsics and lens distortion used by odometry.
    pub camera: CameraConfig,
    /// `[depth]`: where per-pixel depth comes from.
    pub depth: DepthConfig,
    /// `[odometry]`: features, matching, Kabsch + RANSAC, tracking loss and keyframes.
    pub odometry: OdometryConfig,
    /// `[enhancer]`: the resolution enhancer on the keyframe path.
    pub enhancer: EnhancerConfig,
    /// `[map]`: the bounded keyframe map.
    pub map: MapConfig,
    /// `[mesh]`: depth fusion into a voxel-block TSDF and mesh extraction.
    pub mesh: MeshConfig,
    /// `[stats]`: status output.
    pub stats: StatsConfig,
    /// `[publish]`: meshes, poses, status and keyframe images over zenoh.
    pub publish: PublishConfig,
}

/// `[device]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeviceConfig {
    /// Name of this tower on the network; letters, digits, `-` and `_`. Default `"tower-1"`.
    pub name: String,
}

impl Default for DeviceConfig {
    fn default() -> Self {
        Self { name: "tower-1".into() }
    }
}

/// Which source feeds the pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SourceKind {
    /// The hil-sim simulated endoscope.
    Sim,
    /// A directory of PNG/JPEG frames.
    Replay,
    /// A V4L2 video device.
    V4l2,
}

/// `[source]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SourceConfig {
    /// `sim`, `replay` or `v4l2`. Default `sim`.
    pub kind: SourceKind,
    /// Frame rate in frames per second, 1 to 240. Default 30. In real-time mode the source is
    /// paced at this rate; in lockstep mode it sets the simulated clock only.
    pub fps: f64,
    /// Frame width in pixels, 64 to 4096 (sim and v4l2). Default 640.
    pub width: u32,
    /// Frame height in pixels, 64 to 4096 (sim and v4l2). Default 480.
    pub height: u32,
}

impl Default for SourceConfig {
    fn default() -> Self {
        Self { kind: SourceKind::Sim, fps: 30.0, width: 640, height: 480 }
    }
}

/// Named camera motion profiles of the simulator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MotionProfile {
    /// A slow sweep across the cavity wall.
    SlowSurvey,
    /// Fast side-to-side panning.
    FastPan,
    /// Advancing towards the tissue and back.
    PushIn,
    /// A nearly still scope with physiological hand tremor.
    Tremor,
}

impl MotionProfile {
    /// Every profile, in documentation order.
    pub const ALL: [MotionProfile; 4] = [Self::SlowSurvey, Self::FastPan, Self::PushIn, Self::Tremor];

    /// The profile's name as written in the config and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::SlowSurvey => "slow-survey",
            Self::FastPan => "fast-pan",
            Self::PushIn => "push-in",
            Self::Tremor => "tremor",
        }
    }
}

impl std::str::FromStr for MotionProfile {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("unknown motion profile `{s}`; allowed: {}", Self::ALL.map(|p| p.name()).join(", ")))
    }
}

/// `[sim]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Seed of the scene and of the motion; the same seed renders the same frames. Default 7.
    pub seed: u64,
    /// Camera motion profile. Default `slow-survey`.
    pub profile: MotionProfile,
    /// Horizontal field of view of the simulated lens in degrees, 30 to 120. Default 70.
    pub hfov_deg: f64,
    /// Slow breathing deformation of the cavity wall. Default true.
    pub breathing: bool,
    /// Standard deviation of sensor noise in 8-bit levels, 0 to 20. Default 2.
    pub noise_sigma: f64,
    /// Radius of the circular field of view as a fraction of the image height, 0.3 to 1.0.
    /// Default 0.55 (the circle is clipped slightly at the top and bottom).
    pub fov_radius: f64,
    /// Render the surgical tool held still in view. Default true.
    pub tool: bool,
    /// Threads that render each frame, 1 to 16 (row bands). Default 2.
    pub render_threads: u32,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            seed: 7,
            profile: MotionProfile::SlowSurvey,
            hfov_deg: 70.0,
            breathing: true,
            noise_sigma: 2.0,
            fov_radius: 0.55,
            tool: true,
            render_threads: 2,
        }
    }
}

/// `[replay]`
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Directory of `.png` / `.jpg` / `.jpeg` frames, played in file-name order. Relative paths
    /// are taken from the working directory. Required when `source.kind = "replay"`.
    pub dir: Option<PathBuf>,
    /// Start again from the first frame after the last. Default false.
    #[serde(rename = "loop")]
    pub looping: bool,
    /// For a recording (a directory with `index.tsv`): `recorded` plays at the recorded capture
    /// times, `fps` at `source.fps`. Plain directories always play at `source.fps`. Lockstep
    /// mode plays as fast as the stages allow. Default `recorded`.
    pub timing: ReplayTiming,
}

/// How a recording is paced on replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReplayTiming {
    /// At the recorded capture times.
    #[default]
    Recorded,
    /// At `source.fps`.
    Fps,
}

/// How recorded frames are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RecordFormatConfig {
    /// Lossless PNG.
    #[default]
    Png,
    /// The device's MJPEG frames as delivered (PNG for sources without compressed frames).
    AsDelivered,
}

/// `[record]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordConfig {
    /// Record every captured frame. Default false.
    pub enabled: bool,
    /// Directory of the recording; created, and must not already hold one. Default
    /// `recordings/latest`.
    pub dir: PathBuf,
    /// Disk budget in MiB, 1 to 10,000,000; frames past it are not recorded. Default 4096.
    pub budget_mib: u64,
    /// `png` (lossless) or `as-delivered`. Default `png`.
    pub format: RecordFormatConfig,
}

impl Default for RecordConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            dir: PathBuf::from("recordings/latest"),
            budget_mib: 4096,
            format: RecordFormatConfig::Png,
        }
    }
}

/// Pixel formats a V4L2 device may deliver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PixelFormat {
    /// Packed YUV 4:2:2.
    Yuyv,
    /// Motion JPEG.
    Mjpeg,
    /// Packed 8-bit RGB.
    Rgb24,
    /// Planar Y with interleaved UV at half resolution.
    Nv12,
}

/// `[v4l2]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct V4l2Config {
    /// Device node. Default `/dev/video0`.
    pub device: PathBuf,
    /// Requested pixel format. Default `yuyv`.
    pub pixel_format: PixelFormat,
    /// Number of mmap streaming buffers, 4 to 32. Default 4.
    pub buffers: u32,
    /// Exposure (V4L2 `exposure_absolute`, device units) to set at start, where the device has
    /// the control; absent: leave the device's setting.
    pub exposure: Option<i64>,
    /// Gain (V4L2 `gain`, device units) to set at start, where the device has the control;
    /// absent: leave the device's setting.
    pub gain: Option<i64>,
}

impl Default for V4l2Config {
    fn default() -> Self {
        Self {
            device: PathBuf::from("/dev/video0"),
            pixel_format: PixelFormat::Yuyv,
            buffers: 4,
            exposure: None,
            gain: None,
        }
    }
}

/// What a ring does when its consumer falls behind and it is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WhenFull {
    /// The oldest queued frame is dropped to make room (keeps latency lowest).
    OverwriteOldest,
    /// The new frame is dropped.
    DropNewest,
}

/// Declares a ring's config table; each ring has its own defaults for keys left out.
macro_rules! ring_config {
    ($(#[$doc:meta])* $name:ident, $capacity:expr, $when_full:expr) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
        #[serde(deny_unknown_fields, default)]
        pub struct $name {
            /// Slots in the ring, 1 to 64.
            pub capacity: usize,
            /// Policy when full in real-time mode (lockstep mode never drops).
            pub when_full: WhenFull,
        }

        impl Default for $name {
            fn default() -> Self {
                Self { capacity: $capacity, when_full: $when_full }
            }
        }
    };
}

ring_config!(
    /// `[pipeline.rings.capture]`: source to preprocessing. Default capacity 4, `overwrite-oldest`.
    CaptureRingConfig, 4, WhenFull::OverwriteOldest
);
ring_config!(
    /// `[pipeline.rings.depth]`: preprocessing to the depth network (only with
    /// `depth.kind = "model"`). Default capacity 2, `overwrite-oldest`.
    DepthRingConfig, 2, WhenFull::OverwriteOldest
);
ring_config!(
    /// `[pipeline.rings.track]`: preprocessing (or the depth network) to the tracker. Default capacity 2,
    /// `overwrite-oldest`.
    TrackRingConfig, 2, WhenFull::OverwriteOldest
);
ring_config!(
    /// `[pipeline.rings.enhance]`: tracker to the enhancer (the keyframe path). Default capacity
    /// 2, `drop-newest`.
    EnhanceRingConfig, 2, WhenFull::DropNewest
);
ring_config!(
    /// `[pipeline.rings.map]`: enhancer to the map stage, which hands keyframes to the mapper
    /// (only with `map.enabled`). Default capacity 2, `drop-newest`.
    MapRingConfig, 2, WhenFull::DropNewest
);

/// `[pipeline.rings]`
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RingsConfig {
    /// Source to preprocessing.
    pub capture: CaptureRingConfig,
    /// Preprocessing to the depth network.
    pub depth: DepthRingConfig,
    /// Preprocessing (or the depth network) to the tracker.
    pub track: TrackRingConfig,
    /// Tracker to the enhancer.
    pub enhance: EnhanceRingConfig,
    /// Enhancer to the map stage.
    pub map: MapRingConfig,
}

/// `[pipeline]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Frame slots preallocated at start, 3 to 64; at least the capacities of the rings in use
    /// plus one frame per stage and one at the source (a ring and its stage are in use when
    /// their part runs: depth with `depth.kind = "model"`, track with odometry, enhance with an
    /// enhancer, map with `map.enabled`). Default 16.
    pub pool_frames: usize,
    /// Lockstep mode: nothing is dropped and every frame is processed in order. Default false.
    pub lockstep: bool,
    /// The rings between stages.
    pub rings: RingsConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self { pool_frames: 16, lockstep: false, rings: RingsConfig::default() }
    }
}

/// How the circular field of view is found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FovMode {
    /// Detected from the first frame that shows one (the dark border of the scope image).
    Auto,
    /// Given by `cx`, `cy` and `radius`.
    Fixed,
    /// No crop: the whole frame is used.
    Off,
}

/// `[preprocess.fov]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FovConfig {
    /// `auto`, `fixed` or `off`. Default `auto`.
    pub mode: FovMode,
    /// Luminance (0 to 255) below which a pixel counts as outside the optics, for `auto`.
    /// Default 12.
    pub threshold: u8,
    /// Circle centre x in pixels, for `fixed`.
    pub cx: f64,
    /// Circle centre y in pixels, for `fixed`.
    pub cy: f64,
    /// Circle radius in pixels, for `fixed`; must be positive.
    pub radius: f64,
    /// Pixels trimmed inside the circle's edge (its blurred rim), 0 to 64. Default 2.
    pub margin: f64,
}

impl Default for FovConfig {
    fn default() -> Self {
        Self { mode: FovMode::Auto, threshold: 12, cx: 0.0, cy: 0.0, radius: 0.0, margin: 2.0 }
    }
}

/// `[preprocess.brightness]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BrightnessConfig {
    /// Normalise brightness. Default true.
    pub enabled: bool,
    /// Mean luminance inside the field of view after normalisation, 16 to 240. Default 110.
    pub target_mean: f64,
    /// Smallest gain applied, 0.1 to 1. Default 0.5.
    pub min_gain: f64,
    /// Largest gain applied, 1 to 16. Default 4.
    pub max_gain: f64,
    /// Pixels at or above this luminance (specular highlights) are left out of the mean, 128
    /// to 255. Default 245.
    pub highlight_level: u8,
    /// Temporal smoothing of the gain, 0 (each frame on its own, as in the OmDF-SR paper) to
    /// 0.99. Default 0.
    pub smoothing: f64,
}

impl Default for BrightnessConfig {
    fn default() -> Self {
        Self { enabled: true, target_mean: 110.0, min_gain: 0.5, max_gain: 4.0, highlight_level: 245, smoothing: 0.0 }
    }
}

/// `[preprocess]`
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PreprocessConfig {
    /// The circular field of view.
    pub fov: FovConfig,
    /// Brightness normalisation.
    pub brightness: BrightnessConfig,
}

/// Where the camera intrinsics come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IntrinsicsSource {
    /// The source's own (the simulator knows its lens exactly); an error for other sources.
    Source,
    /// `fx`, `fy`, `cx`, `cy` and the distortion coefficients of `[camera]`.
    Config,
}

/// `[camera]`: the pinhole model with OpenCV's radial-tangential distortion, in pixels of the
/// raw frame as captured.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// `source` or `config`. Default `source`.
    pub intrinsics: IntrinsicsSource,
    /// Focal length along x in pixels, for `config`; positive.
    pub fx: f64,
    /// Focal length along y in pixels, for `config`; positive.
    pub fy: f64,
    /// Principal point x in pixels, for `config`.
    pub cx: f64,
    /// Principal point y in pixels, for `config`.
    pub cy: f64,
    /// Radial distortion k1, -2 to 2 (OpenCV order k1 k2 p1 p2 k3). Default 0.
    pub k1: f64,
    /// Radial distortion k2, -2 to 2. Default 0.
    pub k2: f64,
    /// Tangential distortion p1, -0.5 to 0.5. Default 0.
    pub p1: f64,
    /// Tangential distortion p2, -0.5 to 0.5. Default 0.
    pub p2: f64,
    /// Radial distortion k3, -2 to 2. Default 0.
    pub k3: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            intrinsics: IntrinsicsSource::Source,
            fx: 0.0,
            fy: 0.0,
            cx: 0.0,
            cy: 0.0,
            k1: 0.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
            k3: 0.0,
        }
    }
}

/// Which depth provider lifts keypoints to 3D.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthKind {
    /// The simulator's ground-truth depth (the oracle, for evaluation); an error for other sources.
    Truth,
    /// A monocular depth network in ONNX run by tract (contract in docs/depth-model.md).
    Model,
}

/// What a depth network's output means.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthOutput {
    /// Depth: millimetres = output × `scale_mm`.
    Depth,
    /// Inverse depth (disparity-like): millimetres = `scale_mm` / output.
    InverseDepth,
}

/// `[depth]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthConfig {
    /// `truth` or `model`. Default `truth`.
    pub kind: DepthKind,
    /// ONNX file of the depth network, for `model`. Default
    /// `models/depth/depth-sim-w8-160x120.onnx`.
    pub model: PathBuf,
    /// `depth` or `inverse-depth`. Default `depth`.
    pub output: DepthOutput,
    /// Millimetres per output unit (the configured metric scale), 0.001 to 100000. Default 100.
    pub scale_mm: f64,
    /// Depths outside `min_mm`..`max_mm` are treated as unknown. Defaults 1 and 500.
    pub min_mm: f64,
    /// Largest valid depth in millimetres.
    pub max_mm: f64,
    /// Expected relative error of the network's depth, 0 to 0.5, added to
    /// `odometry.inlier_rel` for `model` (ground truth has none). Default 0.05.
    pub model_rel_error: f64,
}

impl Default for DepthConfig {
    fn default() -> Self {
        Self {
            kind: DepthKind::Truth,
            model: PathBuf::from("models/depth/depth-sim-w8-160x120.onnx"),
            output: DepthOutput::Depth,
            scale_mm: 100.0,
            min_mm: 1.0,
            max_mm: 500.0,
            model_rel_error: 0.05,
        }
    }
}

/// Where keypoints may lie.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AnchorMode {
    /// Anywhere in the field of view (unanchored).
    None,
    /// Only on the tool, by the simulator's tool mask (a segmentation mask on real video).
    ToolMask,
    /// Only inside `odometry.region`, a static object such as a held instrument.
    Region,
}

/// `[odometry.keyframe]`: when the current frame becomes the new reference keyframe.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KeyframeConfig {
    /// New keyframe when the inliers shared with the keyframe fall below this fraction of the
    /// inliers of the first frame measured against it, 0.05 to 1. Default 0.35.
    pub min_overlap: f64,
    /// New keyframe when the camera has moved this far from the keyframe, 0.1 to 1000 mm.
    /// Default 8.
    pub max_translation_mm: f64,
    /// New keyframe when the camera has turned this far from the keyframe, 0.5 to 180 degrees.
    /// Default 15.
    pub max_rotation_deg: f64,
    /// New keyframe at least this often, 0 (off) to 3600 seconds. Default 0.
    pub max_interval_s: f64,
}

impl Default for KeyframeConfig {
    fn default() -> Self {
        Self { min_overlap: 0.35, max_translation_mm: 8.0, max_rotation_deg: 15.0, max_interval_s: 0.0 }
    }
}

/// `[odometry]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OdometryConfig {
    /// Run the tracker. Default true.
    pub enabled: bool,
    /// `none`, `tool-mask` or `region`. Default `none`.
    pub anchor: AnchorMode,
    /// `[x0, y0, x1, y1]` in raw-frame pixels, for `anchor = "region"`.
    pub region: [u32; 4],
    /// Keypoints kept per frame, 32 to 2048. Default 600.
    pub max_features: usize,
    /// Starting FAST threshold in 8-bit levels, 3 to 80; it adapts to the texture. Default 12.
    pub fast_threshold: u8,
    /// Side of the grid cells that spread keypoints evenly, 8 to 256 pixels. Default 32.
    pub grid_cell: u32,
    /// Luminance at or above which a pixel is a specular highlight; keypoints within 6 pixels
    /// of one are discarded, 128 to 255. Default 235.
    pub specular_level: u8,
    /// Lowe's ratio test: best distance below this fraction of the second best, 0.5 to 1.
    /// Default 0.8.
    pub ratio: f64,
    /// Largest Hamming distance of a match (of 256 bits), 8 to 128. Default 64.
    pub max_hamming: u32,
    /// Guided matching: a keyframe keypoint is only compared with keypoints within this many
    /// pixels of where the constant-velocity prediction puts it; 0 (off) to 1000. Unguided
    /// matching is tried when guided matching fails. Default 40.
    pub search_radius_px: f32,
    /// RANSAC inlier threshold: a fixed part in millimetres, 0.01 to 50. Default 0.5.
    pub inlier_mm: f64,
    /// ... plus this fraction of the point's depth, 0 to 0.5. Default 0.01.
    pub inlier_rel: f64,
    /// Most RANSAC iterations per frame, 10 to 10000; fewer when the inlier ratio allows.
    /// Default 300.
    pub ransac_max_iterations: u32,
    /// Probability that RANSAC draws one outlier-free sample, 0.5 to 0.99999. Default 0.999.
    pub ransac_confidence: f64,
    /// Fewest inliers for a pose, 4 to 1000. Default 12.
    pub min_inliers: usize,
    /// Smallest inlier fraction of the matches for a pose, 0.05 to 1. Default 0.25.
    pub min_inlier_ratio: f64,
    /// Largest plausible motion between consecutive frames; more is a tracking failure.
    /// 0.1 to 1000 mm. Default 20.
    pub max_step_mm: f64,
    /// Largest plausible rotation between consecutive frames, 0.1 to 180 degrees. Default 20.
    pub max_step_deg: f64,
    /// Frames in a row without a pose after which tracking restarts from the current frame
    /// (a new segment, at the last known pose), 1 to 100000. Default 30.
    pub reinit_after_lost: u32,
    /// Keyframe decisions.
    pub keyframe: KeyframeConfig,
}

impl Default for OdometryConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            anchor: AnchorMode::None,
            region: [0, 0, 0, 0],
            max_features: 600,
            fast_threshold: 12,
            grid_cell: 32,
            specular_level: 235,
            ratio: 0.8,
            max_hamming: 64,
            search_radius_px: 40.0,
            inlier_mm: 0.5,
            inlier_rel: 0.01,
            ransac_max_iterations: 300,
            ransac_confidence: 0.999,
            min_inliers: 12,
            min_inlier_ratio: 0.25,
            max_step_mm: 20.0,
            max_step_deg: 20.0,
            reinit_after_lost: 30,
            keyframe: KeyframeConfig::default(),
        }
    }
}

/// Which frames the enhancer works on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EnhanceSelect {
    /// The keyframes odometry chooses (every Nth frame when odometry is disabled).
    Keyframes,
    /// Every Nth frame.
    EveryNth,
}

/// Which enhancer runs on the keyframe path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EnhancerKind {
    /// No enhancement: frames keep their resolution.
    None,
    /// Bicubic upscaling (Keys, a = -0.5): the explicit baseline enhancer.
    Bicubic,
    /// OmDF-SR super-resolution (`enhancer.model`, run by tract in tiles).
    OmdfSr,
}

/// `[enhancer]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnhancerConfig {
    /// `none`, `bicubic` or `omdf-sr`. Default `bicubic`.
    pub kind: EnhancerKind,
    /// Upscaling factor, 2 or 4. Default 2.
    pub scale: u32,
    /// `keyframes` or `every-nth`. Default `keyframes`.
    pub select: EnhanceSelect,
    /// Enhance every Nth frame, 1 to 1000, for `every-nth` or without odometry. Default 1.
    pub every_nth: u32,
    /// The OmDF-SR network (ONNX, contract in models/omdf_sr/export.py), for `omdf-sr`; its
    /// scale must equal `enhancer.scale`. Default `models/omdf_sr/omdf-sr-lite-x2-248x328.onnx`.
    pub model: PathBuf,
    /// Overlap of neighbouring tiles in low-resolution pixels, 0 to 32, blended seamlessly.
    /// Default 8.
    pub overlap: u32,
    /// Threads that run the tiles of an enhanced frame, 1 to 16, for `omdf-sr`; the image does
    /// not depend on it. Default 2.
    pub threads: u32,
}

impl Default for EnhancerConfig {
    fn default() -> Self {
        Self {
            kind: EnhancerKind::Bicubic,
            scale: 2,
            select: EnhanceSelect::Keyframes,
            every_nth: 1,
            model: PathBuf::from("models/omdf_sr/omdf-sr-lite-x2-248x328.onnx"),
            overlap: 8,
            threads: 2,
        }
    }
}

/// Which poses place keyframes in the map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MapPoses {
    /// The tracker's poses (the appliance).
    Tracker,
    /// The simulator's true poses relative to the first frame (an oracle, to measure fusion
    /// alone).
    Truth,
}

/// `[map]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapConfig {
    /// Build the keyframe map and the mesh (needs odometry). Default true.
    pub enabled: bool,
    /// Keyframes kept, 2 to 128 (`MAX_KEYFRAMES`). Each holds its texture (the enhanced image),
    /// a half-resolution depth map and its pose. Default 24.
    pub capacity: usize,
    /// A keyframe whose surface samples are seen by other keyframes at this fraction or more is
    /// redundant; when the map is full the most redundant one above this level is evicted,
    /// otherwise the oldest. 0.3 to 1. Default 0.8.
    pub redundant_coverage: f64,
    /// Keyframes waiting for the mapper, 1 to 8; when full, the oldest waiting one is replaced
    /// by the newest (and counted). Default 2.
    pub queue: usize,
    /// `tracker` or `truth`. Default `tracker`.
    pub poses: MapPoses,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self { enabled: true, capacity: 24, redundant_coverage: 0.8, queue: 2, poses: MapPoses::Tracker }
    }
}

/// How mesh vertices get their colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MeshColour {
    /// Sampled at each vertex from the keyframe of the map that sees it best (the full
    /// resolution of the super-resolved texture), voxel colour where none sees it.
    Keyframes,
    /// The colour fused into the voxels (one colour per voxel, averaged over keyframes).
    Voxels,
}

/// `[mesh]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MeshConfig {
    /// Voxel edge, 0.2 to 10 mm. Default 1.
    pub voxel_mm: f64,
    /// Truncation band of the signed distance, in voxels, 2 to 16. Default 4.
    pub truncation_voxels: f64,
    /// Voxel blocks (8³ voxels, 4 KiB each) in the volume, 64 to 65536 (`MAX_BLOCKS`); when
    /// full, the blocks least recently seen are evicted. Default 8192 (32 MiB).
    pub max_blocks: usize,
    /// Integration weight cap, 1 to 1000: the surface follows change after about this many
    /// observations. Default 32.
    pub max_weight: u32,
    /// Fewest observations for a voxel to be meshed, 1 to `max_weight`. Default 1.
    pub min_weight: u32,
    /// Depths fused, 1 to 100000 mm: nearer or farther depth is ignored. Default 5 to 150.
    pub min_depth_mm: f64,
    /// See `min_depth_mm`.
    pub max_depth_mm: f64,
    /// Every Nth depth pixel allocates blocks, 1 to 8 (voxels are updated from every pixel).
    /// Default 2.
    pub depth_stride: u32,
    /// `keyframes` or `voxels`. Default `keyframes`.
    pub colour: MeshColour,
}

impl Default for MeshConfig {
    fn default() -> Self {
        Self {
            voxel_mm: 1.0,
            truncation_voxels: 4.0,
            max_blocks: 8192,
            max_weight: 32,
            min_weight: 1,
            min_depth_mm: 5.0,
            max_depth_mm: 150.0,
            depth_stride: 2,
            colour: MeshColour::Keyframes,
        }
    }
}

/// `[stats]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StatsConfig {
    /// Seconds between status lines, 0.1 to 3600. Default 2.
    pub status_interval_s: f64,
}

impl Default for StatsConfig {
    fn default() -> Self {
        Self { status_interval_s: 2.0 }
    }
}

/// `[publish]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PublishConfig {
    /// Publish over zenoh while `endo-edge run` runs. Default true.
    pub enabled: bool,
    /// A zenoh configuration file (JSON5, zenoh's own format), relative to the working
    /// directory like every path here. Empty: the built-in peer that listens on
    /// `tcp/127.0.0.1:7447` only, with multicast scouting off (the same as
    /// `config/zenoh/peer-loopback.json5`). Default empty.
    pub zenoh_config: std::path::PathBuf,
    /// Poses waiting to be sent, 1 to 4096 (`MAX_PUBLISH_QUEUE`); when full the oldest is
    /// dropped and counted. (Mesh chunks wait in a queue with one place per chunk the volume
    /// can hold, `mesh.max_blocks`, where a newer version replaces a waiting one.)
    /// Default 64.
    pub pose_queue: usize,
    /// Publish each keyframe's image as JPEG. Default true.
    pub keyframe_images: bool,
    /// JPEG quality of keyframe images, 1 to 100. Default 85.
    pub jpeg_quality: u8,
    /// Seconds between status messages, 0.1 to 60. Default 1.
    pub status_interval_s: f64,
}

impl Default for PublishConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            zenoh_config: std::path::PathBuf::new(),
            pose_queue: 64,
            keyframe_images: true,
            jpeg_quality: 85,
            status_interval_s: 1.0,
        }
    }
}
