//! Bicubic upscaling (Keys kernel, a = -0.5): the explicit baseline enhancer.
//!
//! Separable: a horizontal pass into an `f32` row buffer, then a vertical pass. Tap positions and
//! weights are computed once per input size; after that a frame costs no allocation.

use crate::Cadence;
use endo_core::frame::Frame;
use endo_core::image::{CapacityError, RgbImage};
use endo_core::stage::{Stage, StageError};

/// Keys' cubic convolution kernel with a = -0.5 (Catmull-Rom), as in OpenCV and PIL.
fn keys(x: f32) -> f32 {
    let a = -0.5;
    let x = x.abs();
    if x <= 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    } else {
        0.0
    }
}

/// Clamped source indices and weights for each output coordinate of a `src -> src * scale` axis.
fn taps(src: u32, scale: u32, out: &mut Vec<(i64, [f32; 4])>) {
    out.clear();
    for d in 0..src * scale {
        let x = (d as f32 + 0.5) / scale as f32 - 0.5;
        let base = x.floor();
        let t = x - base;
        let w = [keys(t + 1.0), keys(t), keys(1.0 - t), keys(2.0 - t)];
        let sum: f32 = w.iter().sum();
        let w = w.map(|v| v / sum);
        out.push((base as i64, w));
    }
}

/// A reusable bicubic upscaler.
#[derive(Debug, Default)]
pub struct Bicubic {
    scale: u32,
    size: (u32, u32),
    xtaps: Vec<(i64, [f32; 4])>,
    ytaps: Vec<(i64, [f32; 4])>,
    /// Horizontally filtered rows, `src_h × dst_w × 3`.
    rows: Vec<f32>,
}

impl Bicubic {
    /// An upscaler by `scale` (2 or 4), with scratch space for inputs up to `max_pixels`.
    pub fn new(scale: u32, max_pixels: usize) -> Self {
        let s = scale.max(1) as usize;
        Self { scale: scale.max(1), rows: Vec::with_capacity(max_pixels * s * 3), ..Self::default() }
    }

    /// The upscaling factor.
    pub fn scale(&self) -> u32 {
        self.scale
    }

    /// Upscales `src` into `dst` (sized here). Fails only when `dst` cannot hold the result.
    pub fn upscale(&mut self, src: &RgbImage, dst: &mut RgbImage) -> Result<(), CapacityError> {
        let (sw, sh, s) = (src.width(), src.height(), self.scale);
        dst.set_size(sw * s, sh * s)?;
        if sw == 0 || sh == 0 {
            return Ok(());
        }
        if self.size != (sw, sh) {
            taps(sw, s, &mut self.xtaps);
            taps(sh, s, &mut self.ytaps);
            self.size = (sw, sh);
        }
        let dw = (sw * s) as usize;
        self.rows.resize(sh as usize * dw * 3, 0.0);
        let clamp = |i: i64, n: u32| i.clamp(0, i64::from(n) - 1) as usize;
        // Horizontal pass.
        for y in 0..sh as usize {
            let row = src.row(y as u32);
            let out = &mut self.rows[y * dw * 3..(y + 1) * dw * 3];
            for (dx, &(first, w)) in self.xtaps.iter().enumerate() {
                let mut acc = [0f32; 3];
                for (k, wk) in w.iter().enumerate() {
                    let sx = clamp(first - 1 + k as i64, sw) * 3;
                    acc[0] += wk * f32::from(row[sx]);
                    acc[1] += wk * f32::from(row[sx + 1]);
                    acc[2] += wk * f32::from(row[sx + 2]);
                }
                out[dx * 3..dx * 3 + 3].copy_from_slice(&acc);
            }
        }
        // Vertical pass.
        let stride = dw * 3;
        let out = dst.as_bytes_mut();
        for (dy, &(first, w)) in self.ytaps.iter().enumerate() {
            let r: [&[f32]; 4] = std::array::from_fn(|k| {
                let sy = clamp(first - 1 + k as i64, sh);
                &self.rows[sy * stride..(sy + 1) * stride]
            });
            let o = &mut out[dy * stride..(dy + 1) * stride];
            for i in 0..stride {
                let v = w[0] * r[0][i] + w[1] * r[1][i] + w[2] * r[2][i] + w[3] * r[3][i];
                o[i] = (v + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
        Ok(())
    }
}

/// The baseline enhancer stage: bicubic ×`scale` of the preprocessed image, on keyframes or
/// every Nth frame.
pub struct BicubicEnhancer {
    up: Bicubic,
    cadence: Cadence,
}

impl BicubicEnhancer {
    /// A stage upscaling by `scale` every `every_nth` frame, for inputs up to `max_pixels`.
    pub fn new(scale: u32, every_nth: u32, max_pixels: usize) -> Self {
        Self { up: Bicubic::new(scale, max_pixels), cadence: Cadence::every_nth(every_nth) }
    }

    /// Enhances the frames the tracker marked as keyframes instead of every Nth frame.
    pub fn on_keyframes(mut self, on: bool) -> Self {
        self.cadence = self.cadence.on_keyframes(on);
        self
    }
}

impl Stage for BicubicEnhancer {
    fn name(&self) -> &'static str {
        "enhance-bicubic"
    }

    fn keyframe_path(&self) -> bool {
        true
    }

    fn process(&mut self, frame: &mut Frame) -> Result<(), StageError> {
        if !self.cadence.chooses(frame) {
            return Ok(());
        }
        let Frame { pre, enhanced, stamp, .. } = frame;
        let seq = &stamp.seq;
        self.up.upscale(pre, enhanced).map_err(|e| StageError::Frame {
            stage: "enhance-bicubic",
            seq: *seq,
            reason: e.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_images_stay_flat_and_sizes_scale() {
        let mut src = RgbImage::new(7, 5);
        src.as_bytes_mut().fill(77);
        let mut dst = RgbImage::with_capacity(7 * 5 * 16);
        let mut up = Bicubic::new(4, 35);
        up.upscale(&src, &mut dst).expect("fits");
        assert_eq!((dst.width(), dst.height()), (28, 20));
        assert!(dst.as_bytes().iter().all(|&v| v == 77));
    }

    #[test]
    fn matches_the_kernel_on_a_ramp() {
        // A linear ramp is reproduced exactly by Keys' kernel away from the borders.
        let mut src = RgbImage::new(16, 4);
        for x in 0..16u32 {
            for y in 0..4u32 {
                let i = ((y * 16 + x) * 3) as usize;
                src.as_bytes_mut()[i..i + 3].fill((x * 10) as u8);
            }
        }
        let mut dst = RgbImage::with_capacity(16 * 4 * 4);
        Bicubic::new(2, 64).upscale(&src, &mut dst).expect("fits");
        // Output x = 9 maps to source x = 4.25 -> value 42.5.
        let v = dst.pixel(9, 3)[0];
        assert!((42..=43).contains(&v), "{v}");
        let v = dst.pixel(10, 3)[0];
        assert!((47..=48).contains(&v), "{v}");
    }

    #[test]
    fn reports_a_destination_that_is_too_small() {
        let src = RgbImage::new(8, 8);
        let mut dst = RgbImage::with_capacity(10);
        assert!(Bicubic::new(2, 64).upscale(&src, &mut dst).is_err());
    }
}
