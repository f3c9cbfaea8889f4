//! `endo-edge photo-eval`: does the geometry of a run (its depth maps and poses) explain the
//! video? For frame pairs a few apart, frame `j` is warped into frame `i` through the depth of
//! `i` and the relative pose, and compared with frame `i`; the same pair is compared unwarped
//! and warped through a constant depth (the median of `i`'s depth), on the same pixels. Geometry
//! that means something gives a clearly lower error than both (docs/depth-model.md,
//! "Checking depth and poses on video").
//!
//! Two errors per pixel, frame `j` sampled bilinearly: `rgb`, the mean absolute difference of R,
//! G and B (0–255); and `texture`, the absolute difference of luminance minus its mean over the
//! surrounding 11 × 11 pixels — the light of an endoscope moves with the camera, so a surface
//! point's brightness changes as it crosses the view, and the texture figure leaves out that
//! slow change. A third figure, `textured`, is the texture error over the tenth of the pixels
//! where frame `i`'s texture is steepest, where a warp that is off shows most. Frames wider than
//! `--width` (default 480) are analysed at that width: at the full size of a high-definition
//! endoscope the image is soft at the scale of the texture window. The set of pixels is those of `i` with depth, inside the field of view, whose
//! warps (with the depth and with the constant) both land inside `j`'s field of view: a warp
//! into the black border around an endoscope's round image compares tissue with black, an
//! error of the image's frame and not of the geometry, and on such video a few per cent of
//! the pixels landing there outweighed the rest. The field of view is a mask given with
//! `--mask`, or else estimated from the frames ([`field_of_view`]). The same function, with an
//! SSIM term, is the reprojection loss of self-supervised depth training
//! ([`reprojection_error`]).

use crate::depth::{DEPTH_PNG_UNIT_MM, frame_files};
use anyhow::{Context, Result, bail};
use clap::Args;
use endo_core::camera::CameraModel;
use endo_odometry::shading::DARK_LUMA;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Arguments of `photo-eval`.
#[derive(Args)]
pub struct PhotoEvalArgs {
    /// The frames (PNG or JPEG), in file-name order.
    #[arg(long)]
    images: PathBuf,
    /// 16-bit depth PNGs with the frames' stems (as `endo-edge depth` writes them).
    #[arg(long)]
    depth: PathBuf,
    /// Poses in the TUM layout `frame tx ty tz qx qy qz qw` (as `run --poses-out` writes them):
    /// `frame` is a file name, a stem, or a sequence number (the frame's index in file-name
    /// order); `#` lines are skipped.
    #[arg(long)]
    poses: PathBuf,
    /// Configuration whose `[camera]` gives the intrinsics (`fov` resolved at the frames' size).
    #[arg(long, default_value = "config/replay-real.toml")]
    config: PathBuf,
    /// Frames between the two of a pair.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=1000))]
    gap: u32,
    /// Millimetres per count in the depth PNGs (0.01 for `endo-edge depth`, 0.1 for `sim-export`).
    #[arg(long, default_value_t = DEPTH_PNG_UNIT_MM)]
    depth_unit_mm: f64,
    /// Millimetres per unit of the poses' translation (1000: metres, as `--poses-out`; 1 for
    /// `sim-export`'s millimetres).
    #[arg(long, default_value_t = 1000.0)]
    pose_unit_mm: f64,
    /// The field of view: an image of the frames' size, non-zero (white) inside. Without it the
    /// field of view is estimated from the frames: the pixels lit (8-bit luma of at least 8) in at
    /// least half of up to 32 frames spread over the sequence.
    #[arg(long)]
    mask: Option<PathBuf>,
    /// Analyse frames wider than this at this width (area-averaged; depth maps and the mask
    /// sampled at the nearest pixel, the intrinsics scaled with them); 0 for the frames' own size.
    /// High-resolution endoscope frames are soft at the scale of single pixels: at 1920 × 1080 the
    /// 11 × 11 texture window sees little but sensor noise and compression, and no depth,
    /// not even a structure-from-motion reconstruction's own, warps measurably better than a
    /// constant one (docs/depth-model.md).
    #[arg(long, default_value_t = 480)]
    width: u32,
    /// Print the result as one JSON object, as the last line.
    #[arg(long)]
    json: bool,
}

/// An RGB8 frame.
pub struct Rgb<'a> {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Row-major RGB bytes.
    pub data: &'a [u8],
}

impl Rgb<'_> {
    /// 8-bit luma of pixel `k` (row-major), with the weights of the shading depth's dark rule.
    fn luma(&self, k: usize) -> u32 {
        let p = &self.data[k * 3..k * 3 + 3];
        (77 * u32::from(p[0]) + 150 * u32::from(p[1]) + 29 * u32::from(p[2])) >> 8
    }

    fn sample(&self, u: f64, v: f64) -> Option<[f64; 3]> {
        let (w, h) = (self.width as usize, self.height as usize);
        if !(u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64) {
            return None;
        }
        let (x0, y0) = (u.floor() as usize, v.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (tx, ty) = (u - x0 as f64, v - y0 as f64);
        let px = |x: usize, y: usize, c: usize| f64::from(self.data[(y * w + x) * 3 + c]);
        let mut out = [0.0; 3];
        for (c, o) in out.iter_mut().enumerate() {
            let top = px(x0, y0, c) * (1.0 - tx) + px(x1, y0, c) * tx;
            let bottom = px(x0, y1, c) * (1.0 - tx) + px(x1, y1, c) * tx;
            *o = top * (1.0 - ty) + bottom * ty;
        }
        Some(out)
    }
}

/// Mean errors of frame `j` compared unwarped, warped through a constant depth (the median of
/// the depth map) and warped through the depth map.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Errors {
    /// Compared as it is.
    pub unwarped: f64,
    /// Warped through the constant depth.
    pub constant: f64,
    /// Warped through the depth map.
    pub depth: f64,
}

/// The errors of one pair (or of many, pixel-weighted).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct PairErrors {
    /// Pixels compared.
    pub pixels: u64,
    /// Pixels with depth whose warp (through the depth or the constant) lands outside `j`'s field
    /// of view, and so are not compared.
    pub outside: u64,
    /// Mean absolute RGB difference.
    pub rgb: Errors,
    /// Mean absolute difference of luminance less its local mean.
    pub texture: Errors,
    /// Pixels in [`PairErrors::textured`].
    pub textured_pixels: u64,
    /// The texture error over the tenth of the compared pixels of each pair where frame `i`'s
    /// texture changes fastest ([`TEXTURED_SHARE`]): where a wrong shift of the image shows.
    /// On smooth tissue any warp that is roughly right matches, whatever the depth.
    pub textured: Errors,
}

/// The share of a pair's compared pixels, those of the steepest texture gradient in frame `i`,
/// that the `textured` figure is taken over.
pub const TEXTURED_SHARE: f64 = 0.1;

impl PairErrors {
    fn add(&mut self, o: &PairErrors) {
        let mix = |x: &Errors, nx: u64, y: &Errors, ny: u64| {
            let n = (nx + ny).max(1) as f64;
            let (a, b) = (nx as f64 / n, ny as f64 / n);
            Errors {
                unwarped: x.unwarped * a + y.unwarped * b,
                constant: x.constant * a + y.constant * b,
                depth: x.depth * a + y.depth * b,
            }
        };
        self.rgb = mix(&self.rgb, self.pixels, &o.rgb, o.pixels);
        self.texture = mix(&self.texture, self.pixels, &o.texture, o.pixels);
        self.textured = mix(&self.textured, self.textured_pixels, &o.textured, o.textured_pixels);
        self.pixels += o.pixels;
        self.textured_pixels += o.textured_pixels;
        self.outside += o.outside;
    }
}

/// The frames sampled by [`field_of_view`].
pub const FIELD_OF_VIEW_FRAMES: usize = 32;

/// The field of view of a sequence, row-major (`true` inside): the pixels lit (8-bit luma at
/// least the shading depth's dark limit, 8) in at least half of `frames`. An endoscope's round
/// image leaves the corners black in every frame; tissue inside the view that is dark in half the
/// frames is left out with them, which costs the comparison little (a dark pixel carries little
/// of either error). Frames of another size than the first are an error of the caller.
pub fn field_of_view(frames: &[Rgb<'_>]) -> Vec<bool> {
    let Some(first) = frames.first() else { return Vec::new() };
    let mut count = LitCount::new(first.width as usize * first.height as usize);
    frames.iter().for_each(|f| count.add(f));
    count.mask()
}

/// [`field_of_view`] one frame at a time, so that no more than one decoded frame is held.
struct LitCount {
    lit: Vec<u32>,
    frames: u32,
}

impl LitCount {
    fn new(pixels: usize) -> Self {
        Self { lit: vec![0; pixels], frames: 0 }
    }

    fn add(&mut self, f: &Rgb<'_>) {
        for (k, l) in self.lit.iter_mut().enumerate() {
            *l += u32::from(f.luma(k) >= DARK_LUMA);
        }
        self.frames += 1;
    }

    fn mask(&self) -> Vec<bool> {
        let half = self.frames.div_ceil(2);
        self.lit.iter().map(|&l| l >= half).collect()
    }
}

/// A field of view made ready for [`pair_errors`]: eroded by the texture's radius, once for
/// all the pairs of a run.
pub struct Comparable(Vec<bool>);

impl Comparable {
    /// From a `w × h` field of view (row-major, `true` inside; [`field_of_view`]).
    pub fn new(fov: &[bool], w: usize, h: usize) -> Self {
        Self(if fov.len() < w * h { Vec::new() } else { erode(fov, w, h, TEXTURE_RADIUS) })
    }
}

/// `mask` (row-major, `w × h`) less every pixel whose `(2r + 1)²` window (clipped at the frame's
/// edge, as the texture's mean is) holds a pixel outside it.
fn erode(mask: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
    // Summed-area table of the pixels outside, with a zero row and column in front.
    let mut sat = vec![0u32; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0;
        for x in 0..w {
            row += u32::from(!mask[y * w + x]);
            sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + row;
        }
    }
    let mut out = vec![false; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let outside =
                sat[y1 * (w + 1) + x1] + sat[y0 * (w + 1) + x0] - sat[y0 * (w + 1) + x1] - sat[y1 * (w + 1) + x0];
            out[y * w + x] = outside == 0;
        }
    }
    out
}

/// Whether a bilinear sample at `(u, v)` (inside the frame) reads only pixels inside `fov`.
fn sample_inside(fov: &[bool], w: usize, h: usize, (u, v): (f64, f64)) -> bool {
    let (x0, y0) = (u.floor() as usize, v.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    fov[y0 * w + x0] && fov[y0 * w + x1] && fov[y1 * w + x0] && fov[y1 * w + x1]
}

/// Radius of the local mean taken off for the texture error.
const TEXTURE_RADIUS: usize = 5;

/// Luminance (0–255) less its mean over the `(2r + 1)²` window around each pixel (clipped at
/// the border), row-major.
pub fn texture(rgb: &Rgb<'_>) -> Vec<f32> {
    let (w, h) = (rgb.width as usize, rgb.height as usize);
    let luma: Vec<f64> = rgb
        .data
        .chunks_exact(3)
        .take(w * h)
        .map(|p| 0.299 * f64::from(p[0]) + 0.587 * f64::from(p[1]) + 0.114 * f64::from(p[2]))
        .collect();
    // Summed-area table with a zero row and column in front.
    let mut sat = vec![0.0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0.0;
        for x in 0..w {
            row += luma[y * w + x];
            sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + row;
        }
    }
    let r = TEXTURE_RADIUS;
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let sum = sat[y1 * (w + 1) + x1] - sat[y0 * (w + 1) + x1] - sat[y1 * (w + 1) + x0] + sat[y0 * (w + 1) + x0];
            let mean = sum / ((y1 - y0) * (x1 - x0)) as f64;
            out[y * w + x] = (luma[y * w + x] - mean) as f32;
        }
    }
    out
}

/// Squared magnitude of the gradient (central differences, one-sided at the edge) of a `w × h`
/// map, at pixel `(x, y)`.
fn gradient2(map: &[f32], w: usize, h: usize, x: usize, y: usize) -> f64 {
    let m = |x: usize, y: usize| f64::from(map[y * w + x]);
    let (xa, xb) = (x.saturating_sub(1), (x + 1).min(w - 1));
    let (ya, yb) = (y.saturating_sub(1), (y + 1).min(h - 1));
    let gx = (m(xb, y) - m(xa, y)) / (xb - xa).max(1) as f64;
    let gy = (m(x, yb) - m(x, ya)) / (yb - ya).max(1) as f64;
    gx * gx + gy * gy
}

/// Bilinear sample of a one-channel `w × h` map at `(u, v)` (inside, as checked by the caller).
fn sample_map(map: &[f32], w: usize, h: usize, u: f64, v: f64) -> f64 {
    let (x0, y0) = (u.floor() as usize, v.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (tx, ty) = (u - x0 as f64, v - y0 as f64);
    let m = |x: usize, y: usize| f64::from(map[y * w + x]);
    (m(x0, y0) * (1.0 - tx) + m(x1, y0) * tx) * (1.0 - ty) + (m(x0, y1) * (1.0 - tx) + m(x1, y1) * tx) * ty
}

/// Where pixel `(u, v)` of camera `i` at z-depth `z` is seen by camera `j`; `j_from_i` maps
/// points of `i`'s frame into `j`'s.
fn warp(cam: &CameraModel, j_from_i: &Isometry3<f64>, ray: (f64, f64), z: f64) -> Option<(f64, f64)> {
    let p = j_from_i * nalgebra::Point3::new(ray.0 * z, ray.1 * z, z);
    if p.z <= 1e-6 {
        return None;
    }
    let q = cam.project_normalised(p.x / p.z, p.y / p.z);
    Some((q.x, q.y))
}

/// The errors of one pair: frame `j` warped into frame `i` through `depth_mm` (z-depth of `i`
/// per pixel, 0 = none), with `j_from_i` in millimetres. With a field of view
/// ([`Comparable`]), only pixels of `i` inside it whose warps read only pixels of `j` inside
/// it are compared, the others counted in `outside`; both ends keep the texture's window clear
/// of the border (the field of view eroded by its radius), so that the black outside does not
/// enter the local mean on one side only.
pub fn pair_errors(
    cam: &CameraModel,
    i: &Rgb<'_>,
    j: &Rgb<'_>,
    depth_mm: &[f32],
    j_from_i: &Isometry3<f64>,
    fov: Option<&Comparable>,
) -> PairErrors {
    let fov = fov.map(|c| &c.0[..]);
    let (w, h) = (i.width as usize, i.height as usize);
    let mut valid: Vec<f32> = depth_mm.iter().copied().filter(|&d| d > 0.0 && d.is_finite()).collect();
    if valid.is_empty()
        || depth_mm.len() < w * h
        || j.width != i.width
        || j.height != i.height
        || fov.is_some_and(|m| m.len() < w * h)
    {
        return PairErrors::default();
    }
    let mid = valid.len() / 2;
    let constant = f64::from(*valid.select_nth_unstable_by(mid, f32::total_cmp).1);
    let (ti, tj) = (texture(i), texture(j));
    let (mut sum, mut tex, mut n, mut outside) = ([0.0f64; 3], [0.0f64; 3], 0u64, 0u64);
    // Per compared pixel: the gradient of `i`'s texture there and the three texture errors.
    let mut per_pixel: Vec<(f64, [f64; 3])> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let d = f64::from(depth_mm[y * w + x]);
            if !(d > 0.0 && d.is_finite()) || fov.is_some_and(|m| !m[y * w + x]) {
                continue;
            }
            let ray = cam.undistort(x as f64, y as f64);
            let (Some(a), Some(b)) = (warp(cam, j_from_i, ray, d), warp(cam, j_from_i, ray, constant)) else {
                continue;
            };
            let (Some(with_depth), Some(with_constant)) = (j.sample(a.0, a.1), j.sample(b.0, b.1)) else {
                continue;
            };
            if fov.is_some_and(|m| !(sample_inside(m, w, h, a) && sample_inside(m, w, h, b))) {
                outside += 1;
                continue;
            }
            let o = (y * w + x) * 3;
            let here = [f64::from(i.data[o]), f64::from(i.data[o + 1]), f64::from(i.data[o + 2])];
            let there = [f64::from(j.data[o]), f64::from(j.data[o + 1]), f64::from(j.data[o + 2])];
            let l1 = |p: [f64; 3]| (0..3).map(|c| (p[c] - here[c]).abs()).sum::<f64>() / 3.0;
            sum[0] += l1(there);
            sum[1] += l1(with_constant);
            sum[2] += l1(with_depth);
            let t = f64::from(ti[y * w + x]);
            let e = [
                (f64::from(tj[y * w + x]) - t).abs(),
                (sample_map(&tj, w, h, b.0, b.1) - t).abs(),
                (sample_map(&tj, w, h, a.0, a.1) - t).abs(),
            ];
            (0..3).for_each(|c| tex[c] += e[c]);
            per_pixel.push((gradient2(&ti, w, h, x, y), e));
            n += 1;
        }
    }
    let errors = |s: [f64; 3], n: u64| {
        let m = n.max(1) as f64;
        Errors { unwarped: s[0] / m, constant: s[1] / m, depth: s[2] / m }
    };
    // The steepest tenth: partition by gradient, largest first.
    let keep = ((n as f64 * TEXTURED_SHARE).ceil() as usize).min(per_pixel.len());
    let mut steep = [0.0f64; 3];
    if keep > 0 {
        per_pixel.select_nth_unstable_by(keep - 1, |a, b| b.0.total_cmp(&a.0));
        for (_, e) in &per_pixel[..keep] {
            (0..3).for_each(|c| steep[c] += e[c]);
        }
    }
    PairErrors {
        pixels: n,
        outside,
        rgb: errors(sum, n),
        texture: errors(tex, n),
        textured_pixels: keep as u64,
        textured: errors(steep, keep as u64),
    }
}

/// The self-supervised reprojection error of a depth map (Monodepth2's photometric term): frame
/// `j` warped into `i` through `depth_mm` and `j_from_i`, compared per pixel as
/// `0.85 · (1 − SSIM) / 2 + 0.15 · L1` on luminance in `[0, 1]` (SSIM over 3 × 3 windows), averaged
/// over the image; a warp that leaves `j` samples its border (as Monodepth2 does), and a window
/// with a pixel without depth (or behind the camera) counts as the largest error, 1.
pub fn reprojection_error(
    cam: &CameraModel,
    i: &Rgb<'_>,
    j: &Rgb<'_>,
    depth_mm: &[f32],
    j_from_i: &Isometry3<f64>,
) -> f64 {
    let (w, h) = (i.width as usize, i.height as usize);
    if w < 3 || h < 3 || depth_mm.len() < w * h {
        return 1.0;
    }
    let luma = |p: [f64; 3]| (0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]) / 255.0;
    let mut here = vec![0.0f64; w * h];
    let mut warped = vec![f64::NAN; w * h];
    for y in 0..h {
        for x in 0..w {
            let o = (y * w + x) * 3;
            here[y * w + x] = luma([f64::from(i.data[o]), f64::from(i.data[o + 1]), f64::from(i.data[o + 2])]);
            let d = f64::from(depth_mm[y * w + x]);
            if d > 0.0 && d.is_finite() {
                let ray = cam.undistort(x as f64, y as f64);
                // Outside `j` the border is sampled (Monodepth2's `padding_mode = "border"`).
                let clamp = |(u, v): (f64, f64)| (u.clamp(0.0, (w - 1) as f64), v.clamp(0.0, (h - 1) as f64));
                if let Some(s) = warp(cam, j_from_i, ray, d).map(clamp).and_then(|(u, v)| j.sample(u, v)) {
                    warped[y * w + x] = luma(s);
                }
            }
        }
    }
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let mut total = 0.0;
    let mut count = 0usize;
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            count += 1;
            let (mut sa, mut sb, mut saa, mut sbb, mut sab, mut ok) = (0.0, 0.0, 0.0, 0.0, 0.0, true);
            for yy in y - 1..=y + 1 {
                for xx in x - 1..=x + 1 {
                    let (a, b) = (here[yy * w + xx], warped[yy * w + xx]);
                    ok &= b.is_finite();
                    (sa, sb, saa, sbb, sab) = (sa + a, sb + b, saa + a * a, sbb + b * b, sab + a * b);
                }
            }
            if !ok {
                total += 1.0;
                continue;
            }
            let (ma, mb) = (sa / 9.0, sb / 9.0);
            let (va, vb, cov) = (saa / 9.0 - ma * ma, sbb / 9.0 - mb * mb, sab / 9.0 - ma * mb);
            let ssim = ((2.0 * ma * mb + c1) * (2.0 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2));
            let l1 = (here[y * w + x] - warped[y * w + x]).abs();
            total += 0.85 * ((1.0 - ssim) / 2.0).clamp(0.0, 1.0) + 0.15 * l1;
        }
    }
    total / count.max(1) as f64
}

/// Reads a TUM-layout pose file: `frame tx ty tz qx qy qz qw` per line, `#` lines skipped;
/// translations multiplied by `unit_mm`. An unreadable line is an error naming it.
pub fn read_poses(path: &Path, unit_mm: f64) -> Result<Vec<(String, Isometry3<f64>)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("--poses {}: cannot read", path.display()))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> = line.split_whitespace().collect();
        let bad =
            || anyhow::anyhow!("--poses {} line {}: expected `frame tx ty tz qx qy qz qw`", path.display(), n + 1);
        if cols.len() != 8 {
            return Err(bad());
        }
        let v: Vec<f64> = cols[1..].iter().map(|c| c.parse::<f64>()).collect::<Result<_, _>>().map_err(|_| bad())?;
        if v.iter().any(|x| !x.is_finite()) {
            return Err(bad());
        }
        let q = Quaternion::new(v[6], v[3], v[4], v[5]);
        if (q.norm() - 1.0).abs() > 1e-3 {
            bail!(
                "--poses {} line {}: the quaternion is not a unit quaternion (norm {:.4})",
                path.display(),
                n + 1,
                q.norm()
            );
        }
        let pose = Isometry3::from_parts(
            Translation3::new(v[0] * unit_mm, v[1] * unit_mm, v[2] * unit_mm),
            UnitQuaternion::from_quaternion(q),
        );
        out.push((cols[0].to_string(), pose));
    }
    Ok(out)
}

fn load_rgb(path: &Path) -> Result<image::RgbImage> {
    Ok(image::open(path).map_err(|e| anyhow::anyhow!("{}: not a readable image: {e}", path.display()))?.into_rgb8())
}

/// The size frames of `fw × fh` are analysed at: at most `max_width` wide (0: no limit), the
/// aspect ratio kept, never upscaled.
pub fn analysis_size(fw: u32, fh: u32, max_width: u32) -> (u32, u32) {
    if max_width == 0 || fw <= max_width {
        return (fw, fh);
    }
    let h = (f64::from(fh) * f64::from(max_width) / f64::from(fw)).round().max(1.0) as u32;
    (max_width, h)
}

/// `[camera]` of `fw × fh` frames for the same frames resized to `w × h`: focal lengths and
/// principal point scaled (pixel centres kept), distortion unchanged (it acts on normalised
/// coordinates).
pub fn scale_camera(c: &config::CameraConfig, (fw, fh): (u32, u32), (w, h): (u32, u32)) -> config::CameraConfig {
    let (sx, sy) = (f64::from(w) / f64::from(fw), f64::from(h) / f64::from(fh));
    config::CameraConfig {
        fx: c.fx * sx,
        fy: c.fy * sy,
        cx: (c.cx + 0.5) * sx - 0.5,
        cy: (c.cy + 0.5) * sy - 0.5,
        ..c.clone()
    }
}

/// The pixel of a `fw × fh` row-major map nearest to the centre of each cell of a `w × h` grid
/// over it (a depth map's zeros, "no depth", are not mixed into their neighbours).
fn nearest<T: Copy>(map: &[T], (fw, fh): (u32, u32), (w, h): (u32, u32)) -> Vec<T> {
    if (fw, fh) == (w, h) {
        return map.to_vec();
    }
    let (fw, fh, w, h) = (fw as usize, fh as usize, w as usize, h as usize);
    let col: Vec<usize> = (0..w).map(|x| ((2 * x + 1) * fw / (2 * w)).min(fw - 1)).collect();
    (0..h)
        .flat_map(|y| {
            let row = ((2 * y + 1) * fh / (2 * h)).min(fh - 1) * fw;
            col.iter().map(move |&c| map[row + c])
        })
        .collect()
}

/// A frame of `frame` size, checked, resized (area-weighted) to `size`.
fn load_frame(path: &Path, frame: (u32, u32), size: (u32, u32)) -> Result<image::RgbImage> {
    let img = load_rgb(path)?;
    if img.dimensions() != frame {
        bail!(
            "--images: frames of different sizes ({} is {}x{}, the first {}x{})",
            path.display(),
            img.width(),
            img.height(),
            frame.0,
            frame.1
        );
    }
    Ok(if frame == size {
        img
    } else {
        image::imageops::resize(&img, size.0, size.1, image::imageops::FilterType::Triangle)
    })
}

fn load_depth(path: &Path, unit_mm: f64, frame: (u32, u32), size: (u32, u32)) -> Result<Vec<f32>> {
    let img = image::open(path).map_err(|e| anyhow::anyhow!("{}: not a readable depth PNG: {e}", path.display()))?;
    let d = img.into_luma16();
    if d.dimensions() != frame {
        bail!("{}: {}x{} depth for a {}x{} frame", path.display(), d.width(), d.height(), frame.0, frame.1);
    }
    Ok(nearest(d.as_raw(), frame, size).iter().map(|&v| (f64::from(v) * unit_mm) as f32).collect())
}

/// Runs the comparison over every pair that has poses and depth, prints it, and fails when
/// there is none.
pub fn photo_eval(args: PhotoEvalArgs) -> Result<ExitCode> {
    if !(args.depth_unit_mm > 0.0 && args.pose_unit_mm > 0.0) {
        bail!("--depth-unit-mm and --pose-unit-mm must be positive");
    }
    let cfg = config::Config::load(&args.config)?;
    let files = frame_files(&args.images, "--images")?;
    let poses = read_poses(&args.poses, args.pose_unit_mm)?;
    let mut index: HashMap<String, usize> = HashMap::new();
    for (k, f) in files.iter().enumerate() {
        if let Some(name) = f.file_name() {
            index.insert(name.to_string_lossy().into_owned(), k);
        }
        if let Some(stem) = f.file_stem() {
            index.insert(stem.to_string_lossy().into_owned(), k);
        }
    }
    let mut pose_of: Vec<Option<Isometry3<f64>>> = vec![None; files.len()];
    for (name, pose) in &poses {
        let k = index.get(name).copied().or_else(|| name.parse::<usize>().ok().filter(|&k| k < files.len()));
        match k {
            Some(k) => pose_of[k] = Some(*pose),
            None => {
                bail!("--poses {}: frame `{name}` is not in --images {}", args.poses.display(), args.images.display())
            }
        }
    }
    let (fw, fh) = image::image_dimensions(&files[0]).with_context(|| files[0].display().to_string())?;
    if cfg.camera.intrinsics == config::IntrinsicsSource::Source {
        bail!("{}: camera.intrinsics = \"source\"; photo-eval needs \"config\" or \"fov\"", args.config.display());
    }
    let (w, h) = analysis_size(fw, fh, args.width);
    let cam = CameraModel::from_config(&scale_camera(&cfg.camera.resolve(fw, fh), (fw, fh), (w, h)));
    let (fov, fov_from) = match &args.mask {
        Some(path) => {
            let m = image::open(path)
                .map_err(|e| anyhow::anyhow!("--mask {}: not a readable image: {e}", path.display()))?
                .into_luma8();
            if m.dimensions() != (fw, fh) {
                bail!("--mask {}: {}x{} for {fw}x{fh} frames", path.display(), m.width(), m.height());
            }
            let inside: Vec<bool> = m.as_raw().iter().map(|&v| v > 0).collect();
            (nearest(&inside, (fw, fh), (w, h)), format!("--mask {}", path.display()))
        }
        None => {
            let take = files.len().min(FIELD_OF_VIEW_FRAMES);
            let mut count = LitCount::new(w as usize * h as usize);
            for s in 0..take {
                let img = load_frame(&files[s * files.len() / take], (fw, fh), (w, h))?;
                count.add(&Rgb { width: w, height: h, data: img.as_raw() });
            }
            (count.mask(), format!("lit in at least half of {take} frames"))
        }
    };
    let inside = fov.iter().filter(|&&v| v).count();
    if inside == 0 {
        bail!("the field of view ({fov_from}) is empty: no pixel to compare");
    }
    let comparable = Comparable::new(&fov, w as usize, h as usize);
    let gap = args.gap as usize;
    let mut total = PairErrors::default();
    let mut pairs = 0usize;
    for k in 0..files.len().saturating_sub(gap) {
        let (Some(pi), Some(pj)) = (pose_of[k], pose_of[k + gap]) else { continue };
        let stem = files[k].file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let dpath = args.depth.join(format!("{stem}.png"));
        if !dpath.is_file() {
            continue;
        }
        let a = load_frame(&files[k], (fw, fh), (w, h))?;
        let b = load_frame(&files[k + gap], (fw, fh), (w, h))?;
        let depth = load_depth(&dpath, args.depth_unit_mm, (fw, fh), (w, h))?;
        let j_from_i = pj.inverse() * pi;
        let e = pair_errors(
            &cam,
            &Rgb { width: w, height: h, data: a.as_raw() },
            &Rgb { width: w, height: h, data: b.as_raw() },
            &depth,
            &j_from_i,
            Some(&comparable),
        );
        if e.pixels > 0 {
            total.add(&e);
            pairs += 1;
        }
    }
    if pairs == 0 {
        bail!("no frame pair {gap} apart has poses for both and a depth map for the first; nothing to compare");
    }
    let at = if (w, h) == (fw, fh) { format!("{w}x{h}") } else { format!("{w}x{h} (frames {fw}x{fh})") };
    println!(
        "photo-eval: {pairs} pairs {gap} frames apart at {at}, {} pixels compared; field of view {:.1}% of the frame ({fov_from}), {} pixels ({:.1}%) left out as their warp leaves it",
        total.pixels,
        100.0 * inside as f64 / fov.len() as f64,
        total.outside,
        100.0 * total.outside as f64 / (total.pixels + total.outside).max(1) as f64
    );
    for (name, e) in [("rgb     ", &total.rgb), ("texture ", &total.texture), ("textured", &total.textured)] {
        println!(
            "  {name} mean error: unwarped {:.3}, constant depth {:.3}, depth and poses {:.3} ({:.1}% of unwarped, {:.1}% of constant)",
            e.unwarped,
            e.constant,
            e.depth,
            100.0 * e.depth / e.unwarped.max(1e-9),
            100.0 * e.depth / e.constant.max(1e-9)
        );
    }
    if args.json {
        let v = serde_json::json!({
            "pairs": pairs, "gap": gap, "pixels": total.pixels, "outside": total.outside,
            "field_of_view": inside as f64 / fov.len() as f64, "rgb": total.rgb, "texture": total.texture,
            "textured": total.textured, "textured_pixels": total.textured_pixels,
            "analysed": { "width": w, "height": h, "frames_width": fw, "frames_height": fh },
        });
        println!("{v}");
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A textured, slanted plane seen by a camera at `world_from_cam`; the plane is
    /// `z = 60 + 0.5 x` mm in the world. Returns the image and its z-depth map.
    fn render(cam: &CameraModel, w: u32, h: u32, world_from_cam: &Isometry3<f64>) -> (Vec<u8>, Vec<f32>) {
        let mut rgb = vec![0u8; (w * h * 3) as usize];
        let mut depth = vec![0f32; (w * h) as usize];
        for y in 0..h {
            for x in 0..w {
                let (rx, ry) = cam.undistort(f64::from(x), f64::from(y));
                // Ray from the camera centre, in the world: o + t d.
                let o = world_from_cam.translation.vector;
                let d = world_from_cam.rotation * nalgebra::Vector3::new(rx, ry, 1.0);
                // Plane: z - 0.5 x = 60.
                let t = (60.0 - o.z + 0.5 * o.x) / (d.z - 0.5 * d.x);
                let p = o + d * t;
                let v = 128.0 + 60.0 * (p.x * 0.35).sin() * (p.y * 0.3).cos() + 40.0 * (p.x * 0.11 + p.y * 0.17).sin();
                let i = ((y * w + x) * 3) as usize;
                rgb[i] = v.clamp(0.0, 255.0) as u8;
                rgb[i + 1] = (v * 0.8).clamp(0.0, 255.0) as u8;
                rgb[i + 2] = (255.0 - v).clamp(0.0, 255.0) as u8;
                depth[(y * w + x) as usize] = (t * 1.0) as f32; // z-depth: d has z = 1 in the camera
            }
        }
        (rgb, depth)
    }

    /// A rendered pair: camera, size, frame `i`, its depth, frame `j`, `j_from_i`.
    type Scene = (CameraModel, u32, u32, Vec<u8>, Vec<f32>, Vec<u8>, Isometry3<f64>);

    fn scene() -> Scene {
        let (w, h) = (96u32, 72u32);
        let cam = CameraModel { fx: 80.0, fy: 80.0, cx: 47.5, cy: 35.5, distortion: [0.0; 5] };
        let wi = Isometry3::identity();
        let wj = Isometry3::from_parts(
            Translation3::new(6.0, -3.0, 2.0),
            UnitQuaternion::from_euler_angles(0.02, -0.03, 0.04),
        );
        let (a, depth) = render(&cam, w, h, &wi);
        let (b, _) = render(&cam, w, h, &wj);
        (cam, w, h, a, depth, b, wj.inverse() * wi)
    }

    #[test]
    fn the_reprojection_loss_is_lowest_at_the_true_depth() {
        let (cam, w, h, a, depth, b, j_from_i) = scene();
        let (i, j) = (Rgb { width: w, height: h, data: &a }, Rgb { width: w, height: h, data: &b });
        let truth = reprojection_error(&cam, &i, &j, &depth, &j_from_i);
        for k in [0.7f32, 0.85, 1.2, 1.5] {
            let wrong: Vec<f32> = depth.iter().map(|d| d * k).collect();
            let e = reprojection_error(&cam, &i, &j, &wrong, &j_from_i);
            assert!(truth < 0.8 * e, "true depth {truth:.4} vs depth x{k} {e:.4}");
        }
        let flat = vec![depth[depth.len() / 2]; depth.len()];
        let e = reprojection_error(&cam, &i, &j, &flat, &j_from_i);
        assert!(truth < 0.8 * e, "true depth {truth:.4} vs a constant {e:.4}");
        // With the wrong motion the true depth does not help.
        let wrong_motion = Isometry3::translation(-3.0, 1.5, 0.0) * j_from_i;
        assert!(reprojection_error(&cam, &i, &j, &depth, &wrong_motion) > 1.5 * truth);
    }

    #[test]
    fn warping_with_true_geometry_beats_no_warp_and_a_constant_depth() {
        let (cam, w, h, a, depth, b, j_from_i) = scene();
        let e = pair_errors(
            &cam,
            &Rgb { width: w, height: h, data: &a },
            &Rgb { width: w, height: h, data: &b },
            &depth,
            &j_from_i,
            None,
        );
        assert!(e.pixels > 2000, "{e:?}");
        for x in [e.rgb, e.texture, e.textured] {
            assert!(x.depth < 0.5 * x.unwarped && x.depth < 0.5 * x.constant, "{e:?}");
        }
        assert!(e.rgb.depth < 3.0 && e.texture.depth < 3.0, "{e:?}");
        // The textured figure is over the steepest tenth, where a wrong warp costs most.
        assert_eq!(e.textured_pixels, (e.pixels as f64 * TEXTURED_SHARE).ceil() as u64);
        assert!(e.textured.constant > e.texture.constant, "{e:?}");
    }

    #[test]
    fn the_analysis_size_keeps_the_aspect_and_never_upscales() {
        assert_eq!(analysis_size(1920, 1080, 480), (480, 270));
        assert_eq!(analysis_size(1280, 720, 480), (480, 270));
        assert_eq!(analysis_size(320, 240, 480), (320, 240));
        assert_eq!(analysis_size(1920, 1080, 0), (1920, 1080));
        // Zeros (no depth) stay zeros, and a cell takes the pixel at its centre.
        let map: Vec<u16> = (0..16).map(|k| if k % 4 == 0 { 0 } else { k }).collect();
        assert_eq!(nearest(&map, (4, 4), (2, 2)), vec![5, 7, 13, 15]);
        assert_eq!(nearest(&map, (4, 4), (4, 4)), map);
    }

    #[test]
    fn a_scaled_camera_sees_a_point_where_the_resized_frame_shows_it() {
        let full = config::CameraConfig {
            intrinsics: config::IntrinsicsSource::Config,
            fx: 920.0,
            fy: 910.0,
            cx: 966.0,
            cy: 542.0,
            k1: -0.1,
            ..config::CameraConfig::default()
        };
        let half = scale_camera(&full, (1920, 1080), (480, 270));
        let (a, b) = (CameraModel::from_config(&full), CameraModel::from_config(&half));
        for (x, y) in [(0.0, 0.0), (0.3, -0.2), (-0.5, 0.4)] {
            let (p, q) = (a.project_normalised(x, y), b.project_normalised(x, y));
            // Pixel centres: full-resolution pixel u is at (u + 0.5) / 4 - 0.5 at a quarter.
            assert!(((p.x + 0.5) / 4.0 - 0.5 - q.x).abs() < 1e-9, "{p} {q}");
            assert!(((p.y + 0.5) / 4.0 - 0.5 - q.y).abs() < 1e-9, "{p} {q}");
        }
        assert_eq!(half.k1, full.k1);
    }

    /// Black outside a disc, as an endoscope's round image.
    fn round(rgb: &mut [u8], w: u32, h: u32, radius: f64) {
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (f64::from(x) - f64::from(w - 1) / 2.0, f64::from(y) - f64::from(h - 1) / 2.0);
                if dx.hypot(dy) > radius {
                    let i = ((y * w + x) * 3) as usize;
                    rgb[i..i + 3].fill(0);
                }
            }
        }
    }

    #[test]
    fn warps_into_the_black_border_are_left_out_not_counted_against_the_geometry() {
        let (cam, w, h, mut a, depth, mut b, j_from_i) = scene();
        round(&mut a, w, h, 30.0);
        round(&mut b, w, h, 30.0);
        let (i, j) = (Rgb { width: w, height: h, data: &a }, Rgb { width: w, height: h, data: &b });
        let fov = field_of_view(&[Rgb { width: w, height: h, data: &a }, Rgb { width: w, height: h, data: &b }]);
        let inside = fov.iter().filter(|&&v| v).count();
        // The disc's area, within the pixels of its rim.
        let disc = std::f64::consts::PI * 30.0 * 30.0;
        assert!((inside as f64 - disc).abs() < 0.05 * disc, "{inside} pixels inside, a disc of {disc:.0}");
        let plain = pair_errors(&cam, &i, &j, &depth, &j_from_i, None);
        let masked = pair_errors(&cam, &i, &j, &depth, &j_from_i, Some(&Comparable::new(&fov, w as usize, h as usize)));
        assert_eq!(plain.outside, 0);
        assert!(masked.outside > 100, "{masked:?}");
        assert!(masked.pixels + masked.outside < inside as u64, "{masked:?}");
        // Counted, the tissue-against-black pixels make the true geometry look worse than no warp;
        // left out, it wins on both figures as on a frame without a border.
        assert!(plain.rgb.depth > plain.rgb.unwarped, "{plain:?}");
        for x in [masked.rgb, masked.texture] {
            assert!(x.depth < 0.5 * x.unwarped && x.depth < 0.75 * x.constant, "{masked:?}");
        }
    }

    #[test]
    fn the_field_of_view_is_where_most_frames_are_lit() {
        let (w, h) = (4u32, 1u32);
        // Pixel 0 is black in every frame, pixel 1 dark in one frame of four (dark tissue passing),
        // pixel 2 dark in three of four, pixel 3 lit throughout (luma 8 is lit, 7 is not).
        let frames: Vec<Vec<u8>> = (0..4)
            .map(|k| {
                let p1 = if k == 0 { 3 } else { 90 };
                let p2 = if k == 0 { 90 } else { 7 };
                [[0u8; 3], [p1; 3], [p2; 3], [8; 3]].concat()
            })
            .collect();
        let rgb: Vec<Rgb<'_>> = frames.iter().map(|f| Rgb { width: w, height: h, data: f }).collect();
        assert_eq!(field_of_view(&rgb), vec![false, true, false, true]);
        assert!(field_of_view(&[]).is_empty());
    }

    #[test]
    fn pose_files_are_read_and_bad_lines_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("poses.txt");
        std::fs::write(
            &p,
            "# header\nframe_1.png 0.001 0 0 0 0 0 1\n# frame_2.png lost\n7 0 0.002 0 0 0 0.7071068 0.7071068\n",
        )
        .expect("write");
        let poses = read_poses(&p, 1000.0).expect("poses");
        assert_eq!(poses.len(), 2);
        assert_eq!(poses[0].0, "frame_1.png");
        assert!((poses[0].1.translation.vector.x - 1.0).abs() < 1e-9);
        assert!((poses[1].1.translation.vector.y - 2.0).abs() < 1e-9);
        std::fs::write(&p, "a 1 2 3\n").expect("write");
        let e = read_poses(&p, 1.0).expect_err("short line").to_string();
        assert!(e.contains("line 1"), "{e}");
        std::fs::write(&p, "a 0 0 0 0 0 0 2\n").expect("write");
        let e = read_poses(&p, 1.0).expect_err("not unit").to_string();
        assert!(e.contains("unit quaternion"), "{e}");
    }
}
