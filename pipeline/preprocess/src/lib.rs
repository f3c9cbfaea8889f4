//! Preprocessing: crop to the endoscope's circular field of view and normalise brightness, as
//! the OmDF-SR paper prepares frames before reconstruction (its section 3.3).
//!
//! The circle is found once — by fitting a circle (algebraic least squares, refit without
//! outliers) to the edge between the dark border and the lit image — or taken from the config.
//! Each frame is then cropped to the circle's bounding box, pixels outside the circle are set to
//! 0, and a gain brings the mean luminance inside the circle (specular highlights left out) to a
//! target. Frames too dark to show the circle (a covered lens) pass uncropped until one does.

use config::{FovMode, PreprocessConfig};
use endo_core::frame::{CropInfo, Frame};
use endo_core::image::{RgbImage, luma};
use endo_core::stage::{Stage, StageError};
use nalgebra::{Matrix3, Vector3};

/// A circle in pixel coordinates (pixel centres at `i + 0.5`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Circle {
    /// Centre x.
    pub cx: f64,
    /// Centre y.
    pub cy: f64,
    /// Radius.
    pub r: f64,
}

/// Frames tried for automatic detection before the whole frame is used for good.
const DETECT_TRIES: u32 = 60;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Fov {
    Unknown,
    Circle(Circle),
    WholeFrame,
}

/// Raw frame size `(w, h)` and crop `(x0, y0, w, h)`.
type CropGeometry = ((u32, u32), (u32, u32, u32, u32));

/// The preprocessing stage.
pub struct Preprocess {
    cfg: PreprocessConfig,
    fov: Fov,
    tries: u32,
    /// Size and crop the spans were computed for: raw (w, h), crop (x0, y0, w, h).
    geometry: Option<CropGeometry>,
    /// Per crop row, the raw columns `[a, b)` inside the circle.
    spans: Vec<(u32, u32)>,
    points: Vec<(f64, f64)>,
    gain_state: Option<f64>,
    lut: [u8; 256],
}

impl Preprocess {
    /// A stage for frames of up to `max_w × max_h`; buffers are sized now.
    pub fn new(cfg: &PreprocessConfig, max_w: u32, max_h: u32) -> Self {
        let fov = match cfg.fov.mode {
            FovMode::Auto => Fov::Unknown,
            FovMode::Off => Fov::WholeFrame,
            FovMode::Fixed => Fov::Circle(Circle { cx: cfg.fov.cx, cy: cfg.fov.cy, r: cfg.fov.radius }),
        };
        let mut lut = [0u8; 256];
        for (i, v) in lut.iter_mut().enumerate() {
            *v = i as u8;
        }
        Self {
            cfg: cfg.clone(),
            fov,
            tries: 0,
            geometry: None,
            spans: Vec::with_capacity(max_h as usize),
            points: Vec::with_capacity(2 * (max_w + max_h) as usize),
            gain_state: None,
            lut,
        }
    }

    /// The field-of-view circle in raw-frame coordinates, once known.
    pub fn circle(&self) -> Option<Circle> {
        match self.fov {
            Fov::Circle(c) => Some(c),
            _ => None,
        }
    }

    fn update_fov(&mut self, raw: &RgbImage) {
        if self.fov != Fov::Unknown {
            return;
        }
        self.tries += 1;
        match detect_circle(raw, self.cfg.fov.threshold, &mut self.points) {
            Detection::Found(c) => {
                tracing::info!(cx = c.cx, cy = c.cy, r = c.r, "field-of-view circle found");
                self.fov = Fov::Circle(c);
            }
            Detection::NoBorder => {
                tracing::info!("no dark border around the image: using the whole frame");
                self.fov = Fov::WholeFrame;
            }
            Detection::TooDark if self.tries >= DETECT_TRIES => {
                tracing::warn!(frames = self.tries, "no field-of-view circle found: using the whole frame");
                self.fov = Fov::WholeFrame;
            }
            Detection::TooDark => {}
        }
    }

    fn update_geometry(&mut self, w: u32, h: u32) {
        let margin = self.cfg.fov.margin;
        let crop = match self.fov {
            Fov::Circle(c) if c.r - margin > 1.0 => {
                let r = c.r - margin;
                let x0 = (c.cx - r).floor().clamp(0.0, f64::from(w)) as u32;
                let x1 = (c.cx + r).ceil().clamp(0.0, f64::from(w)) as u32;
                let y0 = (c.cy - r).floor().clamp(0.0, f64::from(h)) as u32;
                let y1 = (c.cy + r).ceil().clamp(0.0, f64::from(h)) as u32;
                (x0, y0, x1.saturating_sub(x0), y1.saturating_sub(y0))
            }
            _ => (0, 0, w, h),
        };
        if self.geometry == Some(((w, h), crop)) {
            return;
        }
        let (x0, y0, cw, ch) = crop;
        self.spans.clear();
        for y in y0..y0 + ch {
            let span = match self.fov {
                Fov::Circle(c) => {
                    let r = c.r - margin;
                    let dy = f64::from(y) + 0.5 - c.cy;
                    if dy.abs() >= r {
                        (0, 0)
                    } else {
                        let half = (r * r - dy * dy).sqrt();
                        let a = (c.cx - half - 0.5).ceil().clamp(f64::from(x0), f64::from(x0 + cw));
                        let b = (c.cx + half - 0.5).floor().clamp(f64::from(x0) - 1.0, f64::from(x0 + cw) - 1.0);
                        if b < a { (0, 0) } else { (a as u32, b as u32 + 1) }
                    }
                }
                _ => (x0, x0 + cw),
            };
            self.spans.push(span);
        }
        self.geometry = Some(((w, h), crop));
    }

    fn gain(&mut self, raw: &RgbImage) -> f64 {
        let b = &self.cfg.brightness;
        if !b.enabled {
            return 1.0;
        }
        let Some((_, (_, y0, _, _))) = self.geometry else { return 1.0 };
        let (mut sum, mut n) = (0u64, 0u64);
        for (i, &(a, e)) in self.spans.iter().enumerate() {
            let row = raw.row(y0 + i as u32);
            for px in row[a as usize * 3..e as usize * 3].chunks_exact(3) {
                let l = luma(px[0], px[1], px[2]);
                if l < b.highlight_level {
                    sum += u64::from(l);
                    n += 1;
                }
            }
        }
        let mean = if n == 0 { 0.0 } else { sum as f64 / n as f64 };
        let target = (b.target_mean / mean.max(1e-3)).clamp(b.min_gain, b.max_gain);
        let g = match self.gain_state {
            Some(prev) => b.smoothing * prev + (1.0 - b.smoothing) * target,
            None => target,
        };
        self.gain_state = Some(g);
        g
    }
}

impl Stage for Preprocess {
    fn name(&self) -> &'static str {
        "preprocess"
    }

    fn process(&mut self, frame: &mut Frame) -> Result<(), StageError> {
        let (w, h) = (frame.raw.width(), frame.raw.height());
        if w == 0 || h == 0 {
            return Err(StageError::Frame { stage: "preprocess", seq: frame.stamp.seq, reason: "empty frame".into() });
        }
        self.update_fov(&frame.raw);
        self.update_geometry(w, h);
        let Some((_, (x0, y0, cw, ch))) = self.geometry else { return Ok(()) };
        let gain = self.gain(&frame.raw);
        for (i, v) in self.lut.iter_mut().enumerate() {
            *v = (i as f64 * gain + 0.5).min(255.0) as u8;
        }
        let Frame { raw, pre, crop, gain: frame_gain, stamp, .. } = frame;
        let seq = &stamp.seq;
        pre.set_size(cw, ch).map_err(|e| StageError::Frame {
            stage: "preprocess",
            seq: *seq,
            reason: e.to_string(),
        })?;
        let row_bytes = cw as usize * 3;
        let out = pre.as_bytes_mut();
        for (i, &(a, e)) in self.spans.iter().enumerate() {
            let dst = &mut out[i * row_bytes..(i + 1) * row_bytes];
            dst.fill(0);
            if e > a {
                let src = &raw.row(y0 + i as u32)[a as usize * 3..e as usize * 3];
                let off = (a - x0) as usize * 3;
                for (d, s) in dst[off..off + src.len()].iter_mut().zip(src) {
                    *d = self.lut[*s as usize];
                }
            }
        }
        *frame_gain = gain as f32;
        *crop = match self.fov {
            Fov::Circle(c) => CropInfo {
                x0,
                y0,
                cx: (c.cx - f64::from(x0)) as f32,
                cy: (c.cy - f64::from(y0)) as f32,
                radius: (c.r - self.cfg.fov.margin) as f32,
            },
            _ => CropInfo { x0, y0, cx: 0.0, cy: 0.0, radius: 0.0 },
        };
        Ok(())
    }
}

/// Result of one detection attempt.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Detection {
    /// A circle was fitted.
    Found(Circle),
    /// The image is lit up to its edges: there is no circular border.
    NoBorder,
    /// Too little light to tell (a covered or unlit scope).
    TooDark,
}

/// Finds the circular field of view of `img`: pixels with luma below `threshold` are outside.
/// `points` is scratch space.
pub fn detect_circle(img: &RgbImage, threshold: u8, points: &mut Vec<(f64, f64)>) -> Detection {
    let (w, h) = (img.width(), img.height());
    let lit = |x: u32, y: u32| {
        let p = img.pixel(x, y);
        luma(p[0], p[1], p[2]) >= threshold
    };
    points.clear();
    let mut lit_rows = 0;
    for y in (0..h).step_by(2) {
        let Some(left) = (0..w).find(|&x| lit(x, y)) else { continue };
        lit_rows += 1;
        // Unwrap-free: a lit pixel exists in this row.
        let right = (left..w).rev().find(|&x| lit(x, y)).unwrap_or(left);
        if left > 0 {
            points.push((f64::from(left), f64::from(y) + 0.5));
        }
        if right + 1 < w {
            points.push((f64::from(right) + 1.0, f64::from(y) + 0.5));
        }
    }
    for x in (0..w).step_by(2) {
        let Some(top) = (0..h).find(|&y| lit(x, y)) else { continue };
        let bottom = (top..h).rev().find(|&y| lit(x, y)).unwrap_or(top);
        if top > 0 {
            points.push((f64::from(x) + 0.5, f64::from(top)));
        }
        if bottom + 1 < h {
            points.push((f64::from(x) + 0.5, f64::from(bottom) + 1.0));
        }
    }
    if lit_rows < h / 8 {
        return Detection::TooDark;
    }
    if points.len() < 16 {
        return Detection::NoBorder;
    }
    let Some(mut c) = fit_circle(points) else { return Detection::NoBorder };
    // Refit without points off the circle (dark tissue near the rim, the tool's shadow).
    for _ in 0..2 {
        points.retain(|&(x, y)| (((x - c.cx).powi(2) + (y - c.cy).powi(2)).sqrt() - c.r).abs() < 3.0);
        match fit_circle(points) {
            Some(refit) if points.len() >= 16 => c = refit,
            _ => break,
        }
    }
    let plausible = c.r > 0.2 * f64::from(w.min(h))
        && c.r < f64::from(w.max(h))
        && (0.0..=f64::from(w)).contains(&c.cx)
        && (0.0..=f64::from(h)).contains(&c.cy);
    if plausible { Detection::Found(c) } else { Detection::NoBorder }
}

/// Algebraic (Kåsa) least-squares circle through `points`.
pub fn fit_circle(points: &[(f64, f64)]) -> Option<Circle> {
    if points.len() < 3 {
        return None;
    }
    // x² + y² + D x + E y + F = 0, solved in normal equations.
    let mut ata = Matrix3::<f64>::zeros();
    let mut atb = Vector3::<f64>::zeros();
    for &(x, y) in points {
        let row = Vector3::new(x, y, 1.0);
        ata += row * row.transpose();
        atb += row * -(x * x + y * y);
    }
    let sol = ata.lu().solve(&atb)?;
    let (cx, cy) = (-sol[0] / 2.0, -sol[1] / 2.0);
    let r2 = cx * cx + cy * cy - sol[2];
    (r2 > 0.0 && r2.is_finite()).then(|| Circle { cx, cy, r: r2.sqrt() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use config::PreprocessConfig;

    fn disc(w: u32, h: u32, c: Circle, level: u8) -> RgbImage {
        let mut img = RgbImage::new(w, h);
        let bytes = img.as_bytes_mut();
        for y in 0..h {
            for x in 0..w {
                let d = ((f64::from(x) + 0.5 - c.cx).powi(2) + (f64::from(y) + 0.5 - c.cy).powi(2)).sqrt();
                if d < c.r {
                    let i = ((y * w + x) * 3) as usize;
                    bytes[i..i + 3].copy_from_slice(&[level, level, level]);
                }
            }
        }
        img
    }

    #[test]
    fn finds_a_clipped_circle() {
        let truth = Circle { cx: 322.0, cy: 236.0, r: 264.0 };
        let img = disc(640, 480, truth, 90);
        let mut pts = Vec::new();
        let Detection::Found(c) = detect_circle(&img, 12, &mut pts) else { panic!("no circle") };
        assert!((c.cx - truth.cx).abs() < 1.0 && (c.cy - truth.cy).abs() < 1.0, "{c:?}");
        assert!((c.r - truth.r).abs() < 1.0, "{c:?}");
    }

    #[test]
    fn black_and_borderless_frames_are_told_apart() {
        let mut pts = Vec::new();
        assert_eq!(detect_circle(&RgbImage::new(64, 48), 12, &mut pts), Detection::TooDark);
        let lit = disc(64, 48, Circle { cx: 32.0, cy: 24.0, r: 500.0 }, 90);
        assert_eq!(detect_circle(&lit, 12, &mut pts), Detection::NoBorder);
    }

    #[test]
    fn crops_masks_and_normalises() {
        let truth = Circle { cx: 160.0, cy: 120.0, r: 100.0 };
        let mut frame = Frame::with_capacity(320, 240, 1, false);
        frame.raw.copy_from(&disc(320, 240, truth, 55)).expect("fits");
        let cfg = PreprocessConfig::default();
        let mut stage = Preprocess::new(&cfg, 320, 240);
        stage.process(&mut frame).expect("processed");
        let r = 100 - cfg.fov.margin as u32;
        assert!(frame.pre.width().abs_diff(2 * r) <= 2, "{}", frame.pre.width());
        assert!(frame.pre.height().abs_diff(2 * r) <= 2, "{}", frame.pre.height());
        assert!((frame.gain - 2.0).abs() < 0.01, "gain {}", frame.gain);
        let centre = frame.pre.pixel(frame.crop.cx as u32, frame.crop.cy as u32);
        assert_eq!(centre, [110, 110, 110]);
        assert_eq!(frame.pre.pixel(0, 0), [0, 0, 0], "outside the circle is black");
        assert!(frame.crop.x0.abs_diff(160 - r) <= 1, "{:?}", frame.crop);
    }
}
