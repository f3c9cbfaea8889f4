//! Networks of endo-edge run with tract: monocular depth ([`depth`]), OmDF-SR super-resolution
//! with its frame-to-frame state ([`sr`]), tiled image-to-image
//! inference with seamless blending ([`Tiler`]), and checksummed model files ([`manifest`]).
//!
//! Networks exported with fixed input shapes see a frame as overlapping tiles of exactly that
//! shape. [`Tiler`] cuts an RGB8 frame into such tiles (replicating edges where the frame is
//! smaller than a tile), hands each to a model as planar `f32` in `[0, 1]` (`3 × h × w`, the ONNX
//! layout), and blends the upscaled outputs with weights that ramp across every overlap, so no
//! seam shows. All buffers are allocated when the tiler is made.
//!
//! ```
//! use models::Tiler;
//! // A "model" that upscales ×2 by repeating pixels.
//! let (w, h) = (50, 30);
//! let frame: Vec<u8> = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
//! let mut tiler = Tiler::new(w as u32, h as u32, 16, 16, 4, 2).unwrap();
//! let mut out = vec![0u8; w * h * 3 * 4];
//! tiler.run(&frame, &mut out, |input, output| {
//!     for c in 0..3 {
//!         for y in 0..32 {
//!             for x in 0..32 {
//!                 output[(c * 32 + y) * 32 + x] = input[(c * 16 + y / 2) * 16 + x / 2];
//!             }
//!         }
//!     }
//!     Ok::<(), std::convert::Infallible>(())
//! }).unwrap();
//! assert_eq!(&out[..3], &frame[..3]);
//! ```
#![forbid(unsafe_code)]

pub mod depth;
pub mod manifest;
pub mod sr;

pub use depth::{DepthNet, ModelError};
pub use sr::{SrFrames, SrNet};

/// Why tiling could not be set up or run.
#[derive(Debug, thiserror::Error)]
pub enum TileError<E: std::error::Error = std::convert::Infallible> {
    /// The tile geometry is impossible.
    #[error("tiling {width}x{height} frames with {tile_w}x{tile_h} tiles and overlap {overlap}: {reason}")]
    Geometry {
        /// Frame width.
        width: u32,
        /// Frame height.
        height: u32,
        /// Tile width.
        tile_w: u32,
        /// Tile height.
        tile_h: u32,
        /// Overlap between neighbouring tiles.
        overlap: u32,
        /// What is wrong.
        reason: &'static str,
    },
    /// A buffer has the wrong length.
    #[error("{what}: expected {expected} bytes, got {got}")]
    Buffer {
        /// Which buffer.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// The model failed on a tile.
    #[error("model failed on the tile at ({x}, {y}): {source}")]
    Model {
        /// Tile origin x.
        x: u32,
        /// Tile origin y.
        y: u32,
        /// The model's error.
        source: E,
    },
}

/// Tile origins along one axis: tiles of `tile` covering `len` with at least `overlap` shared.
fn origins(len: u32, tile: u32, overlap: u32) -> Vec<u32> {
    if len <= tile {
        return vec![0];
    }
    let step = tile - overlap;
    let n = (len - tile).div_ceil(step) + 1;
    // Spread the tiles evenly so every overlap is at least `overlap` wide.
    (0..n).map(|i| ((u64::from(i) * u64::from(len - tile)) / u64::from(n - 1)) as u32).collect()
}

/// Blending weight of position `p` in a tile starting at `start` of length `tile` on an axis of
/// `len`: ramps up over `ramp` pixels at edges shared with a neighbour, flat at the frame border.
fn weight(p: u32, start: u32, tile: u32, len: u32, ramp: f32) -> f32 {
    let local = (p - start) as f32 + 0.5;
    let mut w = 1.0f32;
    if start > 0 {
        w = w.min(local / ramp);
    }
    if start + tile < len {
        w = w.min((tile as f32 - local) / ramp);
    }
    w.clamp(1e-3, 1.0)
}

/// Cuts frames into fixed-shape tiles, runs a model on each and blends the results.
#[derive(Debug)]
pub struct Tiler {
    width: u32,
    height: u32,
    tile_w: u32,
    tile_h: u32,
    scale: u32,
    xs: Vec<u32>,
    ys: Vec<u32>,
    ramp: f32,
    input: Vec<f32>,
    output: Vec<f32>,
    acc: Vec<f32>,
    wsum: Vec<f32>,
}

impl Tiler {
    /// A tiler for `width × height` frames, `tile_w × tile_h` tiles (the model's input shape)
    /// overlapping by `overlap` pixels, and a model that upscales by `scale`.
    pub fn new(width: u32, height: u32, tile_w: u32, tile_h: u32, overlap: u32, scale: u32) -> Result<Self, TileError> {
        let geometry = |reason| TileError::Geometry { width, height, tile_w, tile_h, overlap, reason };
        if width == 0 || height == 0 || tile_w == 0 || tile_h == 0 || scale == 0 {
            return Err(geometry("sizes and scale must be positive"));
        }
        if overlap >= tile_w.min(tile_h) / 2 + 1 {
            return Err(geometry("the overlap must be at most half a tile"));
        }
        let s = scale as usize;
        let tile_px = tile_w as usize * tile_h as usize;
        let out_px = width as usize * height as usize * s * s;
        Ok(Self {
            width,
            height,
            tile_w,
            tile_h,
            scale,
            xs: origins(width, tile_w, overlap),
            ys: origins(height, tile_h, overlap),
            ramp: (overlap.max(1) * scale) as f32,
            input: vec![0.0; 3 * tile_px],
            output: vec![0.0; 3 * tile_px * s * s],
            acc: vec![0.0; 3 * out_px],
            wsum: vec![0.0; out_px],
        })
    }

    /// Tile origins along x and y.
    pub fn origins(&self) -> (&[u32], &[u32]) {
        (&self.xs, &self.ys)
    }

    /// Number of tiles per frame.
    pub fn tiles(&self) -> usize {
        self.xs.len() * self.ys.len()
    }

    /// Runs `model` on every tile of the RGB8 frame `frame` (`3 × width × height` bytes) and
    /// writes the blended RGB8 result to `out` (`3 × width·scale × height·scale` bytes). The model
    /// reads planar `[0, 1]` input and writes planar output of `scale` × the tile's size.
    pub fn run<E, F>(&mut self, frame: &[u8], out: &mut [u8], mut model: F) -> Result<(), TileError<E>>
    where
        E: std::error::Error,
        F: FnMut(&[f32], &mut [f32]) -> Result<(), E>,
    {
        let (w, h, tw, th, s) = (self.width, self.height, self.tile_w, self.tile_h, self.scale);
        let expect_in = w as usize * h as usize * 3;
        if frame.len() != expect_in {
            return Err(TileError::Buffer { what: "frame", expected: expect_in, got: frame.len() });
        }
        let expect_out = expect_in * (s * s) as usize;
        if out.len() != expect_out {
            return Err(TileError::Buffer { what: "output", expected: expect_out, got: out.len() });
        }
        self.acc.fill(0.0);
        self.wsum.fill(0.0);
        let (ow, oh) = (w * s, h * s);
        let (otw, oth) = (tw * s, th * s);
        let tile_px = (tw * th) as usize;
        let out_tile_px = (otw * oth) as usize;
        for yi in 0..self.ys.len() {
            for xi in 0..self.xs.len() {
                let (x0, y0) = (self.xs[xi], self.ys[yi]);
                for ty in 0..th {
                    let sy = (y0 + ty).min(h - 1);
                    for tx in 0..tw {
                        let sx = (x0 + tx).min(w - 1);
                        let i = ((sy * w + sx) * 3) as usize;
                        let t = (ty * tw + tx) as usize;
                        for c in 0..3 {
                            self.input[c * tile_px + t] = f32::from(frame[i + c]) / 255.0;
                        }
                    }
                }
                model(&self.input, &mut self.output).map_err(|source| TileError::Model { x: x0, y: y0, source })?;
                // Only the part of the tile inside the frame contributes.
                let (vw, vh) = ((w - x0).min(tw) * s, (h - y0).min(th) * s);
                for oy in 0..vh {
                    let gy = y0 * s + oy;
                    let wy = weight(gy, y0 * s, oth, oh, self.ramp);
                    for ox in 0..vw {
                        let gx = x0 * s + ox;
                        let wgt = wy * weight(gx, x0 * s, otw, ow, self.ramp);
                        let g = (gy * ow + gx) as usize;
                        let t = (oy * otw + ox) as usize;
                        for c in 0..3 {
                            self.acc[g * 3 + c] += wgt * self.output[c * out_tile_px + t];
                        }
                        self.wsum[g] += wgt;
                    }
                }
            }
        }
        for (g, &ws) in self.wsum.iter().enumerate() {
            for c in 0..3 {
                let v = self.acc[g * 3 + c] / ws.max(1e-6);
                out[g * 3 + c] = (v * 255.0 + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::convert::Infallible;

    fn frame(w: usize, h: usize) -> Vec<u8> {
        (0..w * h * 3).map(|i| ((i * 37) % 256) as u8).collect()
    }

    /// Pixel repetition ×`s`: each output depends on one input pixel only.
    fn repeat(tw: usize, th: usize, s: usize) -> impl FnMut(&[f32], &mut [f32]) -> Result<(), Infallible> {
        move |input, output| {
            for c in 0..3 {
                for y in 0..th * s {
                    for x in 0..tw * s {
                        output[(c * th * s + y) * tw * s + x] = input[(c * th + y / s) * tw + x / s];
                    }
                }
            }
            Ok(())
        }
    }

    #[test]
    fn tiles_cover_the_frame_with_the_requested_overlap() {
        let xs = origins(100, 32, 8);
        assert_eq!(xs.first(), Some(&0));
        assert_eq!(xs.last(), Some(&68));
        assert!(xs.windows(2).all(|p| p[0] + 32 - p[1] >= 8), "{xs:?}");
        assert_eq!(origins(20, 32, 8), vec![0]);
    }

    #[test]
    fn tiled_output_equals_the_untiled_one_for_a_local_model() {
        let (w, h) = (70, 45);
        let f = frame(w, h);
        let mut tiled = vec![0u8; w * h * 12];
        let mut t = Tiler::new(w as u32, h as u32, 24, 16, 6, 2).expect("geometry");
        assert!(t.tiles() > 4);
        t.run(&f, &mut tiled, repeat(24, 16, 2)).expect("runs");
        let mut whole = vec![0u8; w * h * 12];
        let mut one = Tiler::new(w as u32, h as u32, w as u32, h as u32, 0, 2).expect("geometry");
        assert_eq!(one.tiles(), 1);
        one.run(&f, &mut whole, repeat(w, h, 2)).expect("runs");
        assert_eq!(tiled, whole);
    }

    #[test]
    fn frames_smaller_than_a_tile_are_padded() {
        let (w, h) = (10, 7);
        let f = frame(w, h);
        let mut out = vec![0u8; w * h * 3 * 4];
        Tiler::new(w as u32, h as u32, 16, 16, 4, 2).expect("geometry").run(&f, &mut out, repeat(16, 16, 2)).expect("runs");
        assert_eq!(&out[..3], &f[..3]);
        let last_in = &f[f.len() - 3..];
        assert_eq!(&out[out.len() - 3..], last_in);
    }

    #[test]
    fn bad_geometry_and_buffers_are_named() {
        let e = Tiler::new(64, 64, 16, 16, 12, 2).expect_err("overlap too big").to_string();
        assert!(e.contains("overlap must be at most half a tile"), "{e}");
        let mut t = Tiler::new(8, 8, 8, 8, 0, 2).expect("geometry");
        let e = t.run(&[0u8; 10], &mut [0u8; 768], repeat(8, 8, 2)).expect_err("short frame").to_string();
        assert_eq!(e, "frame: expected 192 bytes, got 10");
    }
}
