//! Direct image alignment: a frame's pose against its keyframe refined on the brightness of
//! every textured pixel, not only on the matched keypoints.
//!
//! Tissue seen through an endoscope has little texture that a corner detector can match again a
//! few frames later: on the sinus video of `docs/depth-model.md` about twenty SIFT or ORB
//! matches survive between frames three apart, and the rotation they give is off the
//! structure-from-motion's by several times the rotation itself. The brightness of the whole
//! image constrains the pose far better. This module minimises, over the pose and an affine
//! change of brightness (the light moves with the camera and the preprocessing normalises each
//! frame's gain), the robust photometric error between the keyframe's textured pixels, lifted
//! to 3D with the keyframe's depth, and the current frame where the pose puts them:
//!
//! `r = I_cur(π(T · X_kf)) − (a · I_kf + b)`
//!
//! by Gauss–Newton with Levenberg–Marquardt damping on an image pyramid, coarse to fine, from
//! the feature tracker's pose. Pixels are the strongest-gradient one of each small block of the
//! keyframe, inside the field of view and away from specular highlights (which move with the
//! light, not with the tissue); a sample landing on a highlight or outside the current frame's
//! field of view is left out. Weights are Huber's at 1.5 times the residuals' robust standard
//! deviation, so instruments and other moving things count little. The result is kept only when
//! it lowers the error of the starting pose on the finest level with enough pixels.
//!
//! The value compared is not the grey value itself but its ratio to the mean of the usable
//! pixels around it, over a window a tenth of the level's width across
//! ([`DirectParams::normalise_radius`]). The light sits at the scope's tip: a surface point's
//! brightness falls with the square of its distance and with the beam's angle, both of which
//! change as the camera moves, while over a small window that change is nearly a common factor.
//! On the simulator with its exact depth the median error is the same either way, but the grey
//! values' worst frames are off ten times more (p99 2.3° against 0.18°, `benches/direct.rs`); pixels
//! whose window the image's edge cuts are left out, since the window would be a different patch
//! of tissue in another frame.
//!
//! Every buffer is allocated in [`DirectAligner::new`].

use crate::depth::DepthProvider;
use crate::shading::DARK_LUMA;
use endo_core::camera::CameraModel;
use endo_core::frame::{CropInfo, Frame};
use nalgebra::{Isometry3, Point3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3};

/// Most pyramid levels.
pub const MAX_LEVELS: usize = 4;
/// The coarsest level is at least this wide.
const MIN_LEVEL_WIDTH: usize = 40;
/// The local means are computed on the coarsest level at least this wide (on the simulator a
/// map 80 pixels wide doubled the network's trajectory error on two of four profiles).
const MEAN_LEVEL_WIDTH: usize = 160;

/// Settings of the alignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DirectParams {
    /// Luminance at or above which a pixel is a specular highlight.
    pub specular_level: u8,
    /// The finest level is the frame box-filtered by the smallest power of two that makes it at
    /// most this wide.
    pub max_width: u32,
    /// Smallest gradient of a keyframe pixel's compared value, per pixel of its level (grey
    /// levels, or per cent of the local mean with `normalise_radius`).
    pub min_gradient: f32,
    /// Compare each pixel over the mean of its neighbours within this fraction of its level's
    /// width (0: the grey value itself).
    pub normalise_radius: f32,
    /// Keyframe pixels per level, at most.
    pub max_points: usize,
    /// Gauss–Newton iterations per level, at most.
    pub iterations: u32,
    /// Fewest pixels on the finest level for a result.
    pub min_points: usize,
}

impl Default for DirectParams {
    fn default() -> Self {
        Self {
            specular_level: 235,
            max_width: 480,
            min_gradient: 2.0,
            normalise_radius: 0.1,
            max_points: 2048,
            iterations: 12,
            min_points: 150,
        }
    }
}

/// The outcome of one alignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DirectResult {
    /// Maps keyframe camera coordinates to current ones.
    pub cur_from_ref: Isometry3<f64>,
    /// Keyframe pixels that landed inside the current frame on the finest level.
    pub points: usize,
    /// Mean robust cost on the finest level at the starting pose and at the result (the same
    /// brightness change and noise level for both).
    pub cost_start: f64,
    /// See `cost_start`.
    pub cost_end: f64,
    /// Gain and offset of the brightness, `I_cur ≈ gain · I_kf + offset`.
    pub gain: f64,
    /// See `gain`.
    pub offset: f64,
}

/// One level of a pyramid: grey values and where they cannot be used.
#[derive(Debug)]
struct Level {
    w: usize,
    h: usize,
    /// Full-resolution pixels per pixel of this level.
    step: f64,
    grey: Vec<f32>,
    /// Highlight, dark border or outside the field of view.
    bad: Vec<bool>,
    /// What is compared: `grey` over its local mean (× 100), or `grey` itself.
    val: Vec<f32>,
    /// Per pixel, what alignment samples, packed so that a bilinear sample reads two runs of
    /// 32 bytes: `val`, its central differences along x and y (0 on the border), and 1 where
    /// the pixel is `bad` (0 elsewhere).
    packed: Vec<[f32; 4]>,
    /// Scratch: integral images of the usable grey values and of their count.
    sum: Vec<f64>,
    count: Vec<u32>,
    /// Scratch: where each column falls on the map of local means.
    cols: Vec<(usize, usize, f32)>,
}

impl Level {
    /// Buffers for a level of up to `w × h` pixels.
    fn with_capacity(w: usize, h: usize) -> Self {
        let px = w * h;
        let integral = (w + 1) * (h + 1);
        Self {
            w: 0,
            h: 0,
            step: 1.0,
            grey: Vec::with_capacity(px),
            bad: Vec::with_capacity(px),
            val: Vec::with_capacity(px),
            packed: Vec::with_capacity(px),
            sum: Vec::with_capacity(integral),
            count: Vec::with_capacity(integral),
            cols: Vec::with_capacity(w),
        }
    }

    /// The mean of the usable grey values within `radius` of each pixel (0 where there are
    /// none), written into `mean`.
    fn local_mean(&mut self, radius: usize, mean: &mut Vec<f32>) {
        let (w, h) = (self.w, self.h);
        let iw = w + 1;
        self.sum.clear();
        self.sum.resize(iw * (h + 1), 0.0);
        self.count.clear();
        self.count.resize(iw * (h + 1), 0);
        for y in 0..h {
            let (mut rs, mut rc) = (0.0, 0u32);
            for x in 0..w {
                let k = y * w + x;
                if !self.bad[k] {
                    rs += f64::from(self.grey[k]);
                    rc += 1;
                }
                self.sum[(y + 1) * iw + x + 1] = self.sum[y * iw + x + 1] + rs;
                self.count[(y + 1) * iw + x + 1] = self.count[y * iw + x + 1] + rc;
            }
        }
        mean.clear();
        for y in 0..h {
            let (y0, y1) = (y.saturating_sub(radius) * iw, (y + radius + 1).min(h) * iw);
            for x in 0..w {
                let (x0, x1) = (x.saturating_sub(radius), (x + radius + 1).min(w));
                let s = self.sum[y1 + x1] - self.sum[y0 + x1] - self.sum[y1 + x0] + self.sum[y0 + x0];
                let c = self.count[y1 + x1] + self.count[y0 + x0] - self.count[y0 + x1] - self.count[y1 + x0];
                mean.push(if c > 0 { (s / f64::from(c)) as f32 } else { 0.0 });
            }
        }
    }

    /// Fills `val` and its gradients: each pixel over the local mean `mean` (a map of
    /// `mw × mh` pixels, `mstep` full-resolution pixels each, sampled bilinearly), or `grey`
    /// itself without a map. Pixels within `edge` of the image's edge are marked unusable.
    fn values(&mut self, mean: Option<(&[f32], usize, usize, f64)>, edge: usize) {
        let (w, h) = (self.w, self.h);
        self.val.clear();
        match mean {
            None => self.val.extend_from_slice(&self.grey),
            Some((m, mw, mh, mstep)) => {
                // Where each column and row falls on the map: two indices and a weight.
                let ratio = self.step / mstep;
                let at = |i: usize, n: usize| {
                    let c = ((i as f64 + 0.5) * ratio - 0.5).clamp(0.0, (n - 1) as f64);
                    let i0 = c.floor() as usize;
                    (i0, (i0 + 1).min(n - 1), (c - i0 as f64) as f32)
                };
                self.cols.clear();
                self.cols.extend((0..w).map(|x| at(x, mw)));
                self.val.resize(w * h, 0.0);
                let rows =
                    self.val.chunks_exact_mut(w).zip(self.grey.chunks_exact(w).zip(self.bad.chunks_exact_mut(w)));
                for (y, (val, (grey, bad))) in rows.enumerate() {
                    let (my0, my1, fy) = at(y, mh);
                    let (r0, r1) = (&m[my0 * mw..(my0 + 1) * mw], &m[my1 * mw..(my1 + 1) * mw]);
                    for ((&(mx0, mx1, fx), v), (&g, b)) in
                        self.cols.iter().zip(val).zip(grey.iter().zip(bad.iter_mut()))
                    {
                        let (a, b2, c, d) = (r0[mx0], r0[mx1], r1[mx0], r1[mx1]);
                        let top = a + fx * (b2 - a);
                        let local = top + fy * (c + fx * (d - c) - top);
                        if a <= 1.0 || b2 <= 1.0 || c <= 1.0 || d <= 1.0 {
                            *b = true;
                            *v = 0.0;
                        } else {
                            *v = 100.0 * g / local;
                        }
                    }
                }
            }
        }
        if edge > 0 {
            // A window cut by the image's edge is not the same patch of tissue in another frame:
            // the first and last `edge` rows, and the first and last `edge` pixels of the others.
            for (y, row) in self.bad.chunks_exact_mut(w).enumerate() {
                if y < edge || y + edge >= h {
                    row.fill(true);
                } else {
                    let e = edge.min(w);
                    row[..e].fill(true);
                    row[w - e..].fill(true);
                }
            }
        }
        // One pass row by row on slices, so the loops carry no bounds checks; the border rows
        // and columns have no gradient.
        self.packed.clear();
        self.packed.resize(w * h, [0.0; 4]);
        let flag = |b: bool| f32::from(u8::from(b));
        for y in 0..h {
            let (val, bad) = (&self.val[y * w..(y + 1) * w], &self.bad[y * w..(y + 1) * w]);
            let out = &mut self.packed[y * w..(y + 1) * w];
            if y == 0 || y == h - 1 {
                for ((o, &v), &b) in out.iter_mut().zip(val).zip(bad) {
                    *o = [v, 0.0, 0.0, flag(b)];
                }
                continue;
            }
            let (up, down) = (&self.val[(y - 1) * w..y * w], &self.val[(y + 1) * w..(y + 2) * w]);
            out[0] = [val[0], 0.0, 0.0, flag(bad[0])];
            out[w - 1] = [val[w - 1], 0.0, 0.0, flag(bad[w - 1])];
            let inner = out[1..w - 1].iter_mut().zip(val.windows(3)).zip(&bad[1..w - 1]);
            for (((o, m), &b), (&u, &d)) in inner.zip(up[1..w - 1].iter().zip(&down[1..w - 1])) {
                *o = [m[1], 0.5 * (m[2] - m[0]), 0.5 * (d - u), flag(b)];
            }
        }
    }

    /// Bilinear grey value and gradient (central differences) at `(x, y)`, `None` when any of
    /// the four pixels is unusable or the point is too near the edge for the gradient.
    fn sample(&self, x: f64, y: f64) -> Option<(f64, f64, f64)> {
        if !(x >= 1.0 && y >= 1.0 && x < (self.w - 2) as f64 && y < (self.h - 2) as f64) {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let (k, w) = (y0 * self.w + x0, self.w);
        let (a, b, c, d) = (self.packed[k], self.packed[k + 1], self.packed[k + w], self.packed[k + w + 1]);
        if a[3] + b[3] + c[3] + d[3] != 0.0 {
            return None;
        }
        let bil = |i: usize| {
            let (a, b, c, d) = (f64::from(a[i]), f64::from(b[i]), f64::from(c[i]), f64::from(d[i]));
            (1.0 - fy) * ((1.0 - fx) * a + fx * b) + fy * ((1.0 - fx) * c + fx * d)
        };
        Some((bil(0), bil(1), bil(2)))
    }
}

/// A frame's pyramid with its offset in the raw frame.
#[derive(Debug)]
struct Pyramid {
    levels: Vec<Level>,
    n: usize,
    /// Local means for [`DirectParams::normalise_radius`], on one level.
    mean: Vec<f32>,
    x0: f64,
    y0: f64,
}

impl Pyramid {
    /// Buffers for frames up to `max_w × max_h`: the finest level is at most `max_width` wide
    /// (a narrower frame is filtered less, so its level may be as tall as the frame).
    fn with_capacity(max_w: u32, max_h: u32, max_width: u32) -> Self {
        let (w0, h0) = (max_w.min(max_width.max(1)) as usize, max_h as usize);
        let levels = (0..MAX_LEVELS).map(|i| Level::with_capacity((w0 >> i) + 1, (h0 >> i) + 1)).collect();
        Self { levels, n: 0, mean: Vec::with_capacity(((w0 + 1) * (h0 + 1)).max(1)), x0: 0.0, y0: 0.0 }
    }

    /// Box-filters the preprocessed frame's luminance (`w × h`, each pixel `base` preprocessed
    /// pixels across) by `f0`, then by 2 per further level.
    fn build(&mut self, gray: &[u8], w: usize, h: usize, base: usize, crop: &CropInfo, p: &DirectParams) {
        self.n = 0;
        (self.x0, self.y0) = (f64::from(crop.x0), f64::from(crop.y0));
        if w == 0 || h == 0 || gray.len() < w * h {
            return;
        }
        let mut f0 = 1usize;
        while w / f0 > p.max_width.max(1) as usize {
            f0 *= 2;
        }
        let (lw, lh) = (w / f0, h / f0);
        if lw < 4 || lh < 4 {
            return;
        }
        let l0 = &mut self.levels[0];
        let base = base.max(1);
        (l0.w, l0.h, l0.step) = (lw, lh, (f0 * base) as f64);
        l0.grey.clear();
        l0.bad.clear();
        l0.grey.resize(lw * lh, 0.0);
        l0.bad.resize(lw * lh, false);
        let (spec, dark) = (p.specular_level, DARK_LUMA.min(255) as u8);
        for y in 0..lh * f0 {
            let row = &gray[y * w..y * w + lw * f0];
            let out = (y / f0) * lw;
            let (grey, bad) = (&mut l0.grey[out..out + lw], &mut l0.bad[out..out + lw]);
            let unusable = |v: u8| v >= spec || v < dark;
            if f0 == 2 {
                // The usual case (640 pixels across, levels up to 480): pairs, without an inner loop.
                for ((g, b), pair) in grey.iter_mut().zip(bad.iter_mut()).zip(row.chunks_exact(2)) {
                    *g += (u32::from(pair[0]) + u32::from(pair[1])) as f32;
                    *b |= unusable(pair[0]) | unusable(pair[1]);
                }
                continue;
            }
            for ((g, b), block) in grey.iter_mut().zip(bad.iter_mut()).zip(row.chunks_exact(f0)) {
                let (mut sum, mut any) = (0u32, false);
                for &v in block {
                    sum += u32::from(v);
                    any |= unusable(v);
                }
                *g += sum as f32;
                *b |= any;
            }
        }
        let norm = 1.0 / (f0 * f0) as f32;
        l0.grey.iter_mut().for_each(|g| *g *= norm);
        if crop.radius > 0.0 {
            // Outside the optics' circle, less a margin: compared squared, no root per pixel.
            let px = (f0 * base) as f32;
            let limit = crop.radius - 1.5 * px;
            let limit2 = if limit > 0.0 { limit * limit } else { -1.0 };
            for (ly, row) in l0.bad.chunks_exact_mut(lw).enumerate() {
                let dy = (ly as f32 + 0.5) * px - crop.cy;
                for (lx, b) in row.iter_mut().enumerate() {
                    let dx = (lx as f32 + 0.5) * px - crop.cx;
                    *b |= dx * dx + dy * dy > limit2;
                }
            }
        }
        self.n = 1;
        while self.n < MAX_LEVELS {
            let (prev, rest) = self.levels.split_at_mut(self.n);
            let a = &prev[self.n - 1];
            let (nw, nh) = (a.w / 2, a.h / 2);
            if nw < MIN_LEVEL_WIDTH || nh < 4 {
                break;
            }
            let b = &mut rest[0];
            (b.w, b.h, b.step) = (nw, nh, a.step * 2.0);
            b.grey.clear();
            b.bad.clear();
            b.grey.resize(nw * nh, 0.0);
            b.bad.resize(nw * nh, false);
            for (y, (grey, bad)) in b.grey.chunks_exact_mut(nw).zip(b.bad.chunks_exact_mut(nw)).enumerate() {
                let (g0, g1) = (&a.grey[2 * y * a.w..][..2 * nw], &a.grey[(2 * y + 1) * a.w..][..2 * nw]);
                let (b0, b1) = (&a.bad[2 * y * a.w..][..2 * nw], &a.bad[(2 * y + 1) * a.w..][..2 * nw]);
                for (x, (g, bd)) in grey.iter_mut().zip(bad.iter_mut()).enumerate() {
                    let i = 2 * x;
                    *g = 0.25 * (g0[i] + g0[i + 1] + g1[i] + g1[i + 1]);
                    *bd = b0[i] || b0[i + 1] || b1[i] || b1[i + 1];
                }
            }
            self.n += 1;
        }
        if p.normalise_radius > 0.0 {
            // The window is the same fraction of the view on every level, so one map of local
            // means serves them all: it is computed on the coarsest level at least
            // MEAN_LEVEL_WIDTH wide, where it costs little.
            let m = (0..self.n).rev().find(|&i| self.levels[i].w >= MEAN_LEVEL_WIDTH).unwrap_or(0);
            let lm = &mut self.levels[m];
            lm.local_mean((p.normalise_radius * lm.w as f32).ceil().max(1.0) as usize, &mut self.mean);
            let (mw, mh, mstep) = (lm.w, lm.h, lm.step);
            for l in &mut self.levels[..self.n] {
                let edge = (p.normalise_radius * l.w as f32).ceil() as usize;
                l.values(Some((&self.mean, mw, mh, mstep)), edge);
            }
        } else {
            for l in &mut self.levels[..self.n] {
                l.values(None, 0);
            }
        }
    }
}

/// A keyframe pixel lifted to 3D.
#[derive(Debug, Clone, Copy)]
struct RefPoint {
    x: Point3<f64>,
    grey: f64,
}

/// Direct alignment of frames against a keyframe, with preallocated pyramids.
#[derive(Debug)]
pub struct DirectAligner {
    params: DirectParams,
    cur: Pyramid,
    kf: Pyramid,
    /// The keyframe's points, level by level (`starts[l]..starts[l + 1]`).
    points: Vec<RefPoint>,
    starts: [usize; MAX_LEVELS + 1],
    has_reference: bool,
    /// The median depth of the keyframe's points, in their units: a step of the translation
    /// is small or not against it (the depth's scale may be anything).
    median_z: f64,
    residuals: Vec<f64>,
    /// The last evaluation's samples in the keyframe points' order: the signed residual and,
    /// when asked for, its Jacobian row.
    terms: Vec<Term>,
}

/// One sample of an evaluation: residual and Jacobian row (rotation, translation, gain, offset).
#[derive(Debug, Clone, Copy)]
struct Term {
    r: f64,
    j: [f64; 8],
}

/// The mean of Huber's cost at 1.5 `sigma` over absolute residuals.
fn huber_mean(abs: &[f64], sigma: f64) -> f64 {
    let k = 1.5 * sigma;
    let sum: f64 = abs.iter().map(|&r| if r <= k { 0.5 * r * r } else { k * (r - 0.5 * k) }).sum();
    if abs.is_empty() { f64::INFINITY } else { sum / abs.len() as f64 }
}

/// 8 parameters: rotation, translation, brightness gain and offset.
type Mat8 = SMatrix<f64, 8, 8>;
type Vec8 = SVector<f64, 8>;

impl DirectAligner {
    /// An aligner for preprocessed frames up to `max_w × max_h`.
    pub fn new(params: DirectParams, max_w: u32, max_h: u32) -> Self {
        let n = params.max_points.max(1) * MAX_LEVELS;
        Self {
            params,
            cur: Pyramid::with_capacity(max_w, max_h, params.max_width),
            kf: Pyramid::with_capacity(max_w, max_h, params.max_width),
            points: Vec::with_capacity(n),
            starts: [0; MAX_LEVELS + 1],
            has_reference: false,
            median_z: f64::NAN,
            residuals: Vec::with_capacity(n),
            terms: Vec::with_capacity(params.max_points.max(1)),
        }
    }

    /// Builds the pyramid of a frame from the luminance of its preprocessed image (`gray`,
    /// `width × height`, as the keypoint detector computed it, each pixel `step` preprocessed
    /// pixels across: 1, or the detector's reduction factor) and its crop: the current frame
    /// of the next [`align`](Self::align) or [`keep_as_reference`](Self::keep_as_reference).
    pub fn build(&mut self, gray: &[u8], width: u32, height: u32, step: u32, crop: &CropInfo) {
        self.cur.build(gray, width as usize, height as usize, step as usize, crop, &self.params);
    }

    /// Makes the current frame (the last [`build`](Self::build)) the keyframe: its textured
    /// pixels lifted to 3D with `depth` (prepared for `frame`), times `scale`.
    pub fn keep_as_reference(&mut self, frame: &Frame, depth: &dyn DepthProvider, cam: &CameraModel, scale: f64) {
        std::mem::swap(&mut self.cur, &mut self.kf);
        self.points.clear();
        self.starts = [0; MAX_LEVELS + 1];
        let p = self.params;
        for li in 0..self.kf.n {
            let l = &self.kf.levels[li];
            let block = ((l.w * l.h) as f64 / p.max_points.max(1) as f64).sqrt().ceil().max(1.0) as usize;
            let g2min = f64::from(p.min_gradient) * f64::from(p.min_gradient);
            for by in (1..l.h - 1).step_by(block) {
                for bx in (1..l.w - 1).step_by(block) {
                    let mut best: Option<(f64, usize, usize)> = None;
                    for y in by..(by + block).min(l.h - 1) {
                        for x in bx..(bx + block).min(l.w - 1) {
                            let k = y * l.w + x;
                            if l.bad[k] || l.bad[k - 1] || l.bad[k + 1] || l.bad[k - l.w] || l.bad[k + l.w] {
                                continue;
                            }
                            let (gx, gy) = (f64::from(l.packed[k][1]), f64::from(l.packed[k][2]));
                            let g2 = gx * gx + gy * gy;
                            if g2 >= g2min && best.is_none_or(|b| g2 > b.0) {
                                best = Some((g2, x, y));
                            }
                        }
                    }
                    let Some((_, x, y)) = best else { continue };
                    if self.points.len() - self.starts[li] >= p.max_points {
                        continue;
                    }
                    let u = (x as f64 + 0.5) * l.step - 0.5 + self.kf.x0;
                    let v = (y as f64 + 0.5) * l.step - 0.5 + self.kf.y0;
                    let Some(z) = depth.depth_at(frame, u as f32, v as f32) else { continue };
                    let z = f64::from(z) * scale;
                    if !(z.is_finite() && z > 0.0) {
                        continue;
                    }
                    let (rx, ry) = cam.undistort(u, v);
                    self.points
                        .push(RefPoint { x: Point3::new(rx * z, ry * z, z), grey: f64::from(l.val[y * l.w + x]) });
                }
            }
            self.starts[li + 1] = self.points.len();
        }
        for li in self.kf.n..MAX_LEVELS {
            self.starts[li + 1] = self.points.len();
        }
        self.residuals.clear();
        self.residuals.extend(self.points.iter().map(|p| p.x.z));
        self.median_z = if self.residuals.is_empty() {
            f64::NAN
        } else {
            let mid = self.residuals.len() / 2;
            *self.residuals.select_nth_unstable_by(mid, f64::total_cmp).1
        };
        self.has_reference = self.kf.n > 0;
    }

    /// True once a keyframe was kept.
    pub fn has_reference(&self) -> bool {
        self.has_reference
    }

    /// Keyframe pixels on each level, finest first.
    pub fn reference_points(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.kf.n).map(|l| self.starts[l + 1] - self.starts[l])
    }

    /// Samples level `li` at `t`, `(a, b)`: the residuals into `terms` (with their Jacobian rows
    /// when `jacobian`) and their absolute values into `residuals`. Returns the count of samples
    /// and the residuals' robust standard deviation, `None` without a sample. One pass over the
    /// keyframe's points serves both the noise level and the normal equations weighted by it
    /// ([`Self::accumulate`]).
    fn evaluate(
        &mut self,
        li: usize,
        cam: &CameraModel,
        t: &Isometry3<f64>,
        a: f64,
        b: f64,
        jacobian: bool,
    ) -> (usize, Option<f64>) {
        let l = &self.cur.levels[li];
        let (fx, fy) = (cam.fx / l.step, cam.fy / l.step);
        let pts = &self.points[self.starts[li]..self.starts[li + 1]];
        self.residuals.clear();
        self.terms.clear();
        for p in pts {
            let y = t * p.x;
            if !(y.z > 1e-3) {
                continue;
            }
            let (xn, yn) = (y.x / y.z, y.y / y.z);
            let px = cam.project_normalised(xn, yn);
            let lu = (px.x - self.cur.x0 + 0.5) / l.step - 0.5;
            let lv = (px.y - self.cur.y0 + 0.5) / l.step - 0.5;
            let Some((value, gx, gy)) = l.sample(lu, lv) else { continue };
            let r = value - (a * p.grey + b);
            self.residuals.push(r.abs());
            let j = if jacobian {
                let iz = 1.0 / y.z;
                let d = Vector3::new(gx * fx * iz, gy * fy * iz, -(gx * fx * xn + gy * fy * yn) * iz);
                let jw = y.coords.cross(&d);
                [jw.x, jw.y, jw.z, d.x, d.y, d.z, -p.grey, -1.0]
            } else {
                [0.0; 8]
            };
            self.terms.push(Term { r, j });
        }
        let n = self.terms.len();
        if n == 0 {
            return (0, None);
        }
        let mid = n / 2;
        let med = *self.residuals.select_nth_unstable_by(mid, f64::total_cmp).1;
        (n, Some((1.4826 * med).max(0.5)))
    }

    /// The mean of Huber's cost at 1.5 `sigma` over the last evaluation's samples, in their
    /// order (infinite without one); accumulates the normal equations with Huber's weights when
    /// `system` is given (the evaluation must have computed the Jacobian rows).
    fn accumulate(&self, sigma: f64, mut system: Option<(&mut Mat8, &mut Vec8)>) -> f64 {
        let k = 1.5 * sigma;
        let mut cost = 0.0;
        for term in &self.terms {
            let (r, ar) = (term.r, term.r.abs());
            let (rho, w) = if ar <= k { (0.5 * r * r, 1.0) } else { (k * (ar - 0.5 * k), k / ar) };
            cost += rho;
            if let Some((h, g)) = system.as_mut() {
                let j = Vec8::from_column_slice(&term.j);
                h.ger(w, &j, &j, 1.0);
                g.axpy(w * r, &j, 1.0);
            }
        }
        if self.terms.is_empty() { f64::INFINITY } else { cost / self.terms.len() as f64 }
    }

    /// Refines `cur_from_ref` (keyframe camera coordinates to current ones) against the keyframe
    /// on the current frame's pyramid, coarse to fine. `None` without a keyframe, when too few
    /// pixels land in the current frame on the finest level, or when the result does not lower
    /// the error of the start there.
    pub fn align(&mut self, cam: &CameraModel, cur_from_ref: &Isometry3<f64>) -> Option<DirectResult> {
        if !self.has_reference || self.cur.n == 0 || self.starts[1] - self.starts[0] < 8 {
            return None;
        }
        let levels = self.cur.n.min(self.kf.n);
        let (mut t, mut a, mut b) = (*cur_from_ref, 1.0, 0.0);
        for li in (0..levels).rev() {
            if self.starts[li + 1] - self.starts[li] >= 8 {
                (t, a, b) = self.level(li, cam, t, a, b);
            }
        }
        t.rotation.renormalize();
        let (n, sigma) = self.evaluate(0, cam, &t, a, b, false);
        let sigma = sigma.unwrap_or(1.0);
        let cost_end = self.accumulate(sigma, None);
        self.evaluate(0, cam, cur_from_ref, a, b, false);
        let cost_start = self.accumulate(sigma, None);
        let need = self.params.min_points.min((self.starts[1] - self.starts[0]) / 3).max(8);
        if n < need || !cost_end.is_finite() || cost_end > cost_start {
            return None;
        }
        Some(DirectResult { cur_from_ref: t, points: n, cost_start, cost_end, gain: a, offset: b })
    }

    /// Gauss–Newton with damping on one level.
    fn level(
        &mut self,
        li: usize,
        cam: &CameraModel,
        t0: Isometry3<f64>,
        a0: f64,
        b0: f64,
    ) -> (Isometry3<f64>, f64, f64) {
        let (mut t, mut a, mut b) = (t0, a0, b0);
        let mut lambda = 1e-4;
        let (mut n, sigma0) = self.evaluate(li, cam, &t, a, b, true);
        let mut sigma = sigma0.unwrap_or(1.0);
        let (mut h, mut g) = (Mat8::zeros(), Vec8::zeros());
        let mut cost = self.accumulate(sigma, Some((&mut h, &mut g)));
        for _ in 0..self.params.iterations {
            if n < 8 {
                break;
            }
            let mut accepted = false;
            let mut converged = false;
            for _ in 0..4 {
                let mut hd = h;
                for i in 0..8 {
                    hd[(i, i)] *= 1.0 + lambda;
                    hd[(i, i)] += 1e-9;
                }
                let Some(step) = hd.cholesky().map(|c| -c.solve(&g)) else { break };
                if !step.iter().all(|v| v.is_finite()) {
                    break;
                }
                let w = Vector3::new(step[0], step[1], step[2]);
                let dt = Isometry3::from_parts(
                    Translation3::new(step[3], step[4], step[5]),
                    UnitQuaternion::from_scaled_axis(w),
                );
                let (t2, a2, b2) = (dt * t, a + step[6], b + step[7]);
                // The trial's normal equations are the next step's when it is taken (their
                // weights use the noise level of the last pose, a step behind).
                let (mut h2, mut g2) = (Mat8::zeros(), Vec8::zeros());
                let (n2, s2) = self.evaluate(li, cam, &t2, a2, b2, true);
                let c2 = self.accumulate(sigma, Some((&mut h2, &mut g2)));
                let s2 = s2.unwrap_or(sigma);
                if n2 >= n / 2 && c2 <= cost {
                    // Steps below a hundredth of a degree and 1/6000 of the keyframe's median
                    // depth (10 µm at 60 mm) end the level: under a tenth of a pixel at 640
                    // pixels across, whatever the depth's scale.
                    converged =
                        w.norm() < 1e-2_f64.to_radians() && step.fixed_rows::<3>(3).norm() < self.median_z / 6000.0;
                    // The noise level follows the residuals; the cost the next step must beat
                    // is this pose's at the new level (from the residuals just computed).
                    sigma = s2;
                    (t, a, b, h, g, n) = (t2, a2, b2, h2, g2, n2);
                    cost = huber_mean(&self.residuals, sigma);
                    lambda = (lambda * 0.3).max(1e-7);
                    accepted = true;
                    break;
                }
                lambda *= 10.0;
            }
            if !accepted || converged {
                break;
            }
        }
        (t, a, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth::DepthError;
    use nalgebra::Vector3;

    const W: u32 = 320;
    const H: u32 = 240;

    fn cam() -> CameraModel {
        CameraModel { fx: 300.0, fy: 300.0, cx: 159.5, cy: 119.5, distortion: [0.0; 5] }
    }

    /// The world plane `Z = 60 + 0.2 X` (mm) with a smooth texture; the reference camera is
    /// the world frame.
    fn plane_hit(world_from_cam: &Isometry3<f64>, x: f64, y: f64) -> Point3<f64> {
        let c = world_from_cam.translation.vector;
        let d = world_from_cam.rotation * Vector3::new(x, y, 1.0);
        let s = (60.0 + 0.2 * c.x - c.z) / (d.z - 0.2 * d.x);
        Point3::from(c + s * d)
    }

    fn texture(p: &Point3<f64>) -> f64 {
        110.0 + 40.0 * (p.x / 3.0).sin() + 30.0 * (p.y / 2.3).cos() + 20.0 * ((p.x + p.y) / 1.7).sin()
    }

    /// How a test frame is lit.
    #[derive(Clone, Copy)]
    struct Look {
        gain: f64,
        offset: f64,
        /// A saturated disc fixed in the image (a highlight that moves with the light).
        highlight: bool,
        /// The light at the camera: inverse-square fall-off and a beam darker at the image's
        /// edges (both fixed to the camera, not to the tissue).
        scope_light: bool,
    }

    const PLAIN: Look = Look { gain: 1.0, offset: 0.0, highlight: false, scope_light: false };

    /// A frame seen from `world_from_cam`.
    fn render(world_from_cam: &Isometry3<f64>, look: Look) -> Frame {
        let mut f = Frame::with_capacity(W, H, 1, false);
        f.pre.set_size(W, H).expect("fits");
        let k = cam();
        let data = f.pre.as_bytes_mut();
        for v in 0..H {
            for u in 0..W {
                let (x, y) = ((f64::from(u) - k.cx) / k.fx, (f64::from(v) - k.cy) / k.fy);
                let p = plane_hit(world_from_cam, x, y);
                let mut g = look.gain * texture(&p) + look.offset;
                if look.scope_light {
                    let r2 =
                        ((f64::from(u) - k.cx).powi(2) + (f64::from(v) - k.cy).powi(2)) / (k.cx * k.cx + k.cy * k.cy);
                    let d = (p - Point3::from(world_from_cam.translation.vector)).norm();
                    g *= (1.0 - 0.45 * r2) * (62.0 / d).powi(2);
                }
                if look.highlight && (f64::from(u) - 200.0).hypot(f64::from(v) - 90.0) < 14.0 {
                    g = 255.0;
                }
                let i = ((v * W + u) * 3) as usize;
                data[i..i + 3].fill(g.clamp(0.0, 255.0).round() as u8);
            }
        }
        f
    }
    fn gray(f: &Frame) -> Vec<u8> {
        f.pre.as_bytes().chunks_exact(3).map(|p| endo_core::image::luma(p[0], p[1], p[2])).collect()
    }

    /// The reference camera's depth of the plane.
    struct PlaneDepth;
    impl DepthProvider for PlaneDepth {
        fn name(&self) -> &'static str {
            "plane"
        }
        fn prepare(&mut self, _frame: &Frame) -> Result<(), DepthError> {
            Ok(())
        }
        fn depth_at(&self, _frame: &Frame, u: f32, v: f32) -> Option<f32> {
            let k = cam();
            let p = plane_hit(&Isometry3::identity(), (f64::from(u) - k.cx) / k.fx, (f64::from(v) - k.cy) / k.fy);
            Some(p.z as f32)
        }
    }

    fn aligned(truth: &Isometry3<f64>, look: Look, normalise_radius: f32) -> (DirectResult, DirectAligner) {
        let reference = render(&Isometry3::identity(), Look { gain: 1.0, offset: 0.0, ..look });
        let current = render(&truth.inverse(), look);
        let mut d = DirectAligner::new(DirectParams { normalise_radius, ..DirectParams::default() }, W, H);
        d.build(&gray(&reference), W, H, 1, &reference.crop);
        d.keep_as_reference(&reference, &PlaneDepth, &cam(), 1.0);
        d.build(&gray(&current), W, H, 1, &current.crop);
        let r = d.align(&cam(), &Isometry3::identity()).expect("aligned");
        (r, d)
    }

    /// `cur_from_ref` of a camera turned by 1.2° and moved by (1.0, −0.6, 2.5) mm.
    fn motion() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(1.0, -0.6, 2.5),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.3, -0.8, 0.2).normalize() * 1.2f64.to_radians()),
        )
    }

    fn errors(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
        let e = a.inverse() * b;
        (e.rotation.angle().to_degrees(), e.translation.vector.norm())
    }

    #[test]
    fn the_pose_of_a_textured_plane_is_recovered_from_identity() {
        let truth = motion();
        let (rot0, trans0) = errors(&Isometry3::identity(), &truth);
        // The grey values themselves: exact up to the 8-bit rounding.
        let (r, d) = aligned(&truth, PLAIN, 0.0);
        let (rot, trans) = errors(&r.cur_from_ref, &truth);
        assert!(rot < 0.03 && trans < 0.03, "error {rot:.4}° {trans:.4} mm from {rot0:.2}° {trans0:.2} mm");
        assert!(r.cost_end < 0.1 * r.cost_start, "{r:?}");
        assert!(d.reference_points().count() >= 2 && r.points >= 500, "{r:?}");
        // Over the local mean (the default): the window is a slightly different patch once the
        // camera has moved closer.
        let (r, _) = aligned(&truth, PLAIN, DirectParams::default().normalise_radius);
        let (rot, trans) = errors(&r.cur_from_ref, &truth);
        assert!(rot < 0.1 && trans < 0.1, "error {rot:.4}° {trans:.4} mm");
    }

    #[test]
    fn a_change_of_brightness_is_fitted_not_taken_for_motion() {
        let truth = motion();
        let (r, _) = aligned(&truth, Look { gain: 1.15, offset: -6.0, ..PLAIN }, 0.0);
        let (rot, trans) = errors(&r.cur_from_ref, &truth);
        assert!(rot < 0.03 && trans < 0.03, "error {rot:.4}° {trans:.4} mm");
        assert!((r.gain - 1.15).abs() < 0.02 && (r.offset + 6.0).abs() < 2.0, "{r:?}");
    }

    #[test]
    fn a_highlight_that_moves_with_the_light_does_not_pull_the_pose() {
        let truth = motion();
        for radius in [0.0, DirectParams::default().normalise_radius] {
            let (r, _) = aligned(&truth, Look { highlight: true, ..PLAIN }, radius);
            let (rot, trans) = errors(&r.cur_from_ref, &truth);
            assert!(rot < 0.1 && trans < 0.15, "radius {radius}: error {rot:.4}° {trans:.4} mm");
        }
    }

    #[test]
    fn the_light_at_the_scope_is_compared_away_by_the_local_mean() {
        let truth = motion();
        let look = Look { scope_light: true, ..PLAIN };
        let (raw, _) = aligned(&truth, look, 0.0);
        let (norm, _) = aligned(&truth, look, DirectParams::default().normalise_radius);
        let (rot_raw, trans_raw) = errors(&raw.cur_from_ref, &truth);
        let (rot, trans) = errors(&norm.cur_from_ref, &truth);
        assert!(rot < 0.15 && trans < 0.2, "over the local mean: error {rot:.4}° {trans:.4} mm");
        assert!(
            trans_raw > 1.5 * trans && rot_raw > 1.5 * rot,
            "grey values: error {rot_raw:.4}° {trans_raw:.4} mm; over the local mean {rot:.4}° {trans:.4} mm"
        );
    }

    #[test]
    fn without_a_keyframe_or_texture_there_is_no_result() {
        let mut d = DirectAligner::new(DirectParams::default(), W, H);
        let flat = {
            let mut f = Frame::with_capacity(W, H, 1, false);
            f.pre.set_size(W, H).expect("fits");
            f.pre.as_bytes_mut().fill(120);
            f
        };
        d.build(&gray(&flat), W, H, 1, &flat.crop);
        assert!(d.align(&cam(), &Isometry3::identity()).is_none(), "no keyframe yet");
        d.keep_as_reference(&flat, &PlaneDepth, &cam(), 1.0);
        assert_eq!(d.reference_points().sum::<usize>(), 0, "a flat image has no textured pixels");
        d.build(&gray(&flat), W, H, 1, &flat.crop);
        assert!(d.align(&cam(), &Isometry3::identity()).is_none());
    }
}
