//! Tracking: `[camera]`, `[depth]`, `[odometry]` with `[odometry.keyframe]`.

use serde::Deserialize;
use std::path::PathBuf;

/// Where the camera intrinsics come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IntrinsicsSource {
    /// The source's own (the simulator knows its lens exactly); an error for other sources.
    Source,
    /// `fx`, `fy`, `cx`, `cy` and the distortion coefficients of `[camera]`.
    Config,
    /// A pinhole with the horizontal field of view `hfov_deg`, square pixels and the principal
    /// point at the image centre, at whatever size the source delivers (for uncalibrated video
    /// of any resolution); resolved to `config` values when the source is opened
    /// ([`CameraConfig::resolve`]).
    Fov,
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
    /// Horizontal field of view in degrees, 10 to 170, for `fov`. Default 70.
    pub hfov_deg: f64,
}

impl CameraConfig {
    /// With `intrinsics = "fov"`: the `config` intrinsics of that field of view for frames of
    /// `width × height` pixels (`fx = fy = width / 2 / tan(hfov / 2)`, principal point at the
    /// centre). Other settings are returned unchanged.
    pub fn resolve(&self, width: u32, height: u32) -> Self {
        if self.intrinsics != IntrinsicsSource::Fov {
            return self.clone();
        }
        let half = (self.hfov_deg.clamp(10.0, 170.0) * 0.5).to_radians();
        let f = f64::from(width) * 0.5 / half.tan();
        Self {
            intrinsics: IntrinsicsSource::Config,
            fx: f,
            fy: f,
            cx: (f64::from(width) - 1.0) * 0.5,
            cy: (f64::from(height) - 1.0) * 0.5,
            ..self.clone()
        }
    }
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
            hfov_deg: 70.0,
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
    /// Depth from the light's fall-off: the scope's light is at the lens, so nearer tissue is
    /// brighter. Smoothed linear luminance relative to the frame's median, raised to
    /// `-shading_exponent`: a range along each ray, made z-depth through the lens of
    /// `[camera]`, with the frame's median depth at `scale_mm` (docs/depth-model.md, "Depth
    /// from the light").
    Shading,
}

impl DepthKind {
    /// Whether this kind computes a depth map per frame in a `depth` stage of its own (the
    /// network and the shading do; ground truth comes with the frame).
    pub fn has_stage(self) -> bool {
        matches!(self, Self::Model | Self::Shading)
    }
}

/// What a depth network's output means.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthOutput {
    /// Depth: millimetres = output × `scale_mm`.
    Depth,
    /// Inverse depth (disparity-like): millimetres = `scale_mm` / output.
    InverseDepth,
    /// Range: the distance along each pixel's ray from the lens, millimetres = output ×
    /// `scale_mm`, turned into z-depth by the cosine of the ray's angle to the optical axis for
    /// the lens of `[camera]` (with no lens known, the range is taken for the depth). A network
    /// that learns range does not learn the lens it was trained through.
    Range,
}

/// `[depth]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthConfig {
    /// `truth`, `model` or `shading`. Default `truth`.
    pub kind: DepthKind,
    /// ONNX file of the depth network, for `model`. Default
    /// `models/depth/depth-sim-half16-160x120.onnx`.
    pub model: PathBuf,
    /// `depth` or `inverse-depth`. Default `depth`.
    pub output: DepthOutput,
    /// Millimetres per output unit (the configured metric scale), 0.001 to 100000. Default 100.
    /// For `shading`, the depth of a pixel as bright as the frame's median.
    pub scale_mm: f64,
    /// Depths outside `min_mm`..`max_mm` are treated as unknown. Defaults 1 and 500.
    pub min_mm: f64,
    /// Largest valid depth in millimetres.
    pub max_mm: f64,
    /// Expected relative error of the network's depth, 0 to 0.5, added to
    /// `odometry.inlier_rel` for `model` and `shading` (ground truth has none). Default 0.05.
    pub model_rel_error: f64,
    /// For `shading`: depth ∝ (linear luminance)^-exponent, 0.01 to 1. The inverse-square law
    /// alone gives 0.5; albedo, the surface's slant and the camera's tone curve make the best
    /// value smaller. Default 0.2 (fitted on real sinus endoscopy, docs/depth-model.md).
    pub shading_exponent: f64,
    /// For `shading`: the smoothing of the luminance, a Gaussian's sigma as a fraction of the
    /// frame's width, 0 to 0.2 (albedo detail such as vessels is not depth). Default 0.025.
    pub shading_blur: f64,
}

impl Default for DepthConfig {
    fn default() -> Self {
        Self {
            kind: DepthKind::Truth,
            model: PathBuf::from("models/depth/depth-sim-half16-160x120.onnx"),
            output: DepthOutput::Depth,
            scale_mm: 100.0,
            min_mm: 1.0,
            max_mm: 500.0,
            model_rel_error: 0.05,
            shading_exponent: 0.2,
            shading_blur: 0.025,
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
    /// New keyframe when the camera has moved this fraction of the keyframe's median keypoint
    /// depth, 0 (off) to 1. Default 0. The ratio of baseline to depth sets the parallax, and it
    /// does not depend on the depth's scale: on real video, where that scale is a guess
    /// (`depth.scale_mm`), depth estimators that disagree about it still space keyframes alike.
    pub max_baseline_ratio: f64,
    /// New keyframe when the camera has turned this far from the keyframe, 0.5 to 180 degrees.
    /// Default 15.
    pub max_rotation_deg: f64,
    /// New keyframe at least this often, 0 (off) to 3600 seconds. Default 0.
    pub max_interval_s: f64,
}

impl Default for KeyframeConfig {
    fn default() -> Self {
        Self {
            min_overlap: 0.35,
            max_translation_mm: 8.0,
            max_baseline_ratio: 0.0,
            max_rotation_deg: 15.0,
            max_interval_s: 0.0,
        }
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
    /// Side of the grid cells that spread keypoints evenly, 8 to 256 pixels of the image the
    /// keypoints are detected in (see `detect_width`). Default 32.
    pub grid_cell: u32,
    /// Frames wider than this many pixels (after the field-of-view crop) are detected on a copy
    /// box-averaged by the smallest integer factor that brings them to at most this width; 0,
    /// or 160 to 8192. At full resolution an HD endoscope's corners are mostly sensor noise and
    /// compression blocks, and few of them match from frame to frame. Default 640.
    pub detect_width: u32,
    /// Luminance at or above which a pixel is a specular highlight; keypoints within 6 pixels
    /// of one are discarded, 128 to 255. Default 235.
    pub specular_level: u8,
    /// Drop keypoints on instruments found by colour (grey or black steel, or hues tissue does
    /// not have), a classical instrument segmentation for video without a tool mask: a
    /// keypoint is dropped when half or more of the 11×11 pixels around it whose colour can be
    /// told (neither too dark nor a highlight) look like an instrument. Default false.
    pub exclude_instruments: bool,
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
    /// The scale of estimated depth (`model`, `shading`; the true depth is never rescaled):
    /// `per-frame`, each depth map as the estimator gives it; `segment`, each frame's depth
    /// rescaled to agree with the keyframe it is measured against, so that the scale set at a
    /// segment's first keyframe holds through the segment. Default `per-frame`.
    pub depth_scale: DepthScale,
    /// Metric scale from an instrument of known size: the diameter in millimetres of the round
    /// shaft of the instrument in view (a 5 mm grasper, a 12 mm stapler), or 0 for none. With
    /// estimated depth, each segment's first keyframe measures the shaft (its two silhouette
    /// edges give the distance to its axis) and sets the factor that brings the estimator's
    /// depth on the shaft to the measured depth; every later frame's depth takes that factor.
    /// Where the shaft cannot be measured the last measured factor holds, or the configured
    /// `depth.scale_mm` alone before any. The true depth is never rescaled. 0, or 1 to 30.
    /// Default 0.
    pub anchor_diameter_mm: f64,
    /// The pose's final fit on the RANSAC inliers: `kabsch`, the 3D–3D fit (the depth of both
    /// frames); `reprojection`, the Kabsch pose refined by Gauss–Newton on the reprojection error
    /// of the reference's 3D points in this frame, with this frame's depth weighed by its
    /// expected error, which estimated depth's errors disturb far less; `auto`, `kabsch` for the
    /// true depth and `reprojection` for estimated depth. Default `auto`.
    pub refine: PoseRefine,
    /// Direct image alignment after the feature pose: the pose against the keyframe refined on
    /// the brightness of all its textured pixels, lifted with the keyframe's depth (the few
    /// keypoints that tissue offers constrain the rotation poorly); `auto`, on for estimated
    /// depth and off for the true depth; `on`; `off`. Default `auto`.
    pub direct: DirectAlign,
    /// Keyframe decisions.
    pub keyframe: KeyframeConfig,
}

/// `odometry.refine`: the final fit of a pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PoseRefine {
    /// `kabsch` for the true depth, `reprojection` for estimated depth.
    Auto,
    /// Kabsch on the inliers' 3D points of both frames.
    Kabsch,
    /// Kabsch, then Gauss–Newton on the reprojection error of the reference's points.
    Reprojection,
}

/// `odometry.direct`: direct image alignment after the feature pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DirectAlign {
    /// On for estimated depth, off for the true depth.
    Auto,
    /// Always.
    On,
    /// Never.
    Off,
}

/// `odometry.depth_scale`: how the scale of estimated depth is kept over time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthScale {
    /// Each frame's depth as the estimator gives it (the shading puts every frame's median at
    /// `depth.scale_mm`).
    PerFrame,
    /// Rescaled per frame by the ratio of the spreads of the matched 3D points, frame against
    /// keyframe; the segment's first keyframe keeps the estimator's scale.
    Segment,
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
            detect_width: 640,
            specular_level: 235,
            exclude_instruments: false,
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
            depth_scale: DepthScale::PerFrame,
            anchor_diameter_mm: 0.0,
            refine: PoseRefine::Auto,
            direct: DirectAlign::Auto,
            keyframe: KeyframeConfig::default(),
        }
    }
}
