//! Depth providers: where the z-depth of a keypoint comes from.
//!
//! - [`TruthDepth`]: the simulator's ground truth, the oracle for evaluation;
//! - [`ModelDepth`]: a monocular network run by tract ([`models::DepthNet`]), its output turned
//!   into millimetres by the configured metric scale (`depth.scale_mm`; `depth.output` says
//!   whether the network predicts depth, inverse depth or the range along each ray, which
//!   [`RayCosine`] turns into z-depth through the lens);
//! - [`ShadingDepth`](crate::shading::ShadingDepth): depth from the light's fall-off.
//!
//! The network and the shading compute a map per frame ([`DepthMapSource`]), in a
//! [`DepthStage`] of their own; the tracker then reads the map in the frame ([`FrameDepth`]).
//!
//! Both refuse depth at discontinuities (a keypoint on a tool edge would otherwise be lifted
//! half onto the tool, half onto the wall behind it): the 3×3 neighbourhood must be valid and
//! within a relative tolerance of its centre, and the depth is then interpolated bilinearly.

use config::{CameraConfig, DepthConfig, DepthKind, DepthOutput, IntrinsicsSource};
use endo_core::camera::CameraModel;
use endo_core::frame::Frame;
use models::DepthNet;

/// Why depth could not be provided.
#[derive(Debug, thiserror::Error)]
pub enum DepthError {
    /// The network could not be loaded or run.
    #[error(transparent)]
    Model(#[from] models::ModelError),
    /// The configuration asks for something the source cannot give.
    #[error("{0}")]
    Unavailable(String),
}

/// A per-pixel depth source for the tracker.
pub trait DepthProvider: Send {
    /// A short name for logs and reports.
    fn name(&self) -> &'static str;
    /// Prepares the depth of `frame` (runs a network, for example). Called once per frame
    /// before any [`DepthProvider::depth_at`].
    fn prepare(&mut self, frame: &Frame) -> Result<(), DepthError>;
    /// Z-depth in millimetres at raw-frame pixel `(u, v)`, or `None` where it is unknown or at
    /// a depth edge.
    fn depth_at(&self, frame: &Frame, u: f32, v: f32) -> Option<f32>;
    /// Expected relative error of the depth (0 for ground truth); widens the RANSAC threshold.
    fn relative_error(&self) -> f64 {
        0.0
    }
    /// True for depth that is metric by construction (the simulator's ground truth), which the
    /// tracker never rescales (`odometry.depth_scale`).
    fn metric(&self) -> bool {
        false
    }
}

/// Bilinear depth at `(x, y)` of a `w × h` map, if its 3×3 neighbourhood is valid and smooth.
#[allow(clippy::too_many_arguments)] // A per-keypoint function on the hot path: plain values, no struct to fill.
pub fn sample_smooth(map: &[f32], w: usize, h: usize, x: f32, y: f32, min: f32, max: f32, rel_tol: f32) -> Option<f32> {
    if !(x.is_finite() && y.is_finite()) || map.len() < w * h {
        return None;
    }
    let (xi, yi) = (x.round() as i64, y.round() as i64);
    if xi < 1 || yi < 1 || xi + 1 >= w as i64 || yi + 1 >= h as i64 {
        return None;
    }
    let (xi, yi) = (xi as usize, yi as usize);
    let centre = map[yi * w + xi];
    if !(centre >= min && centre <= max) {
        return None;
    }
    let tol = rel_tol * centre;
    for yy in yi - 1..=yi + 1 {
        for xx in xi - 1..=xi + 1 {
            let d = map[yy * w + xx];
            if !(d >= min && d <= max && (d - centre).abs() <= tol) {
                return None;
            }
        }
    }
    let (x0, y0) = (x.floor().max(0.0) as usize, y.floor().max(0.0) as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let top = map[y0 * w + x0] * (1.0 - fx) + map[y0 * w + x1] * fx;
    let bottom = map[y1 * w + x0] * (1.0 - fx) + map[y1 * w + x1] * fx;
    let d = top * (1.0 - fy) + bottom * fy;
    (d.is_finite() && d > 0.0).then_some(d)
}

/// Depth at raw-frame pixel `(u, v)` of a `fw × fh` frame from a `w × h` map covering the whole
/// frame (a network's output), with the edge check of [`sample_smooth`] at 5 %.
#[allow(clippy::too_many_arguments)]
pub(crate) fn sample_scaled(
    map: &[f32],
    (w, h): (u32, u32),
    (fw, fh): (u32, u32),
    u: f32,
    v: f32,
    min: f32,
    max: f32,
) -> Option<f32> {
    if fw == 0 || fh == 0 {
        return None;
    }
    let x = (u + 0.5) * w as f32 / fw as f32 - 0.5;
    let y = (v + 0.5) * h as f32 / fh as f32 - 0.5;
    sample_smooth(map, w as usize, h as usize, x, y, min, max, 0.05)
}

/// The simulator's exact depth.
#[derive(Debug, Clone)]
pub struct TruthDepth {
    min: f32,
    max: f32,
}

impl TruthDepth {
    /// Ground-truth depth limited to the configured range.
    pub fn new(cfg: &DepthConfig) -> Self {
        Self { min: cfg.min_mm.max(1e-3) as f32, max: cfg.max_mm as f32 }
    }
}

impl DepthProvider for TruthDepth {
    fn metric(&self) -> bool {
        true
    }
    fn name(&self) -> &'static str {
        "truth"
    }
    fn prepare(&mut self, _frame: &Frame) -> Result<(), DepthError> {
        Ok(())
    }
    fn depth_at(&self, frame: &Frame, u: f32, v: f32) -> Option<f32> {
        let t = &frame.truth;
        if !t.valid {
            return None;
        }
        let (w, h) = (t.intrinsics.width as usize, t.intrinsics.height as usize);
        sample_smooth(&t.depth_mm, w, h, u, v, self.min, self.max, 0.03)
    }
}

/// What a [`RayCosine`] table was built for: map size, frame size, lens.
type RayKey = ((u32, u32), (u32, u32), Option<CameraModel>);

/// Per cell of a depth map that covers the whole frame: the cosine of the cell's ray's angle
/// to the optical axis, which turns a range (distance from the lens along the ray) into
/// z-depth. The light's fall-off measures range, and so does a network trained on range
/// (`depth.output = "range"`).
///
/// The lens is `[camera]`'s: its focal lengths and principal point (`"config"`), a pinhole of
/// its field of view at the frame's size (`"fov"`), or the lens the source reports with each
/// frame (`"source"`, the simulator; frames without one keep the range). Lens distortion is
/// undone for each cell's centre. The table is built again only when the map size, the frame
/// size or the lens change, into storage reserved up front.
#[derive(Debug)]
pub struct RayCosine {
    lens: Option<CameraConfig>,
    /// The lens the source reported with the last frame.
    pub(crate) source: Option<CameraModel>,
    built_for: Option<RayKey>,
    table: Vec<f32>,
}

impl RayCosine {
    /// A table for maps of up to `cells` cells through `lens` (`None`: no lens, every cosine 1).
    pub fn new(lens: Option<CameraConfig>, cells: usize) -> Self {
        Self { lens, source: None, built_for: None, table: Vec::with_capacity(cells) }
    }

    /// Takes the lens the source reported with `frame`, for `camera.intrinsics = "source"`.
    pub fn observe(&mut self, frame: &Frame) {
        self.source = frame.truth.valid.then(|| CameraModel::from_intrinsics(&frame.truth.intrinsics));
    }

    /// The lens for frames of `fw × fh`, if known.
    pub fn camera_for(&self, fw: u32, fh: u32) -> Option<CameraModel> {
        let lens = self.lens.as_ref()?;
        match lens.intrinsics {
            IntrinsicsSource::Source => self.source,
            IntrinsicsSource::Config => Some(CameraModel::from_config(lens)),
            IntrinsicsSource::Fov => Some(CameraModel::from_config(&lens.resolve(fw, fh))),
        }
    }

    /// The cosines of a `w × h` map over an `fw × fh` frame, row by row.
    pub fn table(&mut self, (w, h): (u32, u32), (fw, fh): (u32, u32)) -> &[f32] {
        let camera = self.camera_for(fw, fh);
        if self.built_for != Some(((w, h), (fw, fh), camera)) {
            self.built_for = Some(((w, h), (fw, fh), camera));
            self.table.clear();
            for cy in 0..h {
                for cx in 0..w {
                    let c = camera.map_or(1.0, |cam| {
                        // The cell's centre in frame pixels (pixel centres at integers).
                        let u = (f64::from(cx) + 0.5) * f64::from(fw) / f64::from(w) - 0.5;
                        let v = (f64::from(cy) + 0.5) * f64::from(fh) / f64::from(h) - 0.5;
                        let (x, y) = cam.undistort(u, v);
                        let c = 1.0 / (1.0 + x * x + y * y).sqrt();
                        if c.is_finite() { c as f32 } else { 1.0 }
                    });
                    self.table.push(c);
                }
            }
        }
        &self.table
    }
}

/// A depth network, with its output in millimetres at the network's resolution.
#[derive(Debug)]
pub struct ModelDepth {
    net: DepthNet,
    output: DepthOutput,
    /// Range to z-depth, for `output = "range"` (no lens until [`ModelDepth::with_camera`]).
    ray: RayCosine,
    scale: f32,
    min: f32,
    max: f32,
    map: Vec<f32>,
    frame_w: u32,
    frame_h: u32,
    rel_error: f64,
}

impl ModelDepth {
    /// Loads the network of `cfg.model` (checked against the manifest, test-run once).
    pub fn new(cfg: &DepthConfig) -> Result<Self, DepthError> {
        let net = DepthNet::load(&cfg.model)?;
        let (w, h) = net.size();
        Ok(Self {
            net,
            output: cfg.output,
            ray: RayCosine::new(None, w as usize * h as usize),
            scale: cfg.scale_mm as f32,
            min: cfg.min_mm.max(1e-3) as f32,
            max: cfg.max_mm as f32,
            map: vec![0.0; w as usize * h as usize],
            frame_w: 0,
            frame_h: 0,
            rel_error: cfg.model_rel_error,
        })
    }

    /// The same network, knowing the lens of `camera`: with `output = "range"` its ranges
    /// become z-depth along the optical axis ([`RayCosine`]). Other outputs are depth already.
    pub fn with_camera(mut self, camera: &CameraConfig) -> Self {
        let (w, h) = self.net.size();
        self.ray = RayCosine::new(Some(camera.clone()), w as usize * h as usize);
        self
    }

    /// How the network's file was checked against the model manifest.
    pub fn verified(&self) -> &models::manifest::Verified {
        self.net.verified()
    }

    /// The depth map of the last frame, millimetres, at [`ModelDepth::size`].
    pub fn map(&self) -> &[f32] {
        &self.map
    }

    /// Width and height of the depth map.
    pub fn size(&self) -> (u32, u32) {
        self.net.size()
    }
}

impl DepthProvider for ModelDepth {
    fn name(&self) -> &'static str {
        "model"
    }
    fn prepare(&mut self, frame: &Frame) -> Result<(), DepthError> {
        let raw = &frame.raw;
        let out = self.net.run(raw.as_bytes(), raw.width(), raw.height())?;
        for (m, &o) in self.map.iter_mut().zip(out) {
            *m = match self.output {
                DepthOutput::Depth | DepthOutput::Range => o * self.scale,
                DepthOutput::InverseDepth if o > 1e-9 => self.scale / o,
                DepthOutput::InverseDepth => 0.0,
            };
        }
        self.frame_w = raw.width();
        self.frame_h = raw.height();
        if self.output == DepthOutput::Range {
            self.ray.observe(frame);
            let cos = self.ray.table(self.net.size(), (self.frame_w, self.frame_h));
            for (m, &c) in self.map.iter_mut().zip(cos) {
                *m *= c;
            }
        }
        Ok(())
    }
    fn depth_at(&self, _frame: &Frame, u: f32, v: f32) -> Option<f32> {
        sample_scaled(&self.map, self.net.size(), (self.frame_w, self.frame_h), u, v, self.min, self.max)
    }
    fn relative_error(&self) -> f64 {
        self.rel_error
    }
}

/// A provider that computes a whole depth map per frame, for a [`DepthStage`].
pub trait DepthMapSource: DepthProvider {
    /// The map of the last prepared frame, millimetres, 0 where unknown.
    fn last_map(&self) -> (&[f32], (u32, u32));
    /// The most values a map can have (to size the frames' buffers).
    fn max_map_pixels(&self) -> usize;
}

impl DepthMapSource for ModelDepth {
    fn last_map(&self) -> (&[f32], (u32, u32)) {
        (&self.map, self.net.size())
    }
    fn max_map_pixels(&self) -> usize {
        let (w, h) = self.net.size();
        w as usize * h as usize
    }
}

impl DepthMapSource for crate::shading::ShadingDepth {
    fn last_map(&self) -> (&[f32], (u32, u32)) {
        (self.map(), self.size())
    }
    fn max_map_pixels(&self) -> usize {
        Self::max_pixels()
    }
}

/// The depth stage: computes a depth map of every frame in its own thread (a network, or the
/// light's fall-off) and stores it in the frame, so that it and tracking overlap on two cores.
pub struct DepthStage {
    source: Box<dyn DepthMapSource>,
}

impl std::fmt::Debug for DepthStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DepthStage").field("source", &self.source.name()).finish()
    }
}

impl DepthStage {
    /// A stage running `source`.
    pub fn new(source: Box<dyn DepthMapSource>) -> Self {
        Self { source }
    }
    /// Values in the largest depth map (to size the frames' buffers).
    pub fn map_pixels(&self) -> usize {
        self.source.max_map_pixels()
    }
}

/// Copies `map` of `w × h` into `frame.depth`. False when the frame's buffer is too small.
fn write_map(map: &[f32], (w, h): (u32, u32), frame: &mut Frame) -> bool {
    let d = &mut frame.depth;
    if d.mm.capacity() < map.len() || map.len() != w as usize * h as usize {
        d.valid = false;
        return false;
    }
    d.mm.clear();
    d.mm.extend_from_slice(map);
    (d.width, d.height, d.valid) = (w, h, true);
    true
}

impl endo_core::stage::Stage for DepthStage {
    fn name(&self) -> &'static str {
        "depth"
    }
    fn process(&mut self, frame: &mut Frame) -> Result<(), endo_core::stage::StageError> {
        let seq = frame.stamp.seq;
        let err = |reason: String| endo_core::stage::StageError::Frame { stage: "depth", seq, reason };
        frame.depth.valid = false;
        self.source.prepare(frame).map_err(|e| err(e.to_string()))?;
        let (map, size) = self.source.last_map();
        if !write_map(map, size, frame) {
            return Err(err("the frame's depth buffer is smaller than the depth map".into()));
        }
        Ok(())
    }
}

/// Depth written into the frame by a [`DepthStage`] upstream.
#[derive(Debug, Clone)]
pub struct FrameDepth {
    min: f32,
    max: f32,
    rel_error: f64,
}

impl FrameDepth {
    /// Reads `frame.depth`, with the limits and error of `cfg`.
    pub fn new(cfg: &DepthConfig) -> Self {
        Self { min: cfg.min_mm.max(1e-3) as f32, max: cfg.max_mm as f32, rel_error: cfg.model_rel_error }
    }
}

impl DepthProvider for FrameDepth {
    fn name(&self) -> &'static str {
        "frame"
    }
    fn prepare(&mut self, _frame: &Frame) -> Result<(), DepthError> {
        Ok(())
    }
    fn depth_at(&self, frame: &Frame, u: f32, v: f32) -> Option<f32> {
        let d = &frame.depth;
        if !d.valid {
            return None;
        }
        let frame_size = (frame.raw.width(), frame.raw.height());
        sample_scaled(&d.mm, (d.width, d.height), frame_size, u, v, self.min, self.max)
    }
    fn relative_error(&self) -> f64 {
        self.rel_error
    }
}

/// The provider `cfg` asks for; `ground_truth` says whether the source gives ground truth, and
/// `camera` is the lens (which the shading needs to turn range into depth).
pub fn provider(
    cfg: &DepthConfig,
    camera: &config::CameraConfig,
    ground_truth: bool,
) -> Result<Box<dyn DepthProvider>, DepthError> {
    match cfg.kind {
        DepthKind::Truth if ground_truth => Ok(Box::new(TruthDepth::new(cfg))),
        DepthKind::Truth => Err(DepthError::Unavailable(
            "depth.kind = \"truth\" needs a source with ground truth (source.kind = \"sim\"); \
             use depth.kind = \"model\" for cameras and recordings"
                .into(),
        )),
        DepthKind::Model => Ok(Box::new(ModelDepth::new(cfg)?)),
        DepthKind::Shading => Ok(Box::new(crate::shading::ShadingDepth::new(cfg).with_camera(camera))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_interpolates_smooth_depth_and_refuses_edges_and_holes() {
        let (w, h) = (8usize, 6usize);
        let mut map: Vec<f32> = (0..w * h).map(|i| 50.0 + (i % w) as f32 * 0.1).collect();
        let d = sample_smooth(&map, w, h, 3.5, 2.0, 1.0, 500.0, 0.03).expect("smooth");
        assert!((d - 50.35).abs() < 1e-4, "{d}");
        map[2 * w + 4] = 80.0; // a step: the tool in front of the wall
        assert_eq!(sample_smooth(&map, w, h, 3.5, 2.0, 1.0, 500.0, 0.03), None);
        map[2 * w + 4] = 0.0; // a hole
        assert_eq!(sample_smooth(&map, w, h, 4.0, 2.0, 1.0, 500.0, 0.03), None);
        map[2 * w + 4] = f32::NAN;
        assert_eq!(sample_smooth(&map, w, h, 4.0, 2.0, 1.0, 500.0, 0.03), None);
        assert_eq!(sample_smooth(&map, w, h, 0.2, 2.0, 1.0, 500.0, 0.03), None, "border");
        assert_eq!(sample_smooth(&map, w, h, f32::NAN, 2.0, 1.0, 500.0, 0.03), None);
    }
}
