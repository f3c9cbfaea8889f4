//! Metric scale from an instrument of known diameter (`odometry.anchor_diameter_mm`).
//!
//! Relative and self-supervised depth has no metric scale; a round instrument shaft of known
//! radius `R` in view gives it. The two straight edges of a cylinder's silhouette are the traces
//! of the two planes through the camera centre that touch it. Those planes meet in the line
//! through the centre parallel to the shaft's axis, and the angle `2α` between them gives the
//! distance `d` from the centre to the axis, `sin α = R / d`. That fixes the axis in 3D, and
//! with it the z-depth of every pixel on the shaft; against the estimator's depth on the same
//! pixels it gives the factor, their median ratio ([`AnchorScale::measure`]).
//!
//! The shaft is found in an instrument mask: the source's tool mask where it gives one (the
//! simulator), else the classical colour segmentation of [`instrument_like`]. Of its 4-connected
//! regions the largest that enters from the edge of the view is taken, if it is elongated; its
//! silhouette is traced in one-pixel slices across its long axis, and from where it enters the
//! section is kept over which both edges stay straight: the shaft, before a collar or the jaws
//! widen or narrow it. Edges that are the view's border rather than the instrument's are not
//! used. Every step can refuse ([`AnchorReject`]); the tracker then keeps the scale it had.

use crate::depth::DepthProvider;
use crate::features::instrument_like;
use endo_core::camera::CameraModel;
use endo_core::frame::Frame;
use endo_core::image::luma;
use nalgebra::Vector3;

/// Why a frame gave no scale.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AnchorReject {
    /// No instrument region of useful size enters the view.
    NoInstrument,
    /// The largest instrument region is not elongated like a shaft.
    NotElongated,
    /// Too few slices with both edges inside the view, or no straight section from where the
    /// instrument enters.
    NoStraightShaft,
    /// The straight section is split along its length, as a stapler's two jaws are: not a
    /// round shaft.
    Split,
    /// The edges do not describe a cylinder in front of the camera.
    Geometry,
    /// Too few pixels on the shaft with an estimated depth.
    FewDepths,
    /// The estimated depth on the shaft disagrees with a cylinder (the ratios spread widely).
    Incoherent,
    /// The factor is beyond [`MAX_FACTOR`] either way: the estimator's unit or the configured
    /// diameter is wrong, not worth correcting silently.
    Implausible,
}

impl AnchorReject {
    /// A short reason for logs.
    pub fn reason(self) -> &'static str {
        match self {
            Self::NoInstrument => "no instrument enters the view",
            Self::NotElongated => "the instrument region is not elongated",
            Self::NoStraightShaft => "no straight shaft section with both edges in view",
            Self::Split => "the straight section is split along its length (jaws, not a shaft)",
            Self::Geometry => "the edges do not describe a shaft in front of the camera",
            Self::FewDepths => "too few estimated depths on the shaft",
            Self::Incoherent => "the estimated depth on the shaft disagrees with its shape",
            Self::Implausible => "the factor is over 20 either way (check depth.scale_mm and the diameter)",
        }
    }
}

/// A line in normalised image coordinates: a point on it and a unit direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line2 {
    /// A point of the line.
    pub p: (f64, f64),
    /// Unit direction.
    pub d: (f64, f64),
}

impl Line2 {
    /// Distance of `q` from the line.
    fn distance(&self, q: (f64, f64)) -> f64 {
        ((q.0 - self.p.0) * self.d.1 - (q.1 - self.p.1) * self.d.0).abs()
    }

    /// The total-least-squares line through `pts` (at least two distinct points).
    fn fit(pts: impl Iterator<Item = (f64, f64)> + Clone) -> Option<Self> {
        let (mut n, mut sx, mut sy) = (0.0, 0.0, 0.0);
        for (x, y) in pts.clone() {
            n += 1.0;
            sx += x;
            sy += y;
        }
        if n < 2.0 {
            return None;
        }
        let (mx, my) = (sx / n, sy / n);
        let (mut xx, mut xy, mut yy) = (0.0, 0.0, 0.0);
        for (x, y) in pts {
            let (dx, dy) = (x - mx, y - my);
            xx += dx * dx;
            xy += dx * dy;
            yy += dy * dy;
        }
        if xx + yy <= 0.0 {
            return None;
        }
        let theta = 0.5 * (2.0 * xy).atan2(xx - yy);
        Some(Self { p: (mx, my), d: (theta.cos(), theta.sin()) })
    }
}

/// A cylindrical shaft in the camera frame (millimetres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shaft {
    /// The point of the axis nearest the camera centre.
    pub point: Vector3<f64>,
    /// Unit direction of the axis.
    pub dir: Vector3<f64>,
    /// Radius.
    pub radius_mm: f64,
}

impl Shaft {
    /// The shaft of radius `radius_mm` whose silhouette edges are `a` and `b` (normalised
    /// coordinates), on the side of the ray `(toward.0, toward.1, 1)`.
    pub fn from_edges(a: &Line2, b: &Line2, toward: (f64, f64), radius_mm: f64) -> Option<Self> {
        let plane = |l: &Line2| {
            let p = Vector3::new(l.p.0, l.p.1, 1.0);
            let q = Vector3::new(l.p.0 + l.d.0, l.p.1 + l.d.1, 1.0);
            p.cross(&q).try_normalize(1e-12)
        };
        let (na, nb) = (plane(a)?, plane(b)?);
        let dir = na.cross(&nb).try_normalize(1e-9)?;
        let c = Vector3::new(toward.0, toward.1, 1.0);
        // Each tangent plane's direction across the axis, towards the shaft.
        let across = |n: &Vector3<f64>| {
            let t = n.cross(&dir).try_normalize(1e-12)?;
            Some(if t.dot(&c) < 0.0 { -t } else { t })
        };
        let (ta, tb) = (across(&na)?, across(&nb)?);
        let half = 0.5 * ta.dot(&tb).clamp(-1.0, 1.0).acos();
        if !(1e-4..=1.2).contains(&half) {
            return None;
        }
        let m = (ta + tb).try_normalize(1e-12)?;
        let point = m * (radius_mm / half.sin());
        point.iter().all(|v| v.is_finite()).then_some(Self { point, dir, radius_mm })
    }

    /// Distance from the camera centre to the axis.
    pub fn distance_mm(&self) -> f64 {
        self.point.norm()
    }

    /// Z-depth of the shaft's near surface along the ray `(x, y, 1)`, if the ray meets it in
    /// front of the camera.
    pub fn depth_along(&self, x: f64, y: f64) -> Option<f64> {
        let r = Vector3::new(x, y, 1.0);
        let w0 = -self.point;
        let rp = r - self.dir * r.dot(&self.dir);
        let wp = w0 - self.dir * w0.dot(&self.dir);
        let a = rp.norm_squared();
        let b = 2.0 * rp.dot(&wp);
        let c = wp.norm_squared() - self.radius_mm * self.radius_mm;
        let disc = b * b - 4.0 * a * c;
        if a <= 0.0 || disc < 0.0 {
            return None;
        }
        let s = (-b - disc.sqrt()) / (2.0 * a);
        (s > 0.0 && s.is_finite()).then_some(s)
    }
}

/// One frame's measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnchorMeasurement {
    /// The factor that brings the estimator's depth to millimetres on the shaft.
    pub factor: f64,
    /// The shaft as measured.
    pub shaft: Shaft,
    /// Slices of the straight section.
    pub slices: usize,
    /// RMS distance of the edge points from their lines, pixels.
    pub edge_rms_px: f64,
    /// Shaft pixels whose depth ratio went into the factor.
    pub samples: usize,
    /// Interquartile range of those ratios over their median.
    pub spread: f64,
}

/// Fewest slices of a straight section.
const MIN_SLICES: usize = 12;
/// Fewest pixels of an instrument region, as a fraction of the view's area.
const MIN_REGION: f64 = 0.003;
/// Smallest ratio of the region's long axis to its short one (standard deviations).
const MIN_ELONGATION: f64 = 2.5;
/// Edge points farther than this from their line (pixels) end the straight section.
const EDGE_TOL_PX: f64 = 1.5;
/// Largest RMS of the edge points about their lines, pixels.
const MAX_EDGE_RMS_PX: f64 = 0.6;
/// An edge pixel is the instrument's only if the pixels just outside it lie this far inside the
/// view (the optics' rim is dark and its circle known only to a pixel or two).
const RIM_PX: f64 = 6.0;
/// Darker pixels are not taken for a black shaft (sensor black, the optics' rim).
const DARK_MIN_LUMA: u8 = 6;
/// Largest factor either way (20 or 1/20) that a measurement may give.
pub const MAX_FACTOR: f64 = 20.0;
/// Largest fraction of a shaft section's slices that a gap may split.
const MAX_SPLIT: f64 = 0.2;
/// Fewest shaft pixels with a depth ratio.
const MIN_SAMPLES: usize = 30;
/// Largest interquartile range of the ratios over their median.
const MAX_SPREAD: f64 = 0.25;

/// One slice across the region's long axis: its extreme pixels on both sides.
#[derive(Debug, Clone, Copy)]
struct Slice {
    /// Least and greatest offset across the axis, pixel centres.
    lo: f64,
    hi: f64,
    /// Position along the axis of those two pixels.
    t_lo: f64,
    t_hi: f64,
    used: bool,
}

/// Measures the metric scale of estimated depth on an instrument shaft, with its buffers kept
/// between calls (the tracker calls it once per segment).
#[derive(Debug)]
pub struct AnchorScale {
    radius_mm: f64,
    specular_level: u8,
    mask: Vec<bool>,
    scratch: Vec<bool>,
    label: Vec<u32>,
    stack: Vec<u32>,
    slices: Vec<Slice>,
    ratios: Vec<f64>,
}

/// The view: image size and the field-of-view circle in raw-frame pixels (radius 0: the whole
/// image).
#[derive(Debug, Clone, Copy)]
struct View {
    w: usize,
    h: usize,
    cx: f64,
    cy: f64,
    r: f64,
}

impl View {
    /// True when `(x, y)` lies inside the view by at least `margin` pixels.
    fn inside(&self, x: f64, y: f64, margin: f64) -> bool {
        if x < margin || y < margin || x > self.w as f64 - 1.0 - margin || y > self.h as f64 - 1.0 - margin {
            return false;
        }
        if self.r > 0.0 {
            let (dx, dy) = (x - self.cx, y - self.cy);
            let r = self.r - margin;
            return r > 0.0 && dx * dx + dy * dy <= r * r;
        }
        true
    }
}

impl AnchorScale {
    /// A measurer for a shaft of `diameter_mm`; `specular_level` as `odometry.specular_level`
    /// (the colour segmentation ignores highlights).
    pub fn new(diameter_mm: f64, specular_level: u8) -> Self {
        Self {
            radius_mm: 0.5 * diameter_mm,
            specular_level,
            mask: Vec::new(),
            scratch: Vec::new(),
            label: Vec::new(),
            stack: Vec::new(),
            slices: Vec::new(),
            ratios: Vec::new(),
        }
    }

    /// The factor that brings `depth`'s z-depth (prepared for `frame`) to millimetres, from the
    /// instrument shaft in `frame` seen through `camera`.
    pub fn measure(
        &mut self,
        frame: &Frame,
        camera: &CameraModel,
        depth: &dyn DepthProvider,
    ) -> Result<AnchorMeasurement, AnchorReject> {
        let raw = &frame.raw;
        let crop = frame.crop;
        let view = View {
            w: raw.width() as usize,
            h: raw.height() as usize,
            cx: f64::from(crop.x0) + f64::from(crop.cx),
            cy: f64::from(crop.y0) + f64::from(crop.cy),
            r: f64::from(crop.radius),
        };
        self.build_mask(frame, &view);
        let region = self.largest_entering_region(&view)?;
        let axis = region.axis()?;
        self.trace(&view, &axis, region.label);
        let section = self.straight_section(camera, &axis)?;
        self.check_solid(frame, &view, &axis, region.label)?;
        let toward = camera.undistort(axis.mx, axis.my);
        let shaft =
            Shaft::from_edges(&section.lo, &section.hi, toward, self.radius_mm).ok_or(AnchorReject::Geometry)?;
        self.ratios.clear();
        for s in self.slices.iter().filter(|s| s.used) {
            let width = s.hi - s.lo;
            // Pixels well inside the silhouette, where the surface faces the camera.
            let (a, b) = (s.lo + 0.2 * width + 1.0, s.hi - 0.2 * width - 1.0);
            let t = 0.5 * (s.t_lo + s.t_hi);
            let step = (width / 12.0).max(1.0);
            let mut v = a;
            while v <= b {
                let (x, y) = axis.pixel(t, v);
                let (u, w) = (x.round(), y.round());
                if view.inside(u, w, 1.0) {
                    let (nx, ny) = camera.undistort(u, w);
                    if let (Some(z), Some(e)) = (shaft.depth_along(nx, ny), depth.depth_at(frame, u as f32, w as f32))
                        && e > 0.0
                        && e.is_finite()
                    {
                        self.ratios.push(z / f64::from(e));
                    }
                }
                v += step;
            }
        }
        let n = self.ratios.len();
        if n < MIN_SAMPLES {
            return Err(AnchorReject::FewDepths);
        }
        self.ratios.sort_unstable_by(f64::total_cmp);
        let (q1, med, q3) = (self.ratios[n / 4], self.ratios[n / 2], self.ratios[3 * n / 4]);
        let spread = (q3 - q1) / med;
        if !(med.is_finite() && med > 0.0) {
            return Err(AnchorReject::Geometry);
        }
        if spread > MAX_SPREAD {
            return Err(AnchorReject::Incoherent);
        }
        if !(1.0 / MAX_FACTOR..=MAX_FACTOR).contains(&med) {
            return Err(AnchorReject::Implausible);
        }
        Ok(AnchorMeasurement {
            factor: med,
            shaft,
            slices: section.slices,
            edge_rms_px: section.rms_px,
            samples: n,
            spread,
        })
    }

    /// The instrument mask inside the view: the source's tool mask, else the colour
    /// segmentation.
    fn build_mask(&mut self, frame: &Frame, view: &View) {
        let (w, h) = (view.w, view.h);
        self.mask.clear();
        self.mask.resize(w * h, false);
        let truth = &frame.truth;
        let tool = truth.valid
            && truth.tool_mask.len() == w * h
            && truth.intrinsics.width as usize == w
            && truth.intrinsics.height as usize == h;
        let px = frame.raw.as_bytes();
        for y in 0..h {
            for x in 0..w {
                if !view.inside(x as f64, y as f64, 0.0) {
                    continue;
                }
                let i = y * w + x;
                self.mask[i] = if tool {
                    truth.tool_mask[i] > 127
                } else {
                    let (r, g, b) = (px[3 * i], px[3 * i + 1], px[3 * i + 2]);
                    let y = luma(r, g, b);
                    instrument_like(r, g, b, y, self.specular_level) || dark_grey(r, g, b, y)
                };
            }
        }
        if !tool {
            // An opening (two 3×3 erosions, two dilations) removes the specks of tissue the
            // colours take for an instrument and the thin bridges that join them to it.
            for erode in [true, true, false, false] {
                self.morph(w, h, erode);
            }
        }
    }

    /// One 3×3 erosion (`erode`) or dilation of the mask.
    fn morph(&mut self, w: usize, h: usize, erode: bool) {
        self.scratch.clear();
        self.scratch.extend_from_slice(&self.mask);
        for y in 0..h {
            for x in 0..w {
                let (x0, x1, y0, y1) =
                    (x.saturating_sub(1), (x + 1).min(w - 1), y.saturating_sub(1), (y + 1).min(h - 1));
                let mut all = true;
                let mut any = false;
                for yy in y0..=y1 {
                    for &m in &self.scratch[yy * w + x0..=yy * w + x1] {
                        all &= m;
                        any |= m;
                    }
                }
                self.mask[y * w + x] = if erode { all } else { any };
            }
        }
    }

    /// The largest 4-connected region of the mask that reaches the edge of the view, with its
    /// moments.
    fn largest_entering_region(&mut self, view: &View) -> Result<Region, AnchorReject> {
        let (w, h) = (view.w, view.h);
        self.label.clear();
        self.label.resize(w * h, 0);
        let area = if view.r > 0.0 { std::f64::consts::PI * view.r * view.r } else { (w * h) as f64 };
        let min_px = (MIN_REGION * area).max(50.0);
        let mut best: Option<Region> = None;
        let mut next = 0u32;
        for start in 0..w * h {
            if !self.mask[start] || self.label[start] != 0 {
                continue;
            }
            next += 1;
            let mut reg = Region { label: next, ..Region::default() };
            self.label[start] = next;
            self.stack.clear();
            self.stack.push(start as u32);
            while let Some(i) = self.stack.pop() {
                let i = i as usize;
                let (x, y) = (i % w, i / w);
                reg.add(x as f64, y as f64, !view.inside(x as f64, y as f64, 2.0));
                let mut visit = |j: usize| {
                    if self.mask[j] && self.label[j] == 0 {
                        self.label[j] = next;
                        self.stack.push(j as u32);
                    }
                };
                if x > 0 {
                    visit(i - 1);
                }
                if x + 1 < w {
                    visit(i + 1);
                }
                if y > 0 {
                    visit(i - w);
                }
                if y + 1 < h {
                    visit(i + w);
                }
            }
            if reg.edge > 0.0 && reg.n >= min_px && best.as_ref().is_none_or(|b| reg.n > b.n) {
                best = Some(reg);
            }
        }
        best.ok_or(AnchorReject::NoInstrument)
    }

    /// Each slice's extreme pixels across the axis, for the pixels labelled `label`.
    fn trace(&mut self, view: &View, axis: &Axis, label: u32) {
        let len = (axis.t_max - axis.t_min).ceil() as usize + 1;
        self.slices.clear();
        self.slices.resize(len, Slice { lo: f64::INFINITY, hi: f64::NEG_INFINITY, t_lo: 0.0, t_hi: 0.0, used: false });
        for (i, _) in self.label.iter().enumerate().filter(|&(_, &l)| l == label) {
            let (x, y) = ((i % view.w) as f64, (i / view.w) as f64);
            let (t, v) = axis.coords(x, y);
            let s = &mut self.slices[((t - axis.t_min) as usize).min(len - 1)];
            if v < s.lo {
                (s.lo, s.t_lo) = (v, t);
            }
            if v > s.hi {
                (s.hi, s.t_hi) = (v, t);
            }
        }
        // A side whose pixels just outwards are not well inside the view may end at the view's
        // border (or the dark rim of the optics) rather than the instrument's: the slice is not
        // used.
        for s in &mut self.slices {
            let lo = axis.pixel(s.t_lo, s.lo - 2.0);
            let hi = axis.pixel(s.t_hi, s.hi + 2.0);
            s.used = s.hi > s.lo && view.inside(lo.0, lo.1, RIM_PX) && view.inside(hi.0, hi.1, RIM_PX);
        }
    }

    /// Refuses a section whose slices are split by a gap of two pixels or more that is neither
    /// the region nor a highlight (the colour segmentation leaves those out), in more than
    /// [`MAX_SPLIT`] of its slices: a stapler's jaws are two boxes side by side.
    fn check_solid(&self, frame: &Frame, view: &View, axis: &Axis, label: u32) -> Result<(), AnchorReject> {
        let px = frame.raw.as_bytes();
        let (mut used, mut split) = (0usize, 0usize);
        for s in self.slices.iter().filter(|s| s.used) {
            used += 1;
            let t = 0.5 * (s.t_lo + s.t_hi);
            let mut gap = 0;
            let mut v = s.lo + 1.0;
            while v < s.hi {
                let (x, y) = axis.pixel(t, v);
                let (xi, yi) = (x.round() as usize, y.round() as usize);
                let hole = view.inside(x, y, 0.0) && {
                    let i = yi * view.w + xi;
                    let (r, g, b) = (px[3 * i], px[3 * i + 1], px[3 * i + 2]);
                    self.label[i] != label && luma(r, g, b) < self.specular_level
                };
                gap = if hole { gap + 1 } else { 0 };
                if gap == 2 {
                    split += 1;
                    break;
                }
                v += 1.0;
            }
        }
        if split as f64 > MAX_SPLIT * used as f64 {
            return Err(AnchorReject::Split);
        }
        Ok(())
    }

    /// The edge lines of the straight section that starts where the instrument enters the view
    /// (the slices of greatest `t`); marks its slices `used`.
    fn straight_section(&mut self, camera: &CameraModel, axis: &Axis) -> Result<Section, AnchorReject> {
        // Edge points half a pixel outside the extreme pixel centres, in normalised coordinates.
        let norm = |t: f64, v: f64| {
            let (x, y) = axis.pixel(t, v);
            camera.undistort(x, y)
        };
        // (slice, low edge point, high edge point), from the entry towards the tip.
        type Edges = (usize, (f64, f64), (f64, f64));
        let edges: Vec<Edges> = self
            .slices
            .iter()
            .enumerate()
            .rev()
            .filter(|(_, s)| s.used)
            .map(|(k, s)| (k, norm(s.t_lo, s.lo - 0.5), norm(s.t_hi, s.hi + 0.5)))
            .collect();
        for s in &mut self.slices {
            s.used = false;
        }
        if edges.len() < MIN_SLICES {
            return Err(AnchorReject::NoStraightShaft);
        }
        let tol = EDGE_TOL_PX / camera.fx.max(1.0);
        let fit = |take: &[usize]| -> Option<(Line2, Line2)> {
            let lo = Line2::fit(take.iter().map(|&j| edges[j].1))?;
            let hi = Line2::fit(take.iter().map(|&j| edges[j].2))?;
            Some((lo, hi))
        };
        // Start from the slices nearest the entry, then grow towards the tip while both edges
        // stay on their lines; four misses in a row end the section.
        let first = (edges.len() / 4).clamp(MIN_SLICES.min(edges.len()), 40);
        let mut take: Vec<usize> = (0..first).collect();
        let (mut lo, mut hi) = fit(&take).ok_or(AnchorReject::NoStraightShaft)?;
        // Outliers of the first fit (specks of tissue taken for the instrument) out.
        take.retain(|&j| lo.distance(edges[j].1) <= tol && hi.distance(edges[j].2) <= tol);
        if take.len() < MIN_SLICES * 3 / 4 {
            return Err(AnchorReject::NoStraightShaft);
        }
        (lo, hi) = fit(&take).ok_or(AnchorReject::NoStraightShaft)?;
        let mut misses = 0;
        let mut since_fit = 0;
        for (j, e) in edges.iter().enumerate().skip(first) {
            if lo.distance(e.1) <= tol && hi.distance(e.2) <= tol {
                take.push(j);
                misses = 0;
                since_fit += 1;
                if since_fit == 8 {
                    (lo, hi) = fit(&take).ok_or(AnchorReject::NoStraightShaft)?;
                    since_fit = 0;
                }
            } else {
                misses += 1;
                if misses == 4 {
                    break;
                }
            }
        }
        (lo, hi) = fit(&take).ok_or(AnchorReject::NoStraightShaft)?;
        let sq: f64 = take.iter().map(|&j| lo.distance(edges[j].1).powi(2) + hi.distance(edges[j].2).powi(2)).sum();
        let rms_px = (sq / (2 * take.len()) as f64).sqrt() * camera.fx;
        // At least as long as it is wide: a collar or a jaw's box is shorter, and a short
        // section says little about the edges' directions.
        let width: f64 =
            take.iter().map(|&j| self.slices[edges[j].0]).map(|s| s.hi - s.lo + 1.0).sum::<f64>() / take.len() as f64;
        if take.len() < MIN_SLICES || (take.len() as f64) < width || rms_px > MAX_EDGE_RMS_PX {
            return Err(AnchorReject::NoStraightShaft);
        }
        for &j in &take {
            self.slices[edges[j].0].used = true;
        }
        Ok(Section { lo, hi, slices: take.len(), rms_px })
    }
}

/// Most instrument shafts are black: a pixel too dark for [`instrument_like`] to decide is taken
/// as one when it is grey (saturation below 1/3; tissue in shadow stays red) and not the black
/// outside the optics.
fn dark_grey(r: u8, g: u8, b: u8, y: u8) -> bool {
    let (hi, lo) = (r.max(g).max(b), r.min(g).min(b));
    (DARK_MIN_LUMA..crate::features::INSTRUMENT_MIN_LUMA).contains(&y) && u16::from(hi - lo) * 3 < u16::from(hi)
}

/// The edge lines of a straight shaft section.
#[derive(Debug, Clone, Copy)]
struct Section {
    lo: Line2,
    hi: Line2,
    slices: usize,
    rms_px: f64,
}

/// A region's pixel count and moments, and its pixels at the view's edge.
#[derive(Debug, Clone, Copy, Default)]
struct Region {
    label: u32,
    n: f64,
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
    /// Pixels at the view's edge and the sum of their coordinates.
    edge: f64,
    ex: f64,
    ey: f64,
}

impl Region {
    fn add(&mut self, x: f64, y: f64, at_edge: bool) {
        self.n += 1.0;
        self.sx += x;
        self.sy += y;
        self.sxx += x * x;
        self.sxy += x * y;
        self.syy += y * y;
        if at_edge {
            self.edge += 1.0;
            self.ex += x;
            self.ey += y;
        }
    }

    /// The long axis through the centroid, pointing to where the region enters the view.
    fn axis(&self) -> Result<Axis, AnchorReject> {
        let (mx, my) = (self.sx / self.n, self.sy / self.n);
        let xx = self.sxx / self.n - mx * mx;
        let xy = self.sxy / self.n - mx * my;
        let yy = self.syy / self.n - my * my;
        let mean = 0.5 * (xx + yy);
        let root = (0.25 * (xx - yy).powi(2) + xy * xy).sqrt();
        let (l1, l2) = (mean + root, mean - root);
        if l2 <= 0.0 || l1 < MIN_ELONGATION * MIN_ELONGATION * l2 {
            return Err(AnchorReject::NotElongated);
        }
        let theta = 0.5 * (2.0 * xy).atan2(xx - yy);
        let (mut ux, mut uy) = (theta.cos(), theta.sin());
        let (ex, ey) = (self.ex / self.edge - mx, self.ey / self.edge - my);
        if ex * ux + ey * uy < 0.0 {
            (ux, uy) = (-ux, -uy);
        }
        // The extent along the axis: 3.5 standard deviations covers any bar-like region.
        let half = 3.5 * l1.sqrt();
        Ok(Axis { mx, my, ux, uy, t_min: -half, t_max: half })
    }
}

/// Coordinates along (`t`) and across (`v`) a region's long axis.
#[derive(Debug, Clone, Copy)]
struct Axis {
    mx: f64,
    my: f64,
    ux: f64,
    uy: f64,
    t_min: f64,
    t_max: f64,
}

impl Axis {
    fn coords(&self, x: f64, y: f64) -> (f64, f64) {
        let (dx, dy) = (x - self.mx, y - self.my);
        (dx * self.ux + dy * self.uy, -dx * self.uy + dy * self.ux)
    }

    fn pixel(&self, t: f64, v: f64) -> (f64, f64) {
        (self.mx + t * self.ux - v * self.uy, self.my + t * self.uy + v * self.ux)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A shaft whose axis passes through `p` along `d`.
    fn shaft(p: Vector3<f64>, d: Vector3<f64>, r: f64) -> Shaft {
        let dir = d.normalize();
        // The point of the axis nearest the origin.
        let point = p - dir * p.dot(&dir);
        Shaft { point, dir, radius_mm: r }
    }

    #[test]
    fn depth_along_meets_the_near_surface() {
        // An axis along x at z = 50: the ray through the centre meets the surface at 50 - r.
        let s = shaft(Vector3::new(0.0, 0.0, 50.0), Vector3::x(), 5.0);
        let z = s.depth_along(0.0, 0.0).expect("hit");
        assert!((z - 45.0).abs() < 1e-9, "{z}");
        // A ray well above the shaft misses it.
        assert_eq!(s.depth_along(0.0, 0.5), None);
        // Behind the camera: no hit.
        let behind = shaft(Vector3::new(0.0, 0.0, -50.0), Vector3::x(), 5.0);
        assert_eq!(behind.depth_along(0.0, 0.0), None);
    }

    #[test]
    fn the_silhouette_edges_give_the_axis_back() {
        for (p, d, r) in [
            (Vector3::new(3.0, -2.0, 60.0), Vector3::new(1.0, 0.3, 0.0), 5.0),
            (Vector3::new(-4.0, 6.0, 40.0), Vector3::new(0.6, -1.0, 0.5), 2.5),
            (Vector3::new(10.0, 4.0, 120.0), Vector3::new(1.0, 1.0, -0.8), 6.0),
        ] {
            let truth = shaft(p, d, r);
            // The silhouette edges: rays whose depth_along has a tangent root, found by
            // bisection across the axis's image at two places along it.
            let dist = truth.distance_mm();
            let half = (r / dist).asin();
            // The tangent planes' directions: rotate the direction to the axis by ±half about
            // the axis.
            let m = truth.point.normalize();
            let rot = |a: f64| nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(truth.dir), a) * m;
            let line = |t: Vector3<f64>| {
                // Points of the tangent plane's trace: t + k·dir, projected.
                let a = t * 100.0;
                let b = t * 100.0 + truth.dir * 20.0;
                let (pa, pb) = ((a.x / a.z, a.y / a.z), (b.x / b.z, b.y / b.z));
                let (dx, dy) = (pb.0 - pa.0, pb.1 - pa.1);
                let n = dx.hypot(dy);
                Line2 { p: pa, d: (dx / n, dy / n) }
            };
            let (la, lb) = (line(rot(half)), line(rot(-half)));
            let c = truth.point;
            let got = Shaft::from_edges(&la, &lb, (c.x / c.z, c.y / c.z), r).expect("shaft");
            assert!((got.distance_mm() - dist).abs() < 1e-6 * dist, "{} against {dist}", got.distance_mm());
            assert!(got.dir.dot(&truth.dir).abs() > 1.0 - 1e-9, "{:?} against {:?}", got.dir, truth.dir);
            assert!((got.point - truth.point).norm() < 1e-6 * dist, "{:?} against {:?}", got.point, truth.point);
        }
    }

    #[test]
    fn parallel_or_degenerate_edges_are_refused() {
        let l = Line2 { p: (0.0, 0.0), d: (1.0, 0.0) };
        assert_eq!(Shaft::from_edges(&l, &l, (0.0, 0.0), 5.0), None);
    }
}
