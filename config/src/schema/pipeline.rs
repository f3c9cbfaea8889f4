//! The runtime and the first stage: `[pipeline]` with its rings, `[preprocess]`.

use serde::Deserialize;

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
    /// How far the background threads (the mapper, the publishers, the viewers, OpenIGTLink)
    /// lower their scheduling priority below the real-time path's
    /// (Linux nice levels), 0 to 19; 0 = the same priority. Default 10.
    pub background_nice: u8,
    /// How the keyframe work (the mapper and the OmDF-SR texture refiner) is scheduled when
    /// `background_nice` is above 0. Default `idle`.
    pub keyframe_priority: KeyframePriority,
    /// The rings between stages.
    pub rings: RingsConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            pool_frames: 16,
            lockstep: false,
            background_nice: 10,
            keyframe_priority: KeyframePriority::Idle,
            rings: RingsConfig::default(),
        }
    }
}

/// `pipeline.keyframe_priority`: how the mapper and the texture refiner are scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KeyframePriority {
    /// Linux's `SCHED_IDLE`: a core runs them only when no other thread wants it, and a frame
    /// thread that wakes takes the core from them at once (on other systems: nice 19).
    Idle,
    /// Nice levels: the mapper at `background_nice`, the refiner at 19.
    Nice,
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
