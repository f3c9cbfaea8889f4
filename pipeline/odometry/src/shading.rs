//! Depth from the light's fall-off (`depth.kind = "shading"`).
//!
//! An endoscope carries its light at the lens, so the irradiance of tissue falls with the
//! square of its distance: nearer tissue is brighter. In linear light, a diffuse surface at
//! distance `r` returns `albedo · cos θ / r²`, so `r ∝ L^-0.5` where albedo and slant are even.
//! They are not, and a camera's tone curve bends the relation; the best exponent on real video is
//! smaller than 0.5 (docs/depth-model.md, "Depth from the light"), and `depth.shading_exponent`
//! sets it.
//!
//! Per frame: the frame's pixels are decoded to linear light (sRGB), averaged into a map of at
//! most [`MAP_MAX`] cells with the frame's aspect ratio, leaving out specular highlights (a
//! mirror reflection, not diffuse fall-off) and dark pixels (outside the scope's field of view);
//! the map is smoothed by a Gaussian of `depth.shading_blur` × its width (normalised, so the
//! holes left by highlights are filled and the border does not darken), and each cell's depth is
//! `(L / median L)^-exponent`. That is a distance along the cell's ray (the light falls off with
//! the range from the lens, not with the depth): where the lens is known, it is turned into
//! z-depth by the cosine of the ray's angle to the optical axis, which on a wide-angle scope is
//! far from 1 at the edge of the view (0.57 at the side of the sinus video's frames). The map
//! is then scaled so that the frame's median depth sits at `scale_mm`, whatever the camera's
//! exposure: the metric scale is the configured one, as for the network.
//! Cells whose surroundings are mostly dark (outside the scope's circle) have no depth (0); an
//! isolated dark speck keeps its depth.

use crate::depth::{DepthError, DepthProvider, RayCosine, sample_scaled};
use config::{CameraConfig, DepthConfig};
use endo_core::frame::Frame;

/// The largest map, width × height; a frame of another aspect ratio gets the largest map of its
/// own ratio within it.
pub const MAP_MAX: (u32, u32) = (160, 120);

/// 8-bit luma (`(77 R + 150 G + 29 B) >> 8`) below which a pixel is outside the lit field of
/// view.
pub const DARK_LUMA: u32 = 8;
/// 8-bit luma at or above which a pixel is a specular highlight (or saturated).
const HIGHLIGHT_LUMA: u32 = 240;

/// sRGB 8-bit code to linear light.
static LINEAR: std::sync::LazyLock<[f32; 256]> = std::sync::LazyLock::new(|| {
    std::array::from_fn(|i| {
        let c = i as f32 / 255.0;
        if c <= 0.04045 { c / 12.92 } else { ((c + 0.055) / 1.055).powf(2.4) }
    })
});

/// Depth from the light's fall-off; see the module documentation.
#[derive(Debug)]
pub struct ShadingDepth {
    exponent: f32,
    blur: f32,
    scale: f32,
    min: f32,
    max: f32,
    rel_error: f64,
    /// Map size for the last frame size.
    size: (u32, u32),
    frame: (u32, u32),
    /// Map cell of each frame column.
    col_cell: Vec<u32>,
    /// Per cell: summed linear luminance of the told pixels, their count, the dark count and
    /// the pixel count.
    sum: Vec<f32>,
    told: Vec<u32>,
    dark: Vec<u32>,
    pixels: Vec<u32>,
    /// Smoothing: luminance × weight, weight, the share of dark pixels, the kernel's mass inside
    /// the map at each cell, the horizontal pass's scratch, and the kernel.
    lw: Vec<f32>,
    wt: Vec<f32>,
    dk: Vec<f32>,
    mass: Vec<f32>,
    tmp: Vec<f32>,
    kernel: Vec<f32>,
    scratch: Vec<f32>,
    /// The depth map, millimetres, 0 where unknown.
    map: Vec<f32>,
    /// Per cell: the cosine of its ray's angle to the optical axis (range to z-depth); no
    /// lens until [`ShadingDepth::with_camera`], and the range is taken for depth.
    ray: RayCosine,
}

impl ShadingDepth {
    /// The estimator `cfg` configures (its exponent, smoothing, scale and limits).
    pub fn new(cfg: &DepthConfig) -> Self {
        let n = (MAP_MAX.0 * MAP_MAX.1) as usize;
        Self {
            exponent: cfg.shading_exponent as f32,
            blur: cfg.shading_blur as f32,
            scale: cfg.scale_mm as f32,
            min: cfg.min_mm.max(1e-3) as f32,
            max: cfg.max_mm as f32,
            rel_error: cfg.model_rel_error,
            size: (0, 0),
            frame: (0, 0),
            col_cell: Vec::new(),
            sum: Vec::with_capacity(n),
            told: Vec::with_capacity(n),
            dark: Vec::with_capacity(n),
            pixels: Vec::with_capacity(n),
            lw: Vec::with_capacity(n),
            wt: Vec::with_capacity(n),
            dk: Vec::with_capacity(n),
            mass: Vec::with_capacity(n),
            tmp: Vec::with_capacity(n),
            kernel: Vec::new(),
            scratch: Vec::with_capacity(n),
            map: Vec::with_capacity(n),
            ray: RayCosine::new(None, n),
        }
    }

    /// The same estimator, knowing the lens: each cell's range becomes z-depth along the
    /// optical axis. `camera.intrinsics = "source"` takes the lens the source reports with each
    /// frame (see [`DepthProvider::prepare`]); a frame without one keeps the range.
    pub fn with_camera(mut self, camera: &CameraConfig) -> Self {
        self.ray = RayCosine::new(Some(camera.clone()), (MAP_MAX.0 * MAP_MAX.1) as usize);
        self
    }

    /// The map size for a `w × h` frame: the largest within [`MAP_MAX`] with the frame's aspect
    /// ratio, and no larger than the frame.
    pub fn map_size(w: u32, h: u32) -> (u32, u32) {
        let (mw, mh) = MAP_MAX;
        let (w64, h64) = (u64::from(w.max(1)), u64::from(h.max(1)));
        let (sw, sh) = if w64 * u64::from(mh) >= h64 * u64::from(mw) {
            (mw, ((u64::from(mw) * h64 + w64 / 2) / w64) as u32)
        } else {
            (((u64::from(mh) * w64 + h64 / 2) / h64) as u32, mh)
        };
        (sw.clamp(1, w.max(1)), sh.clamp(1, h.max(1)))
    }

    /// Values in the largest map (to size the frames' depth buffers).
    pub fn max_pixels() -> usize {
        (MAP_MAX.0 * MAP_MAX.1) as usize
    }

    /// The depth map of the last frame, millimetres, at [`ShadingDepth::size`].
    pub fn map(&self) -> &[f32] {
        &self.map
    }

    /// Width and height of the last map.
    pub fn size(&self) -> (u32, u32) {
        self.size
    }

    fn resize(&mut self, fw: u32, fh: u32) {
        if self.frame == (fw, fh) {
            return;
        }
        let (w, h) = Self::map_size(fw, fh);
        self.size = (w, h);
        self.frame = (fw, fh);
        self.col_cell = (0..fw).map(|x| (u64::from(x) * u64::from(w) / u64::from(fw)) as u32).collect();
        let n = w as usize * h as usize;
        for v in [&mut self.told, &mut self.dark, &mut self.pixels] {
            v.clear();
            v.resize(n, 0);
        }
        for v in [&mut self.sum, &mut self.lw, &mut self.wt, &mut self.dk, &mut self.tmp, &mut self.map] {
            v.clear();
            v.resize(n, 0.0);
        }
        let sigma = self.blur * w as f32;
        self.kernel.clear();
        if sigma >= 0.3 {
            let r = (3.0 * sigma).ceil() as i32;
            self.kernel.extend((-r..=r).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()));
        } else {
            self.kernel.push(1.0);
        }
        self.mass.clear();
        self.mass.resize(n, 1.0);
        blur(&self.kernel, &mut self.mass, &mut self.tmp, w as usize, h as usize);
    }

    /// Computes the depth map of an 8-bit RGB frame of `fw × fh` pixels.
    pub fn compute(&mut self, rgb: &[u8], fw: u32, fh: u32) -> Result<(), DepthError> {
        if fw == 0 || fh == 0 || rgb.len() < fw as usize * fh as usize * 3 {
            return Err(DepthError::Unavailable(format!(
                "shading depth: a {fw}x{fh} frame needs {} bytes of RGB, got {}",
                fw as usize * fh as usize * 3,
                rgb.len()
            )));
        }
        self.resize(fw, fh);
        let (w, h) = (self.size.0 as usize, self.size.1 as usize);
        self.sum.fill(0.0);
        self.told.fill(0);
        self.dark.fill(0);
        self.pixels.fill(0);
        let lin: &[f32; 256] = &LINEAR;
        for (y, row) in rgb.chunks_exact(fw as usize * 3).take(fh as usize).enumerate() {
            let cy = (y as u64 * h as u64 / u64::from(fh)) as usize;
            let base = cy * w;
            for (px, &cx) in row.chunks_exact(3).zip(&self.col_cell) {
                let (r, g, b) = (u32::from(px[0]), u32::from(px[1]), u32::from(px[2]));
                let i = base + cx as usize;
                self.pixels[i] += 1;
                let luma = (77 * r + 150 * g + 29 * b) >> 8;
                if luma < DARK_LUMA {
                    self.dark[i] += 1;
                } else if luma < HIGHLIGHT_LUMA {
                    self.sum[i] += 0.2126 * lin[r as usize] + 0.7152 * lin[g as usize] + 0.0722 * lin[b as usize];
                    self.told[i] += 1;
                }
            }
        }
        for i in 0..w * h {
            let (told, pixels) = (self.told[i], self.pixels[i].max(1) as f32);
            // A cell's weight is the share of its pixels whose diffuse light can be read.
            let wgt = told as f32 / pixels;
            self.wt[i] = wgt;
            self.lw[i] = if told > 0 { self.sum[i] / told as f32 * wgt } else { 0.0 };
            self.dk[i] = self.dark[i] as f32 / pixels;
        }
        let k = &self.kernel;
        blur(k, &mut self.lw, &mut self.tmp, w, h);
        blur(k, &mut self.wt, &mut self.tmp, w, h);
        blur(k, &mut self.dk, &mut self.tmp, w, h);
        // Relative brightness to depth, about the median of the lit cells. A cell is outside the
        // lit field when most of its surroundings are dark (an isolated dark pixel is not).
        self.scratch.clear();
        for i in 0..w * h {
            let lit = 2.0 * self.dk[i] < self.mass[i] && self.wt[i] > 1e-4 * self.mass[i];
            self.map[i] = if lit { self.lw[i] / self.wt[i] } else { 0.0 };
            if lit && self.map[i] > 0.0 {
                self.scratch.push(self.map[i]);
            }
        }
        if self.scratch.is_empty() {
            self.map.fill(0.0);
            return Ok(());
        }
        let mid = self.scratch.len() / 2;
        let median = *self.scratch.select_nth_unstable_by(mid, f32::total_cmp).1;
        let inv = 1.0 / median;
        // Range along each ray, relative, then z-depth; then the frame's median depth to scale_mm.
        let cos = self.ray.table(self.size, self.frame);
        self.scratch.clear();
        for (m, &c) in self.map.iter_mut().zip(cos) {
            if *m > 0.0 {
                let d = (*m * inv).powf(-self.exponent) * c;
                *m = if d.is_finite() && d > 0.0 { d } else { 0.0 };
                if *m > 0.0 {
                    self.scratch.push(*m);
                }
            }
        }
        if self.scratch.is_empty() {
            self.map.fill(0.0);
            return Ok(());
        }
        let mid = self.scratch.len() / 2;
        let k = self.scale / *self.scratch.select_nth_unstable_by(mid, f32::total_cmp).1;
        for m in &mut self.map {
            *m *= k;
        }
        Ok(())
    }
}

/// Separable smoothing of the `w × h` map `v` in place by the (odd-length) `kernel`, taps outside
/// the map left out; `tmp` is scratch of the same size.
fn blur(kernel: &[f32], v: &mut [f32], tmp: &mut [f32], w: usize, h: usize) {
    let r = kernel.len() / 2;
    if r == 0 {
        return;
    }
    // Taps that land inside 0..n around position i: kernel[j0..j1] against the samples from
    // i + j0 - r on.
    let taps = |i: usize, n: usize| (r.saturating_sub(i), kernel.len().min(n + r - i));
    for (row, out) in v.chunks_exact(w).zip(tmp.chunks_exact_mut(w)).take(h) {
        for (x, o) in out.iter_mut().enumerate() {
            let (j0, j1) = taps(x, w);
            let s0 = x + j0 - r;
            *o = kernel[j0..j1].iter().zip(&row[s0..s0 + (j1 - j0)]).map(|(&k, &a)| k * a).sum();
        }
    }
    // Vertically, whole rows at a time, so the inner loop runs along memory.
    v[..w * h].fill(0.0);
    for y in 0..h {
        let (j0, j1) = taps(y, h);
        for (j, &k) in kernel.iter().enumerate().take(j1).skip(j0) {
            let src = (y + j - r) * w;
            for (o, &a) in v[y * w..][..w].iter_mut().zip(&tmp[src..src + w]) {
                *o += k * a;
            }
        }
    }
}

impl DepthProvider for ShadingDepth {
    fn name(&self) -> &'static str {
        "shading"
    }
    fn prepare(&mut self, frame: &Frame) -> Result<(), DepthError> {
        self.ray.observe(frame);
        let raw = &frame.raw;
        self.compute(raw.as_bytes(), raw.width(), raw.height())
    }
    fn depth_at(&self, _frame: &Frame, u: f32, v: f32) -> Option<f32> {
        sample_scaled(&self.map, self.size, self.frame, u, v, self.min, self.max)
    }
    fn relative_error(&self) -> f64 {
        self.rel_error
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> DepthConfig {
        DepthConfig { scale_mm: 60.0, shading_exponent: 0.5, shading_blur: 0.0, ..Default::default() }
    }

    /// A frame lit by a light at the lens: the left half at distance `near`, the right at `far`,
    /// sRGB-encoded.
    fn two_distances(w: u32, h: u32, near: f32, far: f32) -> Vec<u8> {
        let enc = |l: f32| {
            let c = if l <= 0.003_130_8 { 12.92 * l } else { 1.055 * l.powf(1.0 / 2.4) - 0.055 };
            (c * 255.0).round().clamp(0.0, 255.0) as u8
        };
        let mut v = Vec::with_capacity((w * h * 3) as usize);
        for _y in 0..h {
            for x in 0..w {
                let d = if x < w / 2 { near } else { far };
                let e = enc(0.4 * (40.0 / d).powi(2));
                v.extend([e, e, e]);
            }
        }
        v
    }

    #[test]
    fn the_inverse_square_law_gives_the_ratio_of_distances() {
        let (w, h) = (320, 240);
        let mut s = ShadingDepth::new(&cfg());
        s.compute(&two_distances(w, h, 40.0, 80.0), w, h).expect("computes");
        assert_eq!(s.size(), (160, 120));
        let m = s.map();
        let (l, r) = (m[60 * 160 + 20], m[60 * 160 + 140]);
        // Exponent 0.5 on linear light recovers the distances up to the scale: 80 / 40 = 2
        // (within the 8-bit quantisation).
        assert!((r / l - 2.0).abs() < 0.05, "far / near {r} / {l}");
        assert!(l > 0.0 && r > 0.0);
        // The median brightness sits at scale_mm: one half of the cells is at 60 mm.
        assert!((l - 60.0).abs() < 1.0 || (r - 60.0).abs() < 1.0, "{l} {r}");
    }

    #[test]
    fn brighter_exposure_does_not_change_the_depth_and_dark_pixels_have_none() {
        let (w, h) = (200, 100);
        let mut s = ShadingDepth::new(&DepthConfig { shading_blur: 0.05, ..cfg() });
        let mut a = two_distances(w, h, 40.0, 60.0);
        // The left quarter outside the field of view.
        for y in 0..h as usize {
            for x in 0..(w / 4) as usize {
                a[(y * w as usize + x) * 3..][..3].fill(2);
            }
        }
        s.compute(&a, w, h).expect("computes");
        assert_eq!(s.size(), (160, 80));
        let first = s.map().to_vec();
        assert_eq!(first[40 * 160 + 10], 0.0, "outside the field of view");
        assert!(first[40 * 160 + 60] > 0.0 && first[40 * 160 + 150] > first[40 * 160 + 60]);
        // Twice the exposure (a camera's gain): the same depth.
        let brighter: Vec<u8> = a.iter().map(|&c| if c > 2 { c.saturating_add(c / 3) } else { c }).collect();
        s.compute(&brighter, w, h).expect("computes");
        for (i, (&p, &q)) in first.iter().zip(s.map()).enumerate() {
            assert!((p - q).abs() <= 0.03 * p.max(1.0), "cell {i}: {p} then {q}");
        }
    }

    #[test]
    fn highlights_are_filled_from_around_them_and_short_input_is_refused() {
        let (w, h) = (160, 120);
        let mut s = ShadingDepth::new(&DepthConfig { shading_blur: 0.03, ..cfg() });
        let mut a = two_distances(w, h, 50.0, 50.0);
        for y in 50..60 {
            for x in 70..80 {
                a[(y * w as usize + x) * 3..][..3].fill(255);
            }
        }
        // A few dark pixels (a speck, a shadow): not the edge of the field of view.
        for x in 20..22 {
            a[(30 * w as usize + x) * 3..][..3].fill(0);
        }
        s.compute(&a, w, h).expect("computes");
        let m = s.map();
        assert!((m[55 * 160 + 75] - 60.0).abs() < 1.0, "a highlight is not near: {}", m[55 * 160 + 75]);
        assert!((m[30 * 160 + 20] - 60.0).abs() < 1.0, "a dark speck keeps its depth: {}", m[30 * 160 + 20]);
        let err = s.compute(&a[..100], w, h).expect_err("too short");
        assert!(err.to_string().contains("160x120"), "{err}");
        assert!(s.compute(&[], 0, 0).is_err());
    }

    #[test]
    fn the_range_along_each_ray_becomes_depth_through_the_lens() {
        // Even brightness: tissue at one range from the lens, a sphere about it. Its z-depth
        // falls towards the edge of the view by the cosine of the ray's angle to the axis.
        let (w, h) = (320, 240);
        let frame = two_distances(w, h, 50.0, 50.0);
        let lens = CameraConfig {
            intrinsics: config::IntrinsicsSource::Config,
            fx: 160.0,
            fy: 160.0,
            cx: 159.5,
            cy: 119.5,
            ..CameraConfig::default()
        };
        let mut s = ShadingDepth::new(&cfg()).with_camera(&lens);
        s.compute(&frame, w, h).expect("computes");
        let m = s.map().to_vec();
        let (centre, side, corner) = (m[60 * 160 + 80], m[60 * 160], m[0]);
        // Cell (0, 60) is seen at pixel (0.5, 120.5): x = -159 / 160; cell (0, 0) adds y = -119 / 160.
        let cos = |x: f32, y: f32| 1.0 / (1.0 + x * x + y * y).sqrt();
        let (cx, cy) = (-159.0 / 160.0, -119.0 / 160.0);
        assert!((side / centre - cos(cx, 0.0) / cos(0.0, 0.0)).abs() < 0.01, "side / centre {side} / {centre}");
        assert!((corner / centre - cos(cx, cy)).abs() < 0.01, "corner / centre {corner} / {centre}");
        // The frame's median depth sits at scale_mm.
        let mut lit: Vec<f32> = m.iter().copied().filter(|&d| d > 0.0).collect();
        lit.sort_by(f32::total_cmp);
        assert!((lit[lit.len() / 2] - 60.0).abs() < 0.5, "median {}", lit[lit.len() / 2]);
        // Without a lens the range is the depth: flat.
        let mut flat = ShadingDepth::new(&cfg());
        flat.compute(&frame, w, h).expect("computes");
        assert!((flat.map()[0] - flat.map()[60 * 160 + 80]).abs() < 0.01);
        // A lens the source reports: none with a frame that has no ground truth.
        let mut source = ShadingDepth::new(&cfg()).with_camera(&CameraConfig::default());
        assert_eq!(source.ray.camera_for(w, h), None);
        source.ray.source = Some(endo_core::camera::CameraModel::from_config(&lens));
        source.compute(&frame, w, h).expect("computes");
        assert!((source.map()[0] / source.map()[60 * 160 + 80] - cos(cx, cy)).abs() < 0.01);
    }

    #[test]
    fn map_sizes_keep_the_aspect_ratio() {
        assert_eq!(ShadingDepth::map_size(640, 480), (160, 120));
        assert_eq!(ShadingDepth::map_size(1920, 1080), (160, 90));
        assert_eq!(ShadingDepth::map_size(480, 640), (90, 120));
        assert_eq!(ShadingDepth::map_size(64, 64), (64, 64));
        assert_eq!(ShadingDepth::map_size(4096, 64), (160, 3));
    }
}
