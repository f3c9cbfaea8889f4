//! The tracker stage: anchored Kabsch odometry on every frame.
//!
//! Per frame: keypoints on the preprocessed image (optionally only on the static anchor), depth
//! at each keypoint from the [`DepthProvider`], lifting to 3D through the undistorted camera
//! model, matching against the current keyframe, Kabsch inside RANSAC, refinement on the inliers,
//! with estimated depth direct alignment of the whole image against the keyframe's
//! ([`crate::direct`], `odometry.direct`), plausibility checks, and the pose
//! `T_world_camera = T_world_keyframe · T_keyframe_camera` with the first frame's camera as the
//! world frame.
//!
//! Measuring against a keyframe rather than only the previous frame keeps the error from
//! growing with every frame while the camera stays near the keyframe; when the keyframe cannot
//! be matched, the previous frame is tried and the current frame becomes the new keyframe. A
//! frame without a trustworthy pose is `Lost` (never a guessed or NaN pose); the following frames
//! are matched against the last keyframe again, and after `reinit_after_lost` lost frames
//! tracking restarts with a new segment at the last known pose. New keyframes are made when the
//! overlap with the keyframe, the distance or the rotation from it, or the time since it cross
//! the configured thresholds; they feed the keyframe path (the enhancer, the map).
//!
//! Everything is allocated in [`Tracker::new`]; `process` allocates nothing with ground-truth
//! depth (tract allocates inside a network run).

use crate::anchor::AnchorScale;
use crate::depth::DepthProvider;
use crate::direct::{DirectAligner, DirectParams};
use crate::features::{Descriptor, Detector, DetectorParams, Keypoint, PATCH_RADIUS};
use crate::kabsch::{Ransac, RansacParams, RefineParams, kabsch, refine_reprojection, refine_residual, spread_ratio};
use crate::matcher::{Match, MatchParams, Matcher};
use config::{AnchorMode, DepthScale, DirectAlign, IntrinsicsSource, OdometryConfig, PoseRefine};
use endo_core::camera::CameraModel;
use endo_core::frame::{Frame, PoseEstimate, TrackState};
use endo_core::stage::{Stage, StageError};
use nalgebra::{Isometry3, Point3};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

/// Counters of the tracker, readable from any thread.
#[derive(Debug, Default)]
pub struct TrackerCounters {
    /// Frames with a measured pose.
    pub tracked: AtomicU64,
    /// Frames without a pose.
    pub lost: AtomicU64,
    /// Keyframes made.
    pub keyframes: AtomicU64,
    /// Times tracking came back after being lost, against the last keyframe.
    pub recoveries: AtomicU64,
    /// Track segments started (the first one included).
    pub segments: AtomicU64,
    /// Poses taken from the previous frame because the keyframe could not be matched.
    pub fallbacks: AtomicU64,
    /// Poses refined by direct alignment (`odometry.direct`).
    pub direct_refined: AtomicU64,
    /// Poses on which direct alignment ran but whose feature pose was kept (too few pixels, no
    /// lower error, or an implausible step).
    pub direct_declined: AtomicU64,
    /// Segments whose metric scale was measured on the instrument shaft
    /// (`odometry.anchor_diameter_mm`).
    pub anchor_scaled: AtomicU64,
    /// Segments that started without a shaft measurement (the previous scale kept).
    pub anchor_missed: AtomicU64,
    /// Why each keyframe after a segment's first was made: the first rule of
    /// `odometry.keyframe` that held, in this order.
    pub keyframe_reasons: KeyframeReasons,
}

/// Counts of keyframes by the rule that made them (`odometry.keyframe`), each keyframe under the
/// first rule that held.
#[derive(Debug, Default)]
pub struct KeyframeReasons {
    /// The keyframe could no longer be matched, and the pose came from the previous frame.
    pub unmatched: AtomicU64,
    /// The support left fell below `min_overlap`.
    pub overlap: AtomicU64,
    /// The camera moved more than `max_translation_mm`, or `max_baseline_ratio` of the
    /// keyframe's median depth, from the keyframe.
    pub translation: AtomicU64,
    /// The camera turned more than `max_rotation_deg` from the keyframe.
    pub rotation: AtomicU64,
    /// More than `max_interval_s` passed since the keyframe.
    pub interval: AtomicU64,
}

impl KeyframeReasons {
    /// `(name, count)` of each rule, in the order they are checked.
    pub fn counts(&self) -> [(&'static str, u64); 5] {
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        [
            ("unmatched", get(&self.unmatched)),
            ("overlap", get(&self.overlap)),
            ("translation", get(&self.translation)),
            ("rotation", get(&self.rotation)),
            ("interval", get(&self.interval)),
        ]
    }
}

/// The keypoints of one frame with their descriptors and 3D points (camera frame).
#[derive(Debug)]
struct Features {
    kp: Vec<Keypoint>,
    desc: Vec<Descriptor>,
    pts: Vec<Point3<f64>>,
    /// Each keypoint's normalised, undistorted image coordinates (the ray `(x, y, 1)`).
    rays: Vec<(f64, f64)>,
    valid3d: usize,
}

impl Features {
    fn with_capacity(n: usize) -> Self {
        Self {
            kp: Vec::with_capacity(n),
            desc: Vec::with_capacity(n),
            pts: Vec::with_capacity(n),
            rays: Vec::with_capacity(n),
            valid3d: 0,
        }
    }
    fn copy_from(&mut self, o: &Features) {
        self.kp.clear();
        self.kp.extend_from_slice(&o.kp);
        self.desc.clear();
        self.desc.extend_from_slice(&o.desc);
        self.pts.clear();
        self.pts.extend_from_slice(&o.pts);
        self.rays.clear();
        self.rays.extend_from_slice(&o.rays);
        self.valid3d = o.valid3d;
    }
}

#[derive(Debug)]
struct Reference {
    feats: Features,
    pose: Isometry3<f64>,
    id: u32,
    t_source_s: f64,
    present: bool,
    /// Inliers of the first frame registered against this keyframe: the support a fresh
    /// keyframe has, against which the overlap of later frames is measured.
    base_inliers: usize,
    /// The factor its depth was given (`PoseEstimate::depth_scale`).
    scale: f64,
    /// The median depth of its keypoints with depth (NaN when none has depth).
    median_depth: f64,
}

/// The outcome of registering the current frame against a reference.
#[derive(Debug, Clone, Copy)]
struct Registration {
    /// `T_reference_current`.
    ref_from_cur: Isometry3<f64>,
    matches: usize,
    inliers: usize,
    rms_mm: f64,
    /// Factor applied to the current frame's depth to match the reference's scale (1 unless
    /// `odometry.depth_scale = "segment"`).
    scale: f64,
}

/// The largest change of depth scale accepted between a frame and its reference; a larger one
/// is a failed registration, not a scale.
const MAX_SCALE_STEP: f64 = 1.5;

/// A directly aligned pose is kept only if the keypoint inliers' median reprojection error
/// under it is at most this many times their error under the keypoint pose ...
///
/// Direct alignment trusts the keyframe's depth on every textured pixel, the keypoints only
/// where they match. Where the depth's shape is wrong the image can be fitted better by a wrong
/// pose; the keypoints then disagree. On the sinus video the check brings the ATE from 3.3 to
/// 2.9 % of the path (BENCHMARKS.md, "The keypoints' check on direct alignment"). On the
/// simulator, where the shading's shape means little, it limits the drift that direct alignment
/// adds but does not remove it: over three seeds the median ATE is 1.34× that of the keypoints
/// alone with the check and 1.85× without (BENCHMARKS.md, "Range to depth in the shading").
/// A tighter 1.0 cost the sinus video more (ATE 3.4 %, rotation error per pair 1.12° against
/// 0.67°).
pub const DIRECT_AGREEMENT: f64 = 1.2;
/// ... or at most this many pixels, whichever is larger (a keypoint pose good to a fraction of
/// a pixel leaves the alignment that much room).
pub const DIRECT_AGREEMENT_FLOOR_PX: f64 = 1.0;

/// Anchored Kabsch odometry as a pipeline stage.
pub struct Tracker {
    cfg: OdometryConfig,
    intrinsics: IntrinsicsSource,
    camera: CameraModel,
    depth: Box<dyn DepthProvider>,
    /// The factor given to the current frame's depth to match its reference (1 unless
    /// `odometry.depth_scale = "segment"`).
    cur_scale: f64,
    /// The metric factor from the instrument shaft, applied to every frame's estimated depth
    /// before anything else (1 until measured; `odometry.anchor_diameter_mm`).
    metric: f64,
    /// The shaft measurement, with estimated depth and `odometry.anchor_diameter_mm` set.
    anchor_scale: Option<AnchorScale>,
    /// Rescale estimated depth to the reference's scale (`odometry.depth_scale = "segment"`).
    rescale: bool,
    /// The final fit, `auto` resolved.
    refine: PoseRefine,
    /// Direct alignment against the keyframe (`odometry.direct`, `auto` resolved).
    direct: Option<DirectAligner>,
    detector: Detector,
    matcher: Matcher,
    ransac: Ransac,
    cur: Features,
    prev: Reference,
    kf: Reference,
    matches: Vec<Match>,
    predicted: Vec<Keypoint>,
    velocity: Option<Isometry3<f64>>,
    p: Vec<Point3<f64>>,
    q: Vec<Point3<f64>>,
    /// Where the current frame sees each `p` (normalised coordinates), for the reprojection fit.
    seen: Vec<(f64, f64)>,
    /// Scratch for the median depth ratio of `odometry.depth_scale = "segment"`.
    ratios: Vec<f64>,
    /// Scratch: the inliers within 3 standard deviations after the first reprojection fit.
    close: Vec<u16>,
    /// Scratch: the current frame's depth of each pair, for the reprojection fit.
    depths: Vec<f64>,
    last_pose: Isometry3<f64>,
    lost_run: u32,
    /// Scratch for the keypoints' reprojection errors (direct alignment's check).
    errors: Vec<f64>,
    segment: u32,
    started: bool,
    next_kf_id: u32,
    counters: Arc<TrackerCounters>,
    load: Option<Arc<endo_core::priority::TrackLoad>>,
}

impl std::fmt::Debug for Tracker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tracker").field("depth", &self.depth.name()).field("segment", &self.segment).finish()
    }
}

fn nan_point() -> Point3<f64> {
    Point3::new(f64::NAN, f64::NAN, f64::NAN)
}

fn finite(t: &Isometry3<f64>) -> bool {
    t.translation.vector.iter().all(|v| v.is_finite()) && t.rotation.coords.iter().all(|v| v.is_finite())
}

impl Tracker {
    /// A tracker for frames up to `max_w × max_h` with the given camera and depth provider.
    /// `camera` is used when `intrinsics` is `Config`; with `Source`, each frame's ground-truth
    /// intrinsics are used.
    pub fn new(
        cfg: &OdometryConfig,
        intrinsics: IntrinsicsSource,
        camera: CameraModel,
        depth: Box<dyn DepthProvider>,
        max_w: u32,
        max_h: u32,
    ) -> Self {
        let n = cfg.max_features.clamp(1, config::MAX_FEATURES);
        let params = DetectorParams {
            max_features: n,
            fast_threshold: cfg.fast_threshold,
            grid_cell: cfg.grid_cell,
            specular_level: cfg.specular_level,
            instruments: cfg.exclude_instruments,
            max_width: cfg.detect_width,
        };
        let reference = || Reference {
            feats: Features::with_capacity(n),
            pose: Isometry3::identity(),
            id: 0,
            t_source_s: 0.0,
            present: false,
            base_inliers: 0,
            scale: 1.0,
            median_depth: f64::NAN,
        };
        let detector = Detector::new(params, max_w, max_h);
        tracing::info!(
            instruction_set = detector.instruction_set().name(),
            "keypoint detection's pixel loops dispatched"
        );
        let rescale = cfg.depth_scale == DepthScale::Segment && !depth.metric();
        let anchor_scale = (cfg.anchor_diameter_mm > 0.0 && !depth.metric())
            .then(|| AnchorScale::new(cfg.anchor_diameter_mm, cfg.specular_level));
        let refine = match cfg.refine {
            PoseRefine::Auto if depth.metric() => PoseRefine::Kabsch,
            PoseRefine::Auto => PoseRefine::Reprojection,
            r => r,
        };
        let direct = match cfg.direct {
            DirectAlign::Auto => !depth.metric(),
            DirectAlign::On => true,
            DirectAlign::Off => false,
        };
        tracing::info!(refine = ?refine, direct, depth = depth.name(), "pose refinement");
        let direct = direct.then(|| {
            DirectAligner::new(
                DirectParams { specular_level: cfg.specular_level, ..DirectParams::default() },
                max_w,
                max_h,
            )
        });
        Self {
            cfg: cfg.clone(),
            intrinsics,
            camera,
            depth,
            cur_scale: 1.0,
            metric: 1.0,
            anchor_scale,
            rescale,
            refine,
            direct,
            detector,
            matcher: Matcher::with_capacity(n),
            ransac: Ransac::with_capacity(n),
            cur: Features::with_capacity(n),
            prev: reference(),
            kf: reference(),
            matches: Vec::with_capacity(n),
            predicted: Vec::with_capacity(n),
            velocity: None,
            p: Vec::with_capacity(n),
            q: Vec::with_capacity(n),
            seen: Vec::with_capacity(n),
            ratios: Vec::with_capacity(n),
            close: Vec::with_capacity(n),
            depths: Vec::with_capacity(n),
            last_pose: Isometry3::identity(),
            lost_run: 0,
            errors: Vec::with_capacity(n),
            segment: 0,
            started: false,
            next_kf_id: 0,
            counters: Arc::default(),
            load: None,
        }
    }

    /// Reports the time of every frame to `load` (background work yields to it).
    pub fn with_load(mut self, load: Arc<endo_core::priority::TrackLoad>) -> Self {
        self.load = Some(load);
        self
    }

    /// The tracker's counters (share them with a status display before starting the pipeline).
    pub fn counters(&self) -> Arc<TrackerCounters> {
        Arc::clone(&self.counters)
    }

    fn ransac_params(&self) -> RansacParams {
        RansacParams {
            inlier_mm: self.cfg.inlier_mm,
            inlier_rel: self.cfg.inlier_rel + self.depth.relative_error(),
            max_iterations: self.cfg.ransac_max_iterations,
            confidence: self.cfg.ransac_confidence,
        }
    }

    /// Detects keypoints and lifts them to 3D. Returns false when the frame cannot be used.
    fn extract(&mut self, frame: &Frame) -> Result<bool, StageError> {
        let err = |reason: String| StageError::Frame { stage: "track", seq: frame.stamp.seq, reason };
        if self.intrinsics == IntrinsicsSource::Source {
            if !frame.truth.valid {
                return Err(err(
                    "camera.intrinsics = \"source\" but this source gives no intrinsics; set camera.intrinsics = \"config\" and fx, fy, cx, cy".into(),
                ));
            }
            self.camera = CameraModel::from_intrinsics(&frame.truth.intrinsics);
        }
        self.depth.prepare(frame).map_err(|e| err(e.to_string()))?;
        let crop = frame.crop;
        let (x0, y0) = (crop.x0 as f32, crop.y0 as f32);
        // The descriptor patch spans the detector's reduction factor more pixels here.
        let reach = self.detector.factor_for(frame.pre.width()) as f32 * (PATCH_RADIUS as f32 + 2.0);
        let inner = crop.radius - reach;
        let anchor = self.cfg.anchor;
        let region = self.cfg.region.map(|v| v as f32);
        let truth = &frame.truth;
        let (tw, th) = (truth.intrinsics.width as i64, truth.intrinsics.height as i64);
        let on_tool = |u: f32, v: f32| {
            // The keypoint and points 4 px around it on the tool: its patch sees the tool, not
            // the moving background behind the tool's edge.
            [(0i64, 0i64), (-4, 0), (4, 0), (0, -4), (0, 4)].iter().all(|&(dx, dy)| {
                let (x, y) = (u.round() as i64 + dx, v.round() as i64 + dy);
                x >= 0
                    && y >= 0
                    && x < tw
                    && y < th
                    && truth.tool_mask.get((y * tw + x) as usize).is_some_and(|&m| m > 127)
            })
        };
        let allowed = |x: f32, y: f32| {
            if crop.radius > 0.0 {
                let (dx, dy) = (x - crop.cx, y - crop.cy);
                if dx * dx + dy * dy > inner * inner || inner <= 0.0 {
                    return false;
                }
            }
            let (u, v) = (x + x0, y + y0);
            match anchor {
                AnchorMode::None => true,
                AnchorMode::ToolMask => truth.valid && on_tool(u, v),
                AnchorMode::Region => {
                    u >= region[0] + 4.0 && v >= region[1] + 4.0 && u < region[2] - 4.0 && v < region[3] - 4.0
                }
            }
        };
        self.detector.detect(&frame.pre, allowed, &mut self.cur.kp, &mut self.cur.desc);
        self.cur.pts.clear();
        self.cur.rays.clear();
        self.cur.valid3d = 0;
        for k in &self.cur.kp {
            let (u, v) = (k.x + x0, k.y + y0);
            let ray = self.camera.undistort(f64::from(u), f64::from(v));
            self.cur.rays.push(ray);
            let p = match self.depth.depth_at(frame, u, v) {
                Some(z) => {
                    let z = f64::from(z) * self.metric;
                    Point3::new(ray.0 * z, ray.1 * z, z)
                }
                None => nan_point(),
            };
            let valid = p.coords.iter().all(|c| c.is_finite());
            self.cur.valid3d += usize::from(valid);
            self.cur.pts.push(if valid { p } else { nan_point() });
        }
        Ok(self.cur.valid3d >= self.cfg.min_inliers)
    }

    /// Registers the current features against `reference` (its keyframe or the previous frame).
    fn register(
        &mut self,
        use_keyframe: bool,
        seed: u64,
        guide: Option<(Isometry3<f64>, f32, f32)>,
    ) -> Option<Registration> {
        let r = if use_keyframe { &self.kf } else { &self.prev };
        let mut mp = MatchParams {
            ratio: self.cfg.ratio as f32,
            max_hamming: self.cfg.max_hamming,
            max_disparity_px: f32::INFINITY,
        };
        let train = if let Some((predicted, x0, y0)) = guide {
            // Guided matching: where each reference keypoint should appear if the camera keeps
            // its velocity; candidates farther than the search radius are not compared. This
            // keeps repeated texture (a staple cartridge, printed rings) from winning the ratio
            // test against its neighbours.
            let cur_from_ref = predicted.inverse() * r.pose;
            self.predicted.clear();
            for (k, p) in r.feats.kp.iter().zip(&r.feats.pts) {
                let mut g = *k;
                let c = cur_from_ref * p;
                if c.z.is_finite() && c.z > 1e-3 {
                    let px = self.camera.project_normalised(c.x / c.z, c.y / c.z);
                    (g.x, g.y) = (px.x as f32 - x0, px.y as f32 - y0);
                } else {
                    (g.x, g.y) = (1e9, 1e9);
                }
                self.predicted.push(g);
            }
            mp.max_disparity_px = self.cfg.search_radius_px;
            &self.predicted[..]
        } else {
            &r.feats.kp[..]
        };
        self.matcher.match_into((&self.cur.kp, &self.cur.desc), (train, &r.feats.desc), &mp, &mut self.matches);
        self.p.clear();
        self.q.clear();
        self.seen.clear();
        for m in &self.matches {
            let (a, b) = (r.feats.pts[usize::from(m.train)], self.cur.pts[usize::from(m.query)]);
            if a.z.is_finite() && b.z.is_finite() {
                self.p.push(a);
                self.q.push(b);
                self.seen.push(self.cur.rays[usize::from(m.query)]);
            }
        }
        let n = self.p.len();
        if n < self.cfg.min_inliers {
            return None;
        }
        self.ransac.seed(seed);
        let prm = self.ransac_params();
        // q ≈ T p: T maps reference camera coordinates to current ones.
        let fit = self.ransac.fit(&self.p, &self.q, &prm, self.cfg.min_inliers)?;
        if (fit.inliers as f64) < self.cfg.min_inlier_ratio * n as f64 || !finite(&fit.transform) {
            return None;
        }
        let (mut transform, mut rms_mm, mut scale) = (fit.transform, fit.rms_mm, 1.0);
        if self.refine == PoseRefine::Reprojection {
            // One pixel of keypoint noise; the depth's standard deviation is the RANSAC
            // tolerance's (the estimator's expected error included). The 3D inliers, whose
            // tolerance grows with the depth's error, may hold matches many pixels off: a second
            // fit keeps the pairs within 3 standard deviations of the first.
            let prm = self.ransac_params();
            let rp = RefineParams {
                sigma: 1.0 / self.camera.fx.max(1.0),
                depth_mm: 3.0 * prm.inlier_mm,
                depth_rel: 3.0 * prm.inlier_rel,
                huber: 2.0,
                iterations: 10,
            };
            self.depths.clear();
            self.depths.extend(self.q.iter().map(|q| q.z));
            let idx = self.ransac.inlier_indices();
            transform = refine_reprojection(&transform, &self.p, &self.seen, &self.depths, idx, &rp).filter(finite)?;
            self.close.clear();
            for &i in idx {
                let k = usize::from(i);
                if refine_residual(&transform, &self.p[k], self.seen[k], self.depths[k], &rp) <= 3.0 {
                    self.close.push(i);
                }
            }
            if self.close.len() >= self.cfg.min_inliers && self.close.len() < idx.len() {
                transform = refine_reprojection(&transform, &self.p, &self.seen, &self.depths, &self.close, &rp)
                    .filter(finite)?;
            }
        }
        if self.rescale {
            // The current frame's depth at the reference's scale.
            let idx = self.ransac.inlier_indices();
            scale = match self.refine {
                // The pose does not rest on this frame's depth: the median ratio of the depth
                // the reference's points have here to the depth estimated for them.
                PoseRefine::Reprojection => {
                    self.ratios.clear();
                    for &i in idx {
                        let (a, b) = (transform * self.p[usize::from(i)], self.q[usize::from(i)]);
                        if a.z > 0.0 && b.z > 0.0 {
                            self.ratios.push(a.z / b.z);
                        }
                    }
                    if self.ratios.len() < self.cfg.min_inliers {
                        return None;
                    }
                    let mid = self.ratios.len() / 2;
                    *self.ratios.select_nth_unstable_by(mid, f64::total_cmp).1
                }
                // The inliers' spread in the reference over their spread here.
                PoseRefine::Kabsch | PoseRefine::Auto => spread_ratio(&self.p, &self.q, idx)?,
            };
            let step = scale / r.scale;
            if !(1.0 / MAX_SCALE_STEP..=MAX_SCALE_STEP).contains(&step) {
                return None;
            }
            for q in &mut self.q {
                q.coords *= scale;
            }
            if self.refine != PoseRefine::Reprojection {
                // The rigid fit again on the rescaled points.
                transform = kabsch(&self.p, &self.q, Some(idx)).filter(finite)?;
            }
        }
        if transform != fit.transform {
            let idx = self.ransac.inlier_indices();
            let sq: f64 =
                idx.iter().map(|&i| (transform * self.p[usize::from(i)] - self.q[usize::from(i)]).norm_squared()).sum();
            rms_mm = (sq / idx.len().max(1) as f64).sqrt();
        }
        Some(Registration { ref_from_cur: transform.inverse(), matches: n, inliers: fit.inliers, rms_mm, scale })
    }

    /// Median reprojection error in pixels of the last registration's inliers under
    /// `cur_from_ref` (reference points into the current camera).
    fn keypoint_error_px(&mut self, cur_from_ref: &Isometry3<f64>) -> Option<f64> {
        self.errors.clear();
        for &i in self.ransac.inlier_indices() {
            let c = cur_from_ref * self.p[usize::from(i)];
            let s = self.seen[usize::from(i)];
            if c.z > 1e-6 {
                self.errors.push(self.camera.fx * (c.x / c.z - s.0).hypot(c.y / c.z - s.1));
            }
        }
        if self.errors.is_empty() {
            return None;
        }
        let m = self.errors.len() / 2;
        Some(*self.errors.select_nth_unstable_by(m, f64::total_cmp).1)
    }

    /// True when the step from the previous pose to `pose` is physically plausible.
    fn plausible(&self, pose: &Isometry3<f64>) -> bool {
        if !finite(pose) {
            return false;
        }
        if !self.prev.present {
            return true;
        }
        let step = self.prev.pose.inverse() * pose;
        step.translation.vector.norm() <= self.cfg.max_step_mm
            && step.rotation.angle().to_degrees() <= self.cfg.max_step_deg
    }

    /// At a segment's start, with `odometry.anchor_diameter_mm`: the metric factor measured on
    /// the instrument shaft, the current frame's points brought to it; where the shaft cannot be
    /// measured the factor stays as it was.
    fn measure_metric_scale(&mut self, frame: &Frame) {
        let Some(a) = &mut self.anchor_scale else { return };
        let t0 = std::time::Instant::now();
        let measured = a.measure(frame, &self.camera, self.depth.as_ref());
        let ms = format_args!("{:.1}", t0.elapsed().as_secs_f64() * 1e3);
        match measured {
            Ok(m) => {
                let step = m.factor / self.metric;
                for p in &mut self.cur.pts {
                    p.coords *= step;
                }
                self.metric = m.factor;
                self.counters.anchor_scaled.fetch_add(1, Ordering::Relaxed);
                tracing::info!(
                    segment = self.segment,
                    factor = format_args!("{:.4}", m.factor),
                    shaft_distance_mm = format_args!("{:.1}", m.shaft.distance_mm()),
                    slices = m.slices,
                    edge_rms_px = format_args!("{:.2}", m.edge_rms_px),
                    samples = m.samples,
                    spread = format_args!("{:.3}", m.spread),
                    ms,
                    "metric scale from the instrument shaft"
                );
            }
            Err(why) => {
                self.counters.anchor_missed.fetch_add(1, Ordering::Relaxed);
                tracing::info!(
                    segment = self.segment,
                    factor = format_args!("{:.4}", self.metric),
                    reason = why.reason(),
                    ms,
                    "no shaft measurement at the segment's start; the scale stays"
                );
            }
        }
    }

    fn make_keyframe(&mut self, frame: &Frame, pose: Isometry3<f64>) -> u32 {
        self.kf.feats.copy_from(&self.cur);
        self.kf.pose = pose;
        self.kf.id = self.next_kf_id;
        self.kf.t_source_s = frame.stamp.t_source_s;
        self.kf.present = true;
        self.kf.base_inliers = 0;
        self.kf.scale = self.cur_scale;
        // The median depth of its keypoints, the scale of the parallax a move from it gives
        // (`max_baseline_ratio`, when that rule is on), in the units its points are in.
        self.depths.clear();
        if self.cfg.keyframe.max_baseline_ratio > 0.0 {
            self.depths.extend(self.cur.pts.iter().map(|p| p.z).filter(|z| z.is_finite() && *z > 0.0));
        }
        self.kf.median_depth = if self.depths.is_empty() {
            f64::NAN
        } else {
            let mid = self.depths.len() / 2;
            *self.depths.select_nth_unstable_by(mid, f64::total_cmp).1
        };
        if let Some(d) = &mut self.direct {
            d.keep_as_reference(frame, self.depth.as_ref(), &self.camera, self.cur_scale * self.metric);
        }
        self.next_kf_id = self.next_kf_id.wrapping_add(1);
        self.counters.keyframes.fetch_add(1, Ordering::Relaxed);
        self.kf.id
    }

    /// The frame against the keyframe, first guided by the constant-velocity prediction, then
    /// unguided, then against the previous frame; the first plausible pose wins. Returns the
    /// registration, the pose and whether it was measured against the keyframe.
    fn register_cascade(&mut self, frame: &Frame) -> Option<(Registration, Isometry3<f64>, bool)> {
        let seed = frame.stamp.seq;
        let mut from_keyframe = true;
        let guide = match (self.prev.present, self.velocity) {
            (true, Some(v)) if self.cfg.search_radius_px > 0.0 => {
                Some((self.prev.pose * v, frame.crop.x0 as f32, frame.crop.y0 as f32))
            }
            _ => None,
        };
        let mut reg =
            guide.and_then(|g| self.register(true, seed, Some(g))).map(|r| (r, self.kf.pose * r.ref_from_cur));
        if let Some((_, pose)) = reg
            && !self.plausible(&pose)
        {
            reg = None;
        }
        if reg.is_none() {
            reg = self.register(true, seed, None).map(|r| (r, self.kf.pose * r.ref_from_cur));
        }
        if let Some((_, pose)) = reg
            && !self.plausible(&pose)
        {
            reg = None;
        }
        if reg.is_none() && self.prev.present && self.prev.id != u32::MAX {
            from_keyframe = false;
            reg = self.register(false, seed ^ 0x5555, None).map(|r| (r, self.prev.pose * r.ref_from_cur));
            if let Some((_, pose)) = reg
                && !self.plausible(&pose)
            {
                reg = None;
            }
        }
        reg.map(|(r, pose)| (r, pose, from_keyframe))
    }

    fn track(&mut self, frame: &Frame, out: &mut PoseEstimate) -> Result<(), StageError> {
        let usable = self.extract(frame)?;
        out.features = self.cur.kp.len() as u32;
        out.features_3d = self.cur.valid3d as u32;
        if !usable {
            return Ok(());
        }
        if let Some(d) = &mut self.direct {
            let (w, h, step) = self.detector.gray_size();
            d.build(self.detector.gray(), w, h, step, &frame.crop);
        }
        if !self.kf.present {
            // Start a segment: the first one at the world origin, later ones at the last pose.
            if self.started {
                self.segment += 1;
            }
            self.started = true;
            self.counters.segments.fetch_add(1, Ordering::Relaxed);
            let pose = self.last_pose;
            // The segment's scale is the estimator's at its first keyframe, made metric by the
            // instrument shaft where it can be measured.
            self.measure_metric_scale(frame);
            self.cur_scale = 1.0;
            out.depth_scale = self.metric as f32;
            out.keyframe_id = self.make_keyframe(frame, pose);
            out.keyframe = true;
            out.state = TrackState::Initialised;
            out.world_from_camera = pose;
            out.segment = self.segment;
            return Ok(());
        }
        let Some((r, mut pose, from_keyframe)) = self.register_cascade(frame) else { return Ok(()) };
        if let Some(d) = &mut self.direct
            && d.has_reference()
        {
            // The feature pose is the start; the result must lower the photometric error and
            // still be a plausible step.
            let start = pose.inverse() * self.kf.pose;
            let refined = d.align(&self.camera, &start).map(|res| {
                let mut p = self.kf.pose * res.cur_from_ref.inverse();
                // Products of products of unit quaternions drift off unit length.
                p.rotation.renormalize();
                p
            });
            // The keypoints must still agree: the inliers' median reprojection error under
            // the refined pose may exceed that of the keypoint pose by DIRECT_AGREEMENT (or
            // reach DIRECT_AGREEMENT_FLOOR_PX), no more.
            let agrees = |tr: &mut Self, p: &Isometry3<f64>| {
                if !from_keyframe {
                    return true;
                }
                let kf = tr.kf.pose;
                match (tr.keypoint_error_px(&(pose.inverse() * kf)), tr.keypoint_error_px(&(p.inverse() * kf))) {
                    (Some(a), Some(b)) => b <= (DIRECT_AGREEMENT * a).max(DIRECT_AGREEMENT_FLOOR_PX),
                    _ => true,
                }
            };
            match refined {
                Some(p) if self.plausible(&p) && agrees(self, &p) => {
                    pose = p;
                    self.counters.direct_refined.fetch_add(1, Ordering::Relaxed);
                }
                _ => {
                    self.counters.direct_declined.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        if r.scale != 1.0 {
            // The frame's points at the segment's scale, as they will be when it is the
            // reference of the next frame or a keyframe.
            for p in &mut self.cur.pts {
                p.coords *= r.scale;
            }
        }
        self.cur_scale = r.scale;
        out.depth_scale = (r.scale * self.metric) as f32;
        out.state = TrackState::Tracking;
        // Every pose is a product of products of unit quaternions, whose norm drifts.
        pose.rotation.renormalize();
        out.world_from_camera = pose;
        out.matches = r.matches as u32;
        out.inliers = r.inliers as u32;
        out.residual_mm = r.rms_mm as f32;
        out.segment = self.segment;
        out.keyframe_id = self.kf.id;
        let k = &self.cfg.keyframe;
        let from_kf = self.kf.pose.inverse() * pose;
        // Overlap: the support left, relative to the support the keyframe had on the first frame
        // measured against it. Relative, so that anchored mode (few keypoints on the tool) and
        // unanchored mode (the whole view) use the same threshold.
        if from_keyframe && self.kf.base_inliers == 0 {
            self.kf.base_inliers = r.inliers;
        }
        let overlap = if from_keyframe { r.inliers as f64 / self.kf.base_inliers.max(1) as f64 } else { 0.0 };
        let reasons = &self.counters.keyframe_reasons;
        let reason = if !from_keyframe {
            Some(&reasons.unmatched)
        } else if overlap < k.min_overlap {
            Some(&reasons.overlap)
        } else if from_kf.translation.vector.norm() > k.max_translation_mm
            || (k.max_baseline_ratio > 0.0
                && from_kf.translation.vector.norm() > k.max_baseline_ratio * self.kf.median_depth)
        {
            Some(&reasons.translation)
        } else if from_kf.rotation.angle().to_degrees() > k.max_rotation_deg {
            Some(&reasons.rotation)
        } else if k.max_interval_s > 0.0 && frame.stamp.t_source_s - self.kf.t_source_s > k.max_interval_s {
            Some(&reasons.interval)
        } else {
            None
        };
        if !from_keyframe {
            self.counters.fallbacks.fetch_add(1, Ordering::Relaxed);
        }
        if let Some(counter) = reason {
            counter.fetch_add(1, Ordering::Relaxed);
            out.keyframe_id = self.make_keyframe(frame, pose);
            out.keyframe = true;
        }
        Ok(())
    }
}

impl Stage for Tracker {
    fn name(&self) -> &'static str {
        "track"
    }

    fn process(&mut self, frame: &mut Frame) -> Result<(), StageError> {
        let t0 = std::time::Instant::now();
        let mut out = PoseEstimate { state: TrackState::Lost, segment: self.segment, ..PoseEstimate::default() };
        let result = self.track(frame, &mut out);
        if out.has_pose() {
            if self.lost_run > 0 && out.state == TrackState::Tracking {
                self.counters.recoveries.fetch_add(1, Ordering::Relaxed);
            }
            self.lost_run = 0;
            self.last_pose = out.world_from_camera;
            self.counters.tracked.fetch_add(1, Ordering::Relaxed);
            // Constant-velocity prediction for guided matching on the next frame.
            self.velocity = self.prev.present.then(|| self.prev.pose.inverse() * out.world_from_camera);
            // The current frame becomes the previous one.
            std::mem::swap(&mut self.prev.feats, &mut self.cur);
            self.prev.pose = out.world_from_camera;
            self.prev.present = true;
            self.prev.scale = self.cur_scale;
            // Marks whether the previous frame is the keyframe itself (then there is no point
            // in falling back to it).
            self.prev.id = if out.keyframe { u32::MAX } else { 0 };
        } else {
            out.state = TrackState::Lost;
            out.world_from_camera = self.last_pose;
            self.counters.lost.fetch_add(1, Ordering::Relaxed);
            self.lost_run += 1;
            // A lost frame is no reference: the next frame goes back to the keyframe, unguided.
            self.prev.present = false;
            self.velocity = None;
            if self.lost_run >= self.cfg.reinit_after_lost && self.kf.present {
                self.kf.present = false;
            }
        }
        frame.pose = out;
        if let Some(l) = &self.load {
            l.record(t0.elapsed());
        }
        result
    }
}

/// The live counters as the status line shows them.
impl std::fmt::Display for TrackerCounters {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let (tracked, lost) = (get(&self.tracked), get(&self.lost));
        write!(
            f,
            "track {:.1}% ({} lost), {} keyframes",
            100.0 * tracked as f64 / (tracked + lost).max(1) as f64,
            lost,
            get(&self.keyframes),
        )?;
        let reasons: Vec<String> = self
            .keyframe_reasons
            .counts()
            .iter()
            .filter(|(_, n)| *n > 0)
            .map(|(name, n)| format!("{name} {n}"))
            .collect();
        if !reasons.is_empty() {
            write!(f, " (by {})", reasons.join(", "))?;
        }
        write!(f, ", {} recoveries, {} segments", get(&self.recoveries), get(&self.segments))?;
        let (refined, declined) = (get(&self.direct_refined), get(&self.direct_declined));
        if refined + declined > 0 {
            write!(f, ", {refined} of {} poses refined directly", refined + declined)?;
        }
        let (scaled, missed) = (get(&self.anchor_scaled), get(&self.anchor_missed));
        if scaled + missed > 0 {
            write!(f, ", metric scale from the shaft in {scaled} of {} segments", scaled + missed)?;
        }
        Ok(())
    }
}
